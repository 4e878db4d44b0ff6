import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import dbb_gym
from dbb_gym.envs.sb3 import SB3VecEnv
from dbb_gym.policies import NominalPolicy, RandomPolicy
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter

ENV_ID = dbb_gym.ENV_ID
SCENARIOS = ["static", "dynamic", "realistic", "random"]
MODES = ["dbb", "grippers"]


def make(scenario="static", mode="dbb", shield=False, timing=False, **kwargs):
    env = gym.make(ENV_ID, scenario=scenario, action_mode=mode, **kwargs)
    return CBFSafetyFilter(env, timing=timing) if shield else env


def test_registered_on_import():
    assert ENV_ID in gym.registry
    spec = gym.spec(ENV_ID)
    assert spec.vector_entry_point is not None


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shield", [False, True])
def test_gymnasium_and_sb3_checkers_pass(scenario, mode, shield):
    # The default shield passes: its infos are deterministic (timing is opt-in).
    env = make(scenario, mode, shield)
    check_env(env.unwrapped if not shield else env, skip_render_check=True)
    sb3_check_env(env, warn=True)


def test_dict_observation_mode_passes_the_checker():
    env = gym.make(ENV_ID, scenario="random", observation_mode="dict")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    flat = gym.make(ENV_ID, scenario="random").reset(seed=0)[0]
    np.testing.assert_array_equal(np.concatenate([obs["box"], obs["grippers"], obs["obstacles"]]),
                                  flat)


def rollout(env, seed, steps=60, action_seed=1):
    policy = RandomPolicy(env, seed=action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(policy.predict(obs)[0])
        out.append(np.r_[obs, reward, info["min_clearance"]])
        if terminated or truncated:
            obs, _ = env.reset()
    return np.concatenate(out)


@pytest.mark.parametrize("mode", MODES)
def test_same_seed_same_rollout(mode):
    a = rollout(make("random", mode, shield=True), seed=3)
    b = rollout(make("random", mode, shield=True), seed=3)
    np.testing.assert_array_equal(a, b)
    c = rollout(make("random", mode, shield=True), seed=4)
    assert not np.array_equal(a, c)


def test_env_pickles_and_continues_identically():
    env = make("random", "dbb", shield=True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    actions = np.random.default_rng(0).uniform(-1, 1, (20, 5)).astype(np.float32)
    for a in actions:
        o1, r1, *_ = env.step(a)
        o2, r2, *_ = clone.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


@pytest.mark.parametrize("mode", MODES)
def test_vector_env_matches_independent_envs(mode):
    kwargs = {"scenario": "random", "action_mode": mode, "hold_time": 0.1}
    native = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point",
                          flat_info=False, **kwargs)
    assert native.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    sync = SyncVectorEnv([lambda: gym.make(ENV_ID, **kwargs) for _ in range(3)],
                         autoreset_mode=AutoresetMode.SAME_STEP)
    o1, _ = native.reset(seed=7)
    o2, _ = sync.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for _ in range(80):
        a = rng.uniform(-1, 1, native.action_space.shape).astype(np.float32)
        o1, r1, t1, u1, i1 = native.step(a)
        o2, r2, t2, u2, i2 = sync.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_allclose(r1, r2, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(t1, t2)
        np.testing.assert_array_equal(u1, u2)
        np.testing.assert_allclose(i1["min_clearance"], i2["min_clearance"], atol=1e-12)
    assert pickle.loads(pickle.dumps(native)).num_envs == 3


@pytest.mark.parametrize("mode", MODES)
def test_batched_shield_on_random_sheets_matches_independent_shielded_envs(mode):
    """Random material and grasp per sub-environment, one batch, one batched shield: each
    sub-environment steps exactly as its own shielded single env."""
    from dbb_gym.engine.generator import RandomScenarioGenerator

    gen = RandomScenarioGenerator(difficulty=0.8, random_material=True, random_grasp=True)
    kwargs = {"scenario": gen, "action_mode": mode, "max_episode_steps": 30,
              "time_feature": "scenario"}  # gym.make: the cap is TimeLimit, outside the env
    native = CBFSafetyVectorFilter(gym.make_vec(ENV_ID, num_envs=3,
                                                vectorization_mode="vector_entry_point",
                                                flat_info=False, **kwargs))
    sync = SyncVectorEnv([lambda: CBFSafetyFilter(gym.make(ENV_ID, **kwargs))
                          for _ in range(3)], autoreset_mode=AutoresetMode.SAME_STEP)
    o1, _ = native.reset(seed=11)
    o2, _ = sync.reset(seed=11)
    np.testing.assert_array_equal(o1, o2)
    task = native.unwrapped.task
    assert len({(sc.sheet, sc.grasp) for sc in task.core.scenarios}) == 3
    assert len({m.interaction_matrix.tobytes() for m in task.models}) == 3
    rng = np.random.default_rng(1)
    sheets = set()
    for _ in range(70):  # two autoresets: new sheets mid-batch
        a = rng.uniform(-1, 1, native.action_space.shape).astype(np.float32)
        o1, r1, t1, u1, i1 = native.step(a)
        o2, r2, t2, u2, i2 = sync.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_allclose(r1, r2, rtol=0, atol=1e-12)
        assert len(i1["cbf"]["status"]) == 3
        sheets |= {(sc.sheet.stiffness, sc.grasp) for sc in task.core.scenarios}
    assert len(sheets) >= 6


def test_sb3_vec_env_adapter_and_batched_shield():
    native = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="vector_entry_point",
                          flat_info=False, scenario="random", hold_time=0.05)
    venv = SB3VecEnv(CBFSafetyVectorFilter(native), seed=0)
    obs = venv.reset()
    assert obs.shape == (4, native.single_observation_space.shape[0])
    policy = NominalPolicy(native)
    for _ in range(10):
        obs, rewards, dones, infos = venv.step(policy.predict(obs)[0])
        assert rewards.shape == (4,) and len(infos) == 4
        assert set(infos[0]["cbf"]) == {"status", "slack", "correction", "active", "solve_time",
                                        "cbf_slack", "reason", "resolving", "certified",
                                        "backup", "promise_broken", "model_error", "tube",
                                        "broken_promises"}
        assert "cost" in infos[0] and "errors" in infos[0]


def test_bad_actions_raise_and_out_of_range_clips():
    env = make("static")
    env.reset(seed=0)
    for bad, match in [(np.full(5, np.nan, np.float32), "finite"),
                       (np.array([np.inf, 0, 0, 0, 0], np.float32), "finite"),
                       (np.zeros(4, np.float32), r"shape \(5,\)"),
                       (np.zeros(5, np.int64), "floating-point")]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    a, b = make("static"), make("static")
    a.reset(seed=0)
    b.reset(seed=0)
    big = np.array([5.0, -7.0, 0.0, 3.0, 0.2], np.float32)
    np.testing.assert_array_equal(a.step(big)[0], b.step(np.clip(big, -1, 1))[0])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="action_mode must be one of"):
        gym.make(ENV_ID, action_mode="joints")
    with pytest.raises(ValueError, match="scenario must be one of"):
        gym.make(ENV_ID, scenario="nowhere")
    with pytest.raises(ValueError, match="unknown key"):
        gym.make(ENV_ID, scenario={"base": "static", "speed": 3})


def test_info_keys_and_reward_terms():
    env = make("random", shield=True, timing=True)
    _, info = env.reset(seed=0)
    obs, reward, *_, info = env.step(env.action_space.sample())
    for key in ("cost", "min_clearance", "is_success", "errors", "sim_diverged", "cbf"):
        assert key in info
    assert set(info["errors"]) == {"center", "dims", "yaw"}
    assert info["cbf"]["solve_time"] > 0
    terms = sum(info[k] for k in ("reward_progress", "reward_collision", "reward_action",
                                  "reward_success"))
    assert reward == pytest.approx(terms)
    assert env.spec.kwargs["scenario"] == "random"
    assert any(s.name == "CBFSafetyFilter" and s.kwargs["residual"] == "drop"
               for s in env.spec.additional_wrappers)


def test_composes_with_standard_wrappers():
    env = gym.make(ENV_ID, scenario="random", max_episode_steps=30)
    env = gym.wrappers.RecordEpisodeStatistics(CBFSafetyFilter(env))
    env = gym.wrappers.NormalizeObservation(env)
    env.reset(seed=0)
    for _ in range(40):
        *_, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            assert "episode" in info
            break
    else:
        pytest.fail("TimeLimit did not truncate")


def test_rgb_array_render():
    env = gym.make(ENV_ID, scenario="dynamic", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 5  # not a blank picture


def test_scenario_files_load(tmp_path):
    path = tmp_path / "task.yaml"
    path.write_text("base: static\ntarget:\n  position: [6.0, 2.0]\nduration: 50\n")
    env = gym.make(ENV_ID, scenario=str(path))
    env.reset(seed=0)
    assert env.unwrapped.scenario.target.position == (6.0, 2.0)
    (tmp_path / "task.json").write_text('{"base": "dynamic", "sensing_range": 3.0}')
    assert gym.make(ENV_ID, scenario=str(tmp_path / "task.json")).unwrapped.scenario \
        .sensing_range == 3.0


def test_random_material_and_grasp_vary_per_episode():
    from dbb_gym.engine.generator import RandomScenarioGenerator

    gen = RandomScenarioGenerator(random_material=True, random_grasp=True)
    env = gym.make(ENV_ID, scenario=gen)
    seen = set()
    for seed in range(3):
        env.reset(seed=seed)
        sc = env.unwrapped.scenario
        seen.add((sc.sheet.stiffness, sc.grasp))
        env.step(env.action_space.sample())
    assert len(seen) == 3


def test_nominal_policy_is_scored_by_sb3_evaluate_policy():
    from stable_baselines3.common.evaluation import evaluate_policy

    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="random", max_episode_steps=50))
    mean, std = evaluate_policy(NominalPolicy(env), env, n_eval_episodes=2, warn=False)
    assert np.isfinite(mean) and np.isfinite(std)


def test_human_render_mode(monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    env = gym.make(ENV_ID, scenario="static", render_mode="human")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.close()


def test_shields_are_importable_from_dbb_gym_safety():
    from dbb_gym.cbf.filter import CBFQPFilter as qp
    from dbb_gym.envs.parallel_env import ParallelCBFSafetyFilter as parallel
    from dbb_gym.envs.shields import CBFSafetyFilter as single
    from dbb_gym.envs.shields import CBFSafetyVectorFilter as vector
    from dbb_gym.safety import (
        CBFQPFilter,
        CBFSafetyFilter,
        CBFSafetyVectorFilter,
        ParallelCBFSafetyFilter,
    )

    assert (CBFQPFilter, CBFSafetyFilter, CBFSafetyVectorFilter, ParallelCBFSafetyFilter) == \
        (qp, single, vector, parallel)


# ---------------------------------------------------------------- seams found as a user (issue 25)
@pytest.mark.parametrize("vectorization_mode", ["vector_entry_point", "sync"])
@pytest.mark.parametrize("time_feature", ["episode", "scenario"])
def test_make_and_make_vec_with_max_episode_steps_give_the_same_observations(
        vectorization_mode, time_feature):
    """gym.make keeps max_episode_steps for its TimeLimit; the env still learns the limit,
    so that B single envs seeded seed + i and the vector env agree step for step."""
    kwargs = {"scenario": "random", "max_episode_steps": 6, "time_feature": time_feature}
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode=vectorization_mode, **kwargs)
    singles = [gym.make(ENV_ID, **kwargs) for _ in range(3)]
    assert all(e.unwrapped.task.config.max_episode_steps == 6 for e in singles)
    obs, _ = venv.reset(seed=40)
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(obs[i], env.reset(seed=40 + i)[0])
    rng = np.random.default_rng(0)
    for _ in range(6):
        actions = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        obs, _, _, trunc, infos = venv.step(actions)
        final = infos.get("final_obs", obs)  # same-step autoreset: the ended episode's last
        for i, env in enumerate(singles):
            single_obs, _, _, single_trunc, _ = env.step(actions[i])
            np.testing.assert_allclose(final[i] if trunc[i] else obs[i], single_obs, atol=1e-6)
            assert single_trunc == trunc[i]
    assert trunc.all()


def test_the_time_limit_of_gym_make_is_the_envs_own():
    env = gym.make(ENV_ID, max_episode_steps=4)
    assert env.spec.max_episode_steps == 4 and env.unwrapped.task.config.max_episode_steps == 4
    obs, _ = env.reset(seed=0)
    steps = 0
    while True:
        obs, _, term, trunc, _ = env.step(np.zeros(5, np.float32))
        steps += 1
        if term or trunc:
            break
    assert steps == 4
    assert gym.make(ENV_ID).unwrapped.task.config.max_episode_steps is None
    assert gym.make(ENV_ID, max_episode_steps=-1).unwrapped.task.config.max_episode_steps \
        is None
    assert dbb_gym.envs.DeformableTransportEnv().task.config.max_episode_steps is None
    # An id registered with a limit: its TimeLimit and the env agree too.
    gym.register("dbb_gym_test/Short-v0", entry_point=gym.spec(ENV_ID).entry_point,
                 max_episode_steps=7)
    try:
        short = gym.make("dbb_gym_test/Short-v0")
        assert short.unwrapped.task.config.max_episode_steps == 7
        assert gym.make("dbb_gym_test/Short-v0", max_episode_steps=3
                        ).unwrapped.task.config.max_episode_steps == 3
    finally:
        del gym.registry["dbb_gym_test/Short-v0"]
