import functools
import pickle
import types

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import max_cycles_test, parallel_api_test, parallel_seed_test, render_test

import dbb_gym
from dbb_gym import marl
from dbb_gym.envs.parallel_env import ParallelCBFSafetyFilter
from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv
from dbb_gym.policies import DecentralisedNominalPolicy, NominalPolicy
from dbb_gym.safety import CBFSafetyFilter


def module(shield, scenario="random"):
    kw = {"scenario": scenario, "shield": shield}  # the default shield: deterministic infos
    return types.SimpleNamespace(parallel_env=functools.partial(marl.parallel_env, **kw),
                                 env=functools.partial(marl.env, **kw))


@pytest.mark.parametrize("shield", [False, True])
def test_pettingzoo_checkers(shield):
    mod = module(shield)
    parallel_api_test(mod.parallel_env(), num_cycles=40)
    parallel_seed_test(mod.parallel_env, num_cycles=20)
    max_cycles_test(mod)
    render_test(lambda render_mode=None: mod.env(render_mode=render_mode))


@pytest.mark.parametrize("scenario", ["static", "realistic"])
def test_agents_spaces_state_and_pickling(scenario):
    penv = dbb_gym.parallel_env(scenario=scenario, max_cycles=5, flat_info=False)
    n = len(penv.possible_agents)
    assert penv.possible_agents == [f"gripper_{i}" for i in range(n)]
    agent = penv.possible_agents[0]
    assert penv.observation_space(agent) is penv.observation_space(agent)
    assert penv.action_space(agent) is penv.action_space(agent)
    obs, infos = penv.reset(seed=0)
    assert penv.state().shape == penv.state_space.shape
    assert set(infos[agent]) >= {"cost", "min_clearance", "errors"}
    clone = pickle.loads(pickle.dumps(penv))
    for _ in range(5):
        actions = {a: penv.action_space(a).sample() for a in penv.agents}
        out = penv.step(actions)
        out2 = clone.step(actions)
        np.testing.assert_array_equal(out[0][agent], out2[0][agent])
    assert penv.agents == []  # finished agents leave


def test_three_and_five_gripper_layouts():
    for grasp, n in (("three", 3), ("five", 5)):
        penv = dbb_gym.parallel_env(scenario={"base": "static", "grasp": grasp})
        assert len(penv.possible_agents) == n
        penv.reset(seed=0)
        penv.step({a: np.zeros(2, np.float32) for a in penv.agents})


def test_parallel_and_gymnasium_give_the_same_trajectory():
    penv = dbb_gym.parallel_env(scenario="random")
    genv = gym.make(dbb_gym.ENV_ID, scenario="random", action_mode="grippers")
    obs, _ = penv.reset(seed=3)
    gobs, _ = genv.reset(seed=3)
    np.testing.assert_array_equal(penv.state(), gobs)
    rng = np.random.default_rng(0)
    for _ in range(100):
        joint = rng.uniform(-1, 1, 2 * len(penv.possible_agents)).astype(np.float32)
        obs, rewards, *_ = penv.step({a: joint[2 * i:2 * i + 2]
                                      for i, a in enumerate(penv.possible_agents)})
        gobs, reward, *_ = genv.step(joint)
        np.testing.assert_array_equal(penv.state(), gobs)
        assert rewards["gripper_0"] == reward


def random_episode_clearance(penv, seed, action_seed):
    rng = np.random.default_rng(action_seed)
    _, infos = penv.reset(seed=seed)
    lowest = infos["gripper_0"]["min_clearance"]
    while penv.agents:
        _, _, _, _, infos = penv.step({a: rng.uniform(-1, 1, 2).astype(np.float32)
                                       for a in penv.agents})
        lowest = min(lowest, infos["gripper_0"]["min_clearance"])
    return lowest


def test_random_joint_actions_under_the_parallel_shield_never_collide_on_presets():
    for scenario in ("static", "dynamic", "realistic"):
        penv = marl.parallel_env(scenario=scenario, shield=True)
        assert random_episode_clearance(penv, seed=0, action_seed=5) >= 0.0, scenario


@pytest.mark.slow
def test_random_joint_actions_under_the_parallel_shield_never_collide_on_20_random():
    shielded = [random_episode_clearance(marl.parallel_env(scenario="random", shield=True),
                                         seed=200 + k, action_seed=k) for k in range(20)]
    assert min(shielded) >= 0.0, shielded
    # The same tasks and actions collide without the shield (one collision shows it).
    assert any(random_episode_clearance(marl.parallel_env(scenario="random"), seed=200 + k,
                                        action_seed=k) < 0.0 for k in range(20))


def test_decentralised_nominal_reproduces_the_centralised_result_on_static():
    penv = ParallelCBFSafetyFilter(dbb_gym.parallel_env(scenario="static", flat_info=False))
    central = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static",
                                       action_mode="grippers"))
    policy = NominalPolicy(central)
    local = DecentralisedNominalPolicy(penv)
    obs, _ = penv.reset(seed=0)
    cobs, _ = central.reset(seed=0)
    agents = list(penv.possible_agents)
    while penv.agents:
        actions = {a: local.predict(obs[a])[0] for a in agents}  # each from its own obs
        joint = policy.predict(cobs)[0]
        np.testing.assert_allclose(np.concatenate([actions[a] for a in agents]), joint,
                                   atol=1e-6)
        obs, _, terms, truncs, infos = penv.step(actions)
        cobs, _, term, trunc, cinfo = central.step(joint)
    # Both end the same way (whether this one episode succeeds is not the claim here: the
    # nominal controller's success is checked over starts in test_env_safety).
    assert terms[agents[0]] == term and truncs[agents[0]] == trunc
    assert infos[agents[0]]["is_success"] == cinfo["is_success"]
    assert infos[agents[0]]["errors"] == pytest.approx(cinfo["errors"], abs=1e-6)


def test_shared_parameter_vec_env():
    from stable_baselines3.common.env_checker import check_env  # noqa: F401

    venv = SharedParameterVecEnv(3, seed=0, shield=True, scenario="random", hold_time=0.05)
    obs = venv.reset()
    n = venv.num_agents
    assert venv.num_envs == 3 * n and obs.shape == (3 * n, venv.observation_space.shape[0])
    np.testing.assert_array_equal(obs[0, -n:], np.eye(n)[0])  # agent identity feature
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, rewards, dones, infos = venv.step(rng.uniform(-1, 1, (3 * n, 2)))
        assert rewards.shape == (3 * n,) and len(infos) == 3 * n
        assert np.all(rewards[:n] == rewards[0])  # team reward
        assert "cbf" in infos[0]
    actions, _ = DecentralisedNominalPolicy(venv).predict(obs)
    assert actions.shape == (3 * n, 2)


def test_reward_weights_dict_works_on_the_shared_parameter_vec_env():
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    venv = SharedParameterVecEnv(1, seed=0, scenario="static", reward_weights={"progress": 5.0})
    assert venv.task.weights.progress == 5.0
    venv.reset()
    venv.step_async(np.zeros((venv.num_envs, 2), np.float32))
    _, rewards, _, infos = venv.step_wait()
    assert rewards.shape == (venv.num_envs,) and "reward_progress" in infos[0]


def test_shared_parameter_vec_env_batches_random_sheets():
    """Domain randomisation keeps batching: every task draws its own material and grasp."""
    from dbb_gym.engine.generator import RandomScenarioGenerator

    gen = RandomScenarioGenerator(random_material=True, random_grasp=True)
    venv = SharedParameterVecEnv(3, seed=0, shield=True, scenario=gen, max_episode_steps=15)
    obs = venv.reset()
    sheets = {(sc.sheet, sc.grasp) for sc in venv.task.core.scenarios}
    assert len(sheets) == 3
    policy = DecentralisedNominalPolicy(venv)
    for _ in range(40):  # past two episode ends: new sheets drawn at the autoresets
        obs, rewards, dones, infos = venv.step(policy.predict(obs)[0])
        assert np.all(np.isfinite(obs)) and infos[0]["cbf"]["status"] in ("optimal", "relaxed")
        sheets |= {(sc.sheet, sc.grasp) for sc in venv.task.core.scenarios}
    assert len(sheets) >= 6


def test_the_random_policy_acts_in_one_agents_space_of_the_pettingzoo_env():
    from dbb_gym import marl
    from dbb_gym.policies import RandomPolicy

    penv = marl.parallel_env(scenario="static")
    obs, _ = penv.reset(seed=0)
    agent = penv.possible_agents[0]
    a, b = RandomPolicy(penv, seed=3), RandomPolicy(penv, seed=3)
    action = a.predict(obs[agent])[0]
    assert penv.action_space(agent).contains(action)
    assert np.array_equal(action, b.predict(obs[agent])[0])  # seeded


def test_every_task_argument_works_on_every_face():
    """The task arguments (TaskConfig's fields) on the Gymnasium, vector, PettingZoo and
    shared-parameter faces; the PettingZoo env names its own spelling of the limit."""
    import dataclasses

    from dbb_gym.engine.config import TaskConfig

    values = {"scenario": "random", "action_mode": "grippers", "control_dt": 0.1,
              "num_obstacles": 2, "max_obstacles": 5, "action_scale": 0.5,
              "success_tolerance": (0.2, 0.1, 0.05), "hold_time": 0.5,
              "terminate_on_collision": True, "reward_weights": {"progress": 5.0},
              "formation_gain": 0.5, "max_episode_steps": 2, "time_feature": "scenario",
              "observe_correction": True, "agent_sensing": "shared"}
    assert set(values) == {f.name for f in dataclasses.fields(TaskConfig)}
    for name, value in values.items():
        kw = {name: value}
        env = gym.make(dbb_gym.ENV_ID, **kw)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        venv = gym.make_vec(dbb_gym.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                            **kw)
        venv.reset(seed=0)
        venv.step(venv.action_space.sample())
        if name == "action_mode":
            continue  # the PettingZoo and shared faces act in "grippers" mode only
        if name == "max_episode_steps":
            with pytest.raises(TypeError, match="max_cycles"):
                dbb_gym.parallel_env(scenario="static", max_episode_steps=value)
            kw = {"max_cycles": value}
        penv = dbb_gym.parallel_env(**kw)
        penv.reset(seed=0)
        penv.step({a: penv.action_space(a).sample() for a in penv.agents})
    shared = SharedParameterVecEnv(2, seed=0, **{k: v for k, v in values.items()
                                                  if k != "action_mode"})
    shared.reset()
    shared.step(np.zeros((shared.num_envs, 2), np.float32))
    penv = dbb_gym.parallel_env(max_cycles=1, scenario="static")
    penv.reset(seed=0)
    penv.step({a: np.zeros(2, np.float32) for a in penv.agents})
    assert not penv.agents  # truncated after one cycle


@pytest.mark.parametrize("seed", [3, 11])
def test_agents_sense_their_own_obstacles_or_the_teams(seed):
    """``agent_sensing``: "own" slots are the nearest of what the agent's own gripper
    senses (eq.: |q_j - p_i| - rho_j <= R), "shared" ones the flat observation's, every
    step; the two differ on some steps (the team senses more than one gripper)."""
    from dbb_gym.engine.layout import BOX_FEATURES, GRIPPER_FEATURES

    differing = 0
    for sensing in ("own", "shared"):
        env = dbb_gym.parallel_env(scenario="random", agent_sensing=sensing)
        obs, _ = env.reset(seed=seed)
        task, rng = env.unwrapped.task, np.random.default_rng(seed)
        layout = task.layout
        slots = slice(BOX_FEATURES + GRIPPER_FEATURES, layout.agent_size())
        for _ in range(300):
            flat = layout.flat(task.snapshot, task.elapsed_fraction(), task.correction)[0]
            own = task.snapshot.sensed_by_gripper[0]  # (N, K)
            for i, agent in enumerate(env.agents):
                seen = obs[agent][slots]
                if sensing == "shared":
                    np.testing.assert_array_equal(seen, flat[layout.obstacles])
                else:
                    differing += not np.array_equal(seen, flat[layout.obstacles])
                    if not own[i].any():
                        assert not seen.any()  # nothing sensed, empty slots
            obs, *_ = env.step({a: rng.uniform(-0.3, 0.3, 2).astype(np.float32)
                                for a in env.agents})
            if not env.agents:
                break
    assert differing > 0
    with pytest.raises(ValueError, match="agent_sensing"):
        dbb_gym.parallel_env(agent_sensing="team")


def test_the_spaces_are_also_dicts_as_pettingzoo_users_read_them():
    from dbb_gym.marl import parallel_env

    for env in (parallel_env(scenario="static"), parallel_env(scenario="static", shield=True)):
        assert set(env.observation_spaces) == set(env.action_spaces) == set(env.possible_agents)
        for agent in env.possible_agents:
            assert env.observation_spaces[agent] == env.observation_space(agent)
            assert env.action_spaces[agent] == env.action_space(agent)


def test_team_evaluation_counts_task_episodes_not_slots():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecMonitor

    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv, evaluate_team_policy
    from dbb_gym.policies import DecentralisedNominalPolicy

    make = lambda: VecMonitor(SharedParameterVecEnv(  # noqa: E731
        2, seed=3, scenario="static", max_episode_steps=7))
    env = make()
    policy = DecentralisedNominalPolicy(env.unwrapped)
    returns, lengths = evaluate_team_policy(policy, env, n_eval_episodes=3,
                                            return_episode_rewards=True)
    assert lengths == [7, 7, 7] and len(returns) == 3
    slot_returns, _ = evaluate_policy(policy, make(), n_eval_episodes=3,
                                      return_episode_rewards=True)
    assert sorted(returns)[:2] == pytest.approx(sorted(slot_returns)[:2])  # the team's
    four, _ = evaluate_team_policy(policy, make(), n_eval_episodes=4,
                                   return_episode_rewards=True)
    mean, std = evaluate_team_policy(policy, make(), n_eval_episodes=4)
    assert (mean, std) == pytest.approx((np.mean(four), np.std(four)))
    with pytest.raises(TypeError, match="SharedParameterVecEnv"):
        evaluate_team_policy(policy, object())
    with pytest.raises(ValueError, match="n_eval_episodes"):
        evaluate_team_policy(policy, make(), n_eval_episodes=0)
