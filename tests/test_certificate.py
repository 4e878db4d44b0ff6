"""The certificate in the environments: info["cbf"]["certified"], traps on every shield."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dbb_gym import marl
from dbb_gym.analysis.falsify import falsify, replay, run_episodes
from dbb_gym.engine.generator import TASK_PARAMETERS, TRAP_KINDS, trap_scenario
from dbb_gym.safety import DecentralisedCBFSafetyFilter, ParallelCBFSafetyFilter
from dbb_gym.scenarios import load_scenario


def traps(count, seed, seconds):
    rng = np.random.default_rng(seed)
    return [trap_scenario(TRAP_KINDS[i % 3], rng.uniform(0, 1, TASK_PARAMETERS),
                          duration=seconds) for i in range(count)]


@pytest.mark.parametrize("action_mode", ["dbb", "grippers"])
def test_the_vector_shield_holds_in_traps_under_the_adversary(action_mode):
    """9 trap tasks (3 of each kind), 40 s each, the obstacle-seeking adversary.

    Measured (this machine): worst clearance +0.15 m (dbb) / +0.13 m (grippers), 0
    violation steps; before the certificate the same adversary left 659 / 431 violation
    steps on 16 trap tasks (docs/safety.md).
    """
    result = run_episodes(traps(9, 11, 40.0), list(range(9)), "seeking", action_mode)
    assert np.all(result["violation_steps"] == 0)
    assert np.all(result["min_clearance"] > 0.0)


def _parallel_rollout(env, seed, steps):
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    lowest, flags = np.inf, []
    held = {a: rng.uniform(-1, 1, env.action_space(a).shape) for a in env.agents}
    for k in range(steps):
        if k % 40 == 0:  # sticky random accelerations swing the sheet hardest
            held = {a: rng.uniform(-1, 1, env.action_space(a).shape) for a in env.agents}
        obs, _, term, trunc, infos = env.step(held)
        info = infos[env.possible_agents[0]]
        lowest = min(lowest, info["min_clearance"])
        flags.append(info["cbf"]["certified"])
        if any(term.values()) or any(trunc.values()):
            break
    return lowest, flags


@pytest.mark.parametrize("shield", [ParallelCBFSafetyFilter, DecentralisedCBFSafetyFilter])
def test_the_pettingzoo_shields_report_and_hold_the_certificate(shield):
    lowest = []
    for i, scenario in enumerate(traps(3, 5, 30.0)):
        env = shield(marl.parallel_env(flat_info=False, scenario=scenario))
        low, flags = _parallel_rollout(env, i, 600)
        assert all(isinstance(f, bool) for f in flags)
        lowest.append(low)
    assert min(lowest) > 0.0


def test_the_online_model_keeps_the_certificate():
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.policies import ObstacleSeekingPolicy
    from dbb_gym.safety import CBFSafetyVectorFilter

    scenarios = traps(6, 8, 30.0)
    env = CBFSafetyVectorFilter(DeformableTransportVectorEnv(num_envs=6, scenario=scenarios[0]),
                                model="online")
    seeker = ObstacleSeekingPolicy(env, seed=0)
    obs, _ = env.reset(seed=0, options={"scenarios": scenarios})
    lowest, certified = np.inf, []
    for _ in range(600):
        obs, _, _, _, info = env.step(seeker.predict(obs)[0])
        lowest = min(lowest, float(np.min(info["min_clearance"])))
        certified.append(info["cbf"]["certified"])
    assert lowest > 0.0
    assert np.mean(certified) > 0.9  # measured 0.99


def test_given_scenarios_are_checked_by_name():
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv

    env = DeformableTransportVectorEnv(num_envs=2, scenario="dynamic")
    with pytest.raises(ValueError, match=r"options\['scenarios'\]: need 2"):
        env.reset(options={"scenarios": traps(1, 0, 10.0)})
    with pytest.raises(ValueError, match=r"options\['scenarios'\]\[1\].*sheet"):
        first, second = traps(2, 0, 10.0)
        stiffer = replace(second.sheet, stiffness=2 * second.sheet.stiffness)
        env.reset(options={"scenarios": [first, second.replace(sheet=stiffer)]})


def test_falsify_saves_cases_that_replay(tmp_path):
    """A short search; a violating case (the unshielded adversary's) replays bit for bit."""
    report = falsify("random", "dbb", generations=2, population=4, episode_seconds=5.0,
                     seed=3, out=tmp_path, progress=False)
    assert report["episodes"] == 8 and len(report["generation_worst"]) == 2
    assert (tmp_path / "report.json").exists() and (tmp_path / "cases.json").exists()
    leaky = falsify("seeking", "dbb", generations=1, population=6, episode_seconds=30.0,
                    seed=1, out=tmp_path / "leaky", progress=False, shield=False)
    assert leaky["cases"], "the unshielded adversary should collide on some trap"
    case = tmp_path / "leaky" / leaky["cases"][0]["file"]
    load_scenario(case)  # a plain scenario file
    again = replay(case)
    assert again["replayed_clearance"] == again["min_clearance"] < 0.0


@pytest.mark.parametrize("policy", ["random", "seeking"])
def test_a_row_seeded_policy_draws_the_same_whatever_shares_its_batch(policy):
    """Seeds per row (as ``falsify`` gives its candidates): a row's draws are its own."""
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.policies import ObstacleSeekingPolicy, RandomPolicy

    make = RandomPolicy if policy == "random" else ObstacleSeekingPolicy
    env = DeformableTransportVectorEnv(3, scenario="dynamic")
    obs, _ = env.reset(seed=0)
    together = make(env, seed=[5, 6, 7]).predict(obs)[0]
    alone = make(env, seed=[7, 8, 9]).predict(obs[[2, 0, 1]])[0]
    np.testing.assert_array_equal(together[2], alone[0])
    assert not np.array_equal(together[0], together[1])
    with pytest.raises(ValueError, match="2 seeds"):
        make(env, seed=[1, 2]).predict(obs)


@pytest.mark.parametrize("kwargs, match", [
    ({"policy": "nobody"}, "policy"), ({"generations": 0}, "generations"),
    ({"population": 1}, "population"), ({"elite": 0.0}, "elite"),
    ({"episode_seconds": -1.0}, "episode_seconds"), ({"kinds": ("maze",)}, "kinds"),
    ({"policy": "model"}, "model_path")])
def test_falsify_refuses_bad_options_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        falsify(**kwargs, progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("policy, action_mode", [("seeking", "dbb"), ("fast-nominal", "dbb"),
                                                 ("seeking", "grippers")])
def test_a_short_search_finds_no_leak(policy, action_mode, tmp_path):
    """CI's falsification: 4 generations x 32 trap tasks x 40 s, cross-entropy search.

    The shield page's long searches (2,048 episodes each, ``make traps``) found none either.
    """
    report = falsify(policy, action_mode, generations=4, population=32,
                     episode_seconds=40.0, seed=2027, out=tmp_path, progress=False)
    assert report["episodes"] == 128
    assert report["violation_steps"] == 0 and report["worst_clearance"] > 0.0
