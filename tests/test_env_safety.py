"""Acceptance of the shield and the nominal baseline through the Gymnasium API.

The 20-random-scenario runs are marked slow (about 2.5 min; CI runs them).
"""

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.policies import NominalPolicy, RandomPolicy
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter
from dbb_gym.scenarios import preset

ENV_ID = dbb_gym.ENV_ID


def episode_clearance(env, seed, action_seed):
    """Min clearance over one whole episode of seeded random actions, the last info and
    the number of steps the shield changed the action on."""
    policy = RandomPolicy(env, seed=action_seed)
    obs, info = env.reset(seed=seed)
    lowest = info["min_clearance"]
    corrected = 0
    while True:
        obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
        lowest = min(lowest, info["min_clearance"])
        corrected += info.get("cbf", {}).get("correction", 0.0) > 1e-6
        if terminated or truncated:
            return lowest, info, corrected


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_random_actions_under_the_shield_never_collide_on_presets(mode):
    """Safe in every episode, and not because the actions were harmless: the shield changed
    them on every preset. (Whether the same actions collide without the shield depends on
    the seed: they did for 1 of 3 action seeds in "dbb" mode, so that is not asserted;
    test_reproduce's unshielded static runs collide from every start.)"""
    for scenario in ("static", "dynamic", "realistic"):
        env = CBFSafetyFilter(gym.make(ENV_ID, scenario=scenario, action_mode=mode))
        lowest, info, corrected = episode_clearance(env, seed=0, action_seed=1)
        assert lowest >= 0.0, (scenario, lowest)
        assert not info["sim_diverged"]
        assert corrected > 0, scenario


def first_episode_clearance(venv, seed, action_seed):
    """Per sub-env min clearance over its first whole episode, (B,)."""
    rng = np.random.default_rng(action_seed)
    _, infos = venv.reset(seed=seed)
    lowest = np.array(infos["min_clearance"], dtype=float)
    running = np.ones(venv.num_envs, bool)
    while running.any():
        a = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        _, _, terminated, truncated, infos = venv.step(a)
        done = terminated | truncated
        final = np.where(done, infos.get("final_info", infos)["min_clearance"],
                         infos["min_clearance"])
        lowest = np.where(running, np.minimum(lowest, final), lowest)
        running &= ~done
    return lowest


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_random_actions_under_the_shield_never_collide_on_20_random_scenarios(mode):
    def venv():
        return gym.make_vec(ENV_ID, num_envs=20, vectorization_mode="vector_entry_point",
                            scenario="random", action_mode=mode)

    shielded = first_episode_clearance(CBFSafetyVectorFilter(venv()), seed=100, action_seed=2)
    assert np.all(shielded >= 0.0), shielded
    raw = first_episode_clearance(venv(), seed=100, action_seed=2)
    assert np.any(raw < 0.0)


@pytest.mark.parametrize("scenario", ["static", "dynamic"])
@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_nominal_policy_with_shield_reaches_the_target(scenario, mode):
    """From three starts 5 cm apart: every episode safe, at least 2 of 3 succeed (measured:
    3 of 3 for each preset and mode, clearance at least 0.238 m)."""
    reached = []
    for dx in (0.0, 0.05, -0.05):
        sc = preset(scenario)
        x, y = sc.start_position
        env = CBFSafetyFilter(gym.make(ENV_ID, scenario=sc.replace(start_position=(x + dx, y)),
                                       action_mode=mode))
        policy = NominalPolicy(env)
        obs, _ = env.reset(seed=0)
        lowest = np.inf
        while True:
            obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
            lowest = min(lowest, info["min_clearance"])
            if terminated or truncated:
                break
        assert lowest > 0.0, (dx, lowest)
        reached.append(bool(terminated and info["is_success"]))
    assert sum(reached) >= 2, reached
