"""Options for learning: residual policies, the fast nominal gains, the time feature, the
precision and correction rewards, and the evaluation's intervals."""

import gymnasium as gym
import numpy as np
import pytest

from dbb_gym import ENV_ID
from dbb_gym.control.nominal import FAST_TRANSLATION, NominalGains
from dbb_gym.envs.residual import ResidualAction, ResidualVectorAction
from dbb_gym.policies import DecentralisedNominalPolicy, NominalPolicy
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter


def test_fast_gains_keep_deformation_and_rotation_gains():
    base = NominalGains.preset("dynamic")
    fast = base.fast()
    assert (fast.k1t, fast.k2t) == FAST_TRANSLATION
    assert (fast.k1d, fast.k2d, fast.k1r, fast.k2r) == (base.k1d, base.k2d, base.k1r, base.k2r)


def test_policies_take_a_gain_name():
    env = gym.make(ENV_ID, scenario="static")
    scenario = env.unwrapped.task.template.gains
    assert NominalPolicy(env).gains == scenario == NominalPolicy(env, gains="paper").gains
    assert NominalPolicy(env, gains="fast").gains == scenario.fast()
    assert NominalPolicy(env, gains="realistic").gains == NominalGains.preset("realistic")
    with pytest.raises(ValueError, match="gains must be"):
        NominalPolicy(env, gains="slow")
    from dbb_gym import marl

    penv = marl.parallel_env(scenario="static")
    assert DecentralisedNominalPolicy(penv, gains="fast").gains == scenario.fast()


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_a_zero_residual_is_the_nominal_controller(mode):
    """Shielded both ways round: ResidualAction(shield(env)) with zero actions steps as the
    fast nominal policy through the shield does."""
    make = lambda: CBFSafetyFilter(gym.make(ENV_ID, scenario="random", action_mode=mode))  # noqa: E731
    residual, plain = ResidualAction(make(), gains="fast", scale=0.5), make()
    policy = NominalPolicy(plain, gains="fast")
    o1, _ = residual.reset(seed=3)
    o2, _ = plain.reset(seed=3)
    zero = np.zeros(residual.action_space.shape, np.float32)
    for _ in range(30):
        o1, r1, *_ = residual.step(zero)
        o2, r2, *_ = plain.step(policy.predict(o2)[0])
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


def test_residual_vector_wrapper_adds_the_scaled_action():
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    wrapped = ResidualVectorAction(CBFSafetyVectorFilter(venv), gains="paper", scale=0.25)
    obs, _ = wrapped.reset(seed=0)
    a = np.full((3, 5), 0.4, np.float32)
    expect = np.clip(NominalPolicy(venv).predict(obs)[0] + 0.25 * a, -1, 1)
    np.testing.assert_allclose(wrapped._applied(a), expect, atol=1e-6)
    wrapped.step(a)
    with pytest.raises(ValueError, match="scale"):
        ResidualAction(gym.make(ENV_ID), scale=-1.0)
    with pytest.raises(RuntimeError, match="reset"):
        ResidualAction(gym.make(ENV_ID)).step(np.zeros(5, np.float32))


def test_time_feature_options():
    from dbb_gym.engine.task import TaskBatch

    index = None
    for kind, expect in [("scenario", 10 * 0.05 / 300.0), ("episode", 10 / 40), ("none", 0.0)]:
        task = TaskBatch(scenario="static", max_episode_steps=40, time_feature=kind)
        task.reset(np.ones(1, bool), [np.random.default_rng(0)])
        for _ in range(10):
            task.step(np.zeros((1, 5)))
        index = task.layout.box_part.start + 18
        assert task.observation()[0, index] == pytest.approx(expect, rel=1e-6)
    with pytest.raises(ValueError, match="time_feature"):
        TaskBatch(scenario="static", time_feature="wall")


def test_precision_and_correction_rewards():
    """Both terms are off by default; on, they pay precision and charge the shield's change."""
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"))
    weighted = CBFSafetyFilter(gym.make(ENV_ID, scenario="static",
                                        reward_weights={"precision": 2.0, "correction": 5.0}))
    env.reset(seed=0)
    weighted.reset(seed=0)
    push = np.array([0, 0, 0, 1, 1], np.float32)  # full translation: the shield steps in
    seen_correction, best_precision = False, 0.0
    for _ in range(400):
        _, r, *_, info = env.step(push)
        _, rw, *_, info_w = weighted.step(push)
        assert info["reward_precision"] == 0.0 and info["reward_correction"] == 0.0
        assert info_w["reward_precision"] in (0.0, pytest.approx(2 / 3), pytest.approx(4 / 3),
                                              pytest.approx(2.0))
        assert info_w["reward_correction"] <= 0.0
        seen_correction |= info_w["reward_correction"] < 0.0
        best_precision = max(best_precision, info_w["reward_precision"])
        terms = sum(v for k, v in info_w.items() if k.startswith("reward_"))
        assert rw == pytest.approx(terms)
    assert seen_correction and best_precision > 0.0


def test_wilson_interval_worked_values():
    from dbb_gym.evaluation import wilson_interval

    assert wilson_interval(19, 32) == pytest.approx((0.4226, 0.7448), abs=1e-3)
    assert wilson_interval(0, 32) == pytest.approx((0.0, 0.1072), abs=1e-3)
    assert wilson_interval(32, 32)[1] == 1.0 and wilson_interval(0, 0) == (0.0, 1.0)


def test_summary_pools_seeds_and_reports_success_within_the_horizon():
    from dbb_gym.evaluation import PolicySpec, evaluate, evaluation_scenarios, summarise

    scenarios = evaluation_scenarios(2, seed=5)[-2:]
    specs = [PolicySpec("fast-nominal", shield=True), PolicySpec("nominal", shield=True,
                                                                 label="twin"),
             PolicySpec("nominal", shield=True, label="twin")]  # two "seeds" of one row
    rows = evaluate(specs, scenarios, max_seconds=60.0, progress=False, horizon=30.0)
    summary = {r["policy"]: r for r in summarise(rows)}
    assert summary["twin+shield"]["scenarios"] == 4 and summary["twin+shield"]["episodes"] == 4
    fast = summary["fast-nominal+shield"]
    lo, hi = fast["success_ci"]
    assert lo <= fast["success_rate"] <= hi
    assert fast["success_at_horizon"] <= fast["success_rate"]
    for r in rows:
        assert r["success_at_horizon"] <= r["success_rate"]
        if r["success_rate"] and r["time_to_target"] <= 30.0:
            assert r["success_at_horizon"] == r["success_rate"]


def test_the_summary_gives_the_median_time_over_the_tasks_reached():
    from dbb_gym.evaluation import summarise, summary_columns

    def row(scenario, time):
        return {"policy": "p", "scenario": scenario, "episodes": 1,
                "success_rate": float(time is not None), "collision_rate": 0.0,
                "worst_clearance": 0.2, "error_center": 0.1, "error_yaw": 0.0,
                "interventions_per_step": 0.5, "time_to_target": time}

    rows = [row("random-0", 40.0), row("random-1", None), row("random-2", 10.0),
            row("random-3", 31.0)]
    (summary,) = summarise(rows)
    assert summary["median_time_to_target"] == 31.0  # of 10, 31, 40; the miss left out
    assert ("median_time_to_target", "median t (s)") in summary_columns([summary])
    (none,) = summarise([row("random-0", None)])
    assert none["median_time_to_target"] is None


def test_default_time_feature_spans_the_episode():
    from dbb_gym.engine.config import TaskConfig

    assert TaskConfig().time_feature == "episode"


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_observed_correction_is_the_shields_last_change(mode):
    """With observe_correction the flat observation ends with a_safe - a of the last step
    (0 after a reset and without a shield), and info["applied_action"] is a_safe."""
    plain = gym.make(ENV_ID, scenario="static", action_mode=mode)
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static", action_mode=mode,
                                   observe_correction=True))
    dim = env.action_space.shape[0]
    assert env.observation_space.shape[0] == plain.observation_space.shape[0] + dim
    layout = env.unwrapped.task.layout
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[layout.correction], 0.0)
    rng = np.random.default_rng(1)
    changed = False
    for _ in range(60):
        a = rng.uniform(-1, 1, dim).astype(np.float32)
        obs, *_, info = env.step(a)
        expect = np.asarray(info["applied_action"]) - a
        np.testing.assert_allclose(obs[layout.correction], expect, atol=1e-6)
        changed |= np.abs(expect).max() > 1e-3
    assert changed  # random actions get corrected
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs[layout.correction], 0.0)
    plain.reset(seed=0)
    _, *_, info = plain.step(np.full(dim, 3.0, np.float32))  # unshielded: the clipped action
    np.testing.assert_array_equal(info["applied_action"], 1.0)
    parts = gym.make(ENV_ID, scenario="static", observe_correction=True,
                     observation_mode="dict")
    assert parts.observation_space["correction"].shape == (5,)
    assert parts.observation_space.contains(parts.reset(seed=0)[0])
    with pytest.raises(ValueError, match="observe_correction"):
        gym.make(ENV_ID, observe_correction="yes")


def test_agents_observe_their_own_correction():
    from dbb_gym import marl

    penv = marl.parallel_env(scenario="static", shield=True, observe_correction=True)
    base = marl.parallel_env(scenario="static", shield=True)
    agent = penv.possible_agents[1]
    assert penv.observation_space(agent).shape[0] == base.observation_space(agent).shape[0] + 2
    obs, _ = penv.reset(seed=0)
    rng = np.random.default_rng(2)
    for _ in range(30):
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in penv.agents}
        obs, _, _, _, infos = penv.step(actions)
        own = infos[agent]["applied_action"] - actions[agent]
        layout = penv.unwrapped.task.layout
        size = layout.agent_size() - 2  # box, own gripper, K slots, then the correction
        np.testing.assert_allclose(obs[agent][size:size + 2], own, atol=1e-6)


def test_residual_reports_the_applied_action_in_its_own_space():
    """Unshielded, the applied action maps back to the agent's own where nothing clipped."""
    env = ResidualAction(gym.make(ENV_ID, scenario="static"), gains="fast", scale=0.5)
    obs, _ = env.reset(seed=0)
    base = NominalPolicy(env, gains="fast").predict(obs)[0]
    a = np.array([0.1, -0.2, 0.05, 0.3, -0.1], np.float32)
    *_, info = env.step(a)
    free = np.abs(base + 0.5 * a) < 1.0
    assert free.sum() >= 3
    np.testing.assert_allclose(info["applied_action"][free], a[free], atol=1e-6)
    np.testing.assert_allclose(info["applied_action"],
                               (np.clip(base + 0.5 * a, -1, 1) - base) / 0.5, atol=1e-6)
    venv = ResidualVectorAction(gym.make_vec(ENV_ID, num_envs=2,
                                             vectorization_mode="vector_entry_point"),
                                gains="fast", scale=0.5)
    obs, _ = venv.reset(seed=0)
    base = NominalPolicy(venv, gains="fast").predict(obs)[0]
    both = np.stack([a, -a])
    *_, infos = venv.step(both)
    np.testing.assert_allclose(infos["applied_action"],
                               (np.clip(base + 0.5 * both, -1, 1) - base) / 0.5, atol=1e-6)


def test_training_on_the_applied_action():
    """The rollout PPO learns from holds the shield's safe actions and their log-probs."""
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from dbb_gym.envs.sb3 import SB3VecEnv
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.training import applied_action_callback

    torch.set_num_threads(1)
    venv = SB3VecEnv(CBFSafetyVectorFilter(DeformableTransportVectorEnv(2, scenario="static")),
                     seed=0)

    class Record(BaseCallback):
        applied: list = []

        def _on_step(self) -> bool:
            self.applied.append(np.stack([i["applied_action"] for i in self.locals["infos"]]))
            return True

    record = Record()
    # learning rate 0: the policy after training is the one that collected the rollout
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, learning_rate=0.0,
                seed=0, policy_kwargs={"log_std_init": 0.5})
    model.learn(64, callback=CallbackList([applied_action_callback(), record]))
    buffer = model.rollout_buffer  # flattened by training: env-major
    applied = np.stack(record.applied[-32:]).swapaxes(0, 1).reshape(64, 5)
    np.testing.assert_allclose(buffer.actions, applied, atol=1e-6)
    assert np.abs(buffer.actions).max() <= 1.0  # sampled actions exceed 1, safe ones do not
    with torch.no_grad():
        _, log_prob, _ = model.policy.evaluate_actions(
            torch.as_tensor(buffer.observations.reshape(64, -1)),
            torch.as_tensor(buffer.actions.reshape(64, -1)))
    np.testing.assert_allclose(buffer.log_probs.reshape(-1), log_prob.numpy(), rtol=1e-4,
                               atol=1e-4)


def test_residual_over_shared_parameter_slots_corrects_the_decentralised_controller():
    """Zero corrections step as the decentralised fast nominal controller does; a
    ResidualPolicy gives the action the wrapper applies."""
    pytest.importorskip("stable_baselines3")
    from dbb_gym.envs.residual import ResidualPolicy
    from dbb_gym.envs.sb3 import ResidualVecEnv
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    make = lambda: SharedParameterVecEnv(2, seed=4, shield=True, scenario="random")  # noqa: E731
    wrapped, plain = ResidualVecEnv(make(), gains="fast", scale=0.4, fade=0.5), make()
    nominal = DecentralisedNominalPolicy(plain, gains="fast")
    o1, o2 = wrapped.reset(), plain.reset()
    zero = np.zeros((wrapped.num_envs, 2), np.float32)
    for _ in range(20):
        o1, r1, *_ = wrapped.step(zero)
        o2, r2, *_ = plain.step(nominal.predict(o2)[0])
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)

    class Constant:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.full((len(obs), 2), 0.5, np.float32), state

    policy = ResidualPolicy(Constant(), DecentralisedNominalPolicy(wrapped.venv, gains="fast"),
                            scale=0.4, fade=0.5)
    expect = policy.predict(o1)[0]
    np.testing.assert_allclose(wrapped._applied(np.full((len(o1), 2), 0.5)), expect)
    far = wrapped.authority(o1) == 1.0
    near_nominal = nominal.predict(o1)[0]
    np.testing.assert_allclose(expect[~far & (wrapped.authority(o1) == 0.0)],
                               near_nominal[~far & (wrapped.authority(o1) == 0.0)])


def test_box_space_residual_corrects_each_grippers_box_input():
    """space="box": a zero correction is the decentralised controller; corrections the
    agents of a task agree on give accelerations of one box input (the fit of one u to the
    team's rows leaves nothing), disagreeing ones do not; the applied action maps back to
    an agent action whose row gives it; a ResidualPolicy applies the same."""
    pytest.importorskip("stable_baselines3")
    from dbb_gym.envs.residual import ResidualPolicy
    from dbb_gym.envs.sb3 import ResidualVecEnv
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    tasks, n = 3, 4
    make = lambda: SharedParameterVecEnv(tasks, seed=7, shield=True, scenario="random")  # noqa: E731
    wrapped, plain = ResidualVecEnv(make(), gains="fast", scale=0.5, space="box"), make()
    assert wrapped.action_space.shape == (5,)
    nominal = DecentralisedNominalPolicy(plain, gains="fast")
    o1, o2 = wrapped.reset(), plain.reset()
    for _ in range(10):
        o1, r1, _, infos = wrapped.step(np.zeros((wrapped.num_envs, 5), np.float32))
        o2, r2, *_ = plain.step(nominal.predict(o2)[0])
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)

    obs = np.asarray(o1, np.float64)
    rng = np.random.default_rng(0)
    jac = nominal.row_jacobian(obs).reshape(tasks, n * 2, 5)
    base = wrapped._applied(np.zeros((wrapped.num_envs, 5))).astype(np.float64)
    gain = 0.5 * nominal.box_unit
    for agree in (True, False):
        delta = rng.uniform(-0.2, 0.2, (tasks, 1 if agree else n, 5))
        delta = np.broadcast_to(delta, (tasks, n, 5)).reshape(-1, 5)
        change = (wrapped._applied(delta) - base).reshape(tasks, n * 2)
        assert np.abs(base).max() < 1.0 - 0.1
        for t in range(tasks):
            u, *_ = np.linalg.lstsq(jac[t], change[t], rcond=None)
            misfit = np.linalg.norm(jac[t] @ u - change[t])
            if agree:
                assert misfit < 1e-5
                np.testing.assert_allclose(u, gain * delta[t * n], atol=1e-4)
            else:
                assert misfit > 1e-3

    delta = rng.uniform(-1.0, 1.0, (wrapped.num_envs, 5))
    *_, infos = wrapped.step(delta.astype(np.float32))
    rows, checked = nominal.row_jacobian(obs) * gain, 0
    for i, info in enumerate(infos):
        if "applied_action" in info and "terminal_observation" not in info:
            agent = info["applied_action"]
            assert agent.shape == (5,) and np.abs(agent).max() <= 1.0
            if np.abs(agent).max() < 1.0 and np.abs(wrapped._accel[i]).max() < 1.0:
                checked += 1  # the agent's change moves its row by the shield's change
                np.testing.assert_allclose(rows[i] @ (agent - delta[i]),
                                           info["shield_correction"], atol=1e-5)
    assert checked >= 4

    class Constant:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.full(np.shape(obs)[:-1] + (5,), 0.3, np.float32), state

    policy = ResidualPolicy(Constant(), DecentralisedNominalPolicy(wrapped.venv, gains="fast"),
                            scale=0.5, space="box")
    now = wrapped._obs
    expect = policy.predict(now)[0]
    assert expect.shape == (wrapped.num_envs, 2)
    np.testing.assert_allclose(wrapped._applied(np.full((len(now), 5), 0.3)), expect,
                               atol=1e-6)  # the model acts in float32
    np.testing.assert_allclose(policy.predict(now[0])[0], expect[0])


def test_box_space_residual_needs_agent_observations():
    with pytest.raises(ValueError, match="space='box'"):
        ResidualAction(gym.make(ENV_ID, scenario="static"), space="box")
    with pytest.raises(ValueError, match="space must be one of"):
        ResidualAction(gym.make(ENV_ID, scenario="static"), space="gripper")


def test_residual_fade_leaves_the_last_approach_to_the_nominal_controller():
    env = ResidualAction(gym.make(ENV_ID, scenario="static"), gains="fast", scale=1.0, fade=1.0)
    layout = env.unwrapped.task.layout
    obs = np.zeros((4, layout.size), np.float32)
    for k, distance in enumerate([0.0, 0.9, 1.5, 3.0]):  # |e_c| in metres, along x
        obs[k, layout.box_part.start] = distance / layout.length
    np.testing.assert_allclose(env.authority(obs), [0.0, 0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match="fade"):
        ResidualAction(gym.make(ENV_ID), fade=-1.0)


def test_a_recipe_expands_in_front_of_the_other_arguments():
    from dbb_gym.training import RESIDUAL_RECIPE, with_recipe

    assert with_recipe(["--seed", "1"]) == ["--seed", "1"]
    assert with_recipe(["--recipe", "residual", "--gamma", "0.9"]) == [
        *RESIDUAL_RECIPE, "--recipe", "residual", "--gamma", "0.9"]  # later ones win
    assert with_recipe(["--recipe=residual"])[:len(RESIDUAL_RECIPE)] == list(RESIDUAL_RECIPE)
    with pytest.raises(SystemExit, match="recipe"):
        with_recipe(["--recipe", "fastest"])


def test_held_out_and_validation_tasks():
    """The held-out stream is not an integer-seeded environment's; presets optional."""
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.evaluation import evaluation_scenarios

    held_out = evaluation_scenarios(3)
    assert [name for name, _ in held_out] == ["static", "dynamic", "realistic", "random-0",
                                              "random-1", "random-2"]
    alone = evaluation_scenarios(3, presets=False)
    assert [sc for _, sc in alone] == [sc for _, sc in held_out[3:]]
    assert evaluation_scenarios(3, seed=2026, presets=False)[0][1] != alone[0][1]
    generator = RandomScenarioGenerator(difficulty=0.5)
    trained_on = {generator(np.random.default_rng(seed)) for seed in range(50)}
    assert not trained_on & {sc for _, sc in alone}
    with pytest.raises(ValueError, match="num_random"):
        evaluation_scenarios(-1)


def test_residual_vec_env_pickles_and_steps_alike():
    """SB3's VecEnvWrapper keeps a mappingproxy; ResidualVecEnv drops and rebuilds it."""
    pytest.importorskip("stable_baselines3")
    import pickle

    from dbb_gym.envs.sb3 import ResidualVecEnv
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    env = ResidualVecEnv(SharedParameterVecEnv(2, seed=1, shield=True, scenario="random"),
                         gains="fast", scale=0.5)
    env.reset()
    copy = pickle.loads(pickle.dumps(env))
    action = np.full((env.num_envs, 2), 0.3, np.float32)
    np.testing.assert_array_equal(env.step(action)[0], copy.step(action)[0])
    assert copy.get_attr("num_agents") == env.get_attr("num_agents")


def test_the_evaluation_rebuilds_a_runs_agent_sensing(tmp_path):
    """A run trained on the team's detections is evaluated on them, and says so."""
    import json

    from dbb_gym.evaluation import PolicySpec

    summary = {"args": {"algo": "mappo", "policies": "shared", "residual": "fast",
                        "residual_space": "box", "agent_sensing": "shared", "shield": True,
                        "total_timesteps": 4_000_000, "time_feature": "episode"}}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    spec = PolicySpec("marl-model", True, path=str(tmp_path / "actor.pt2"))
    assert spec.name == "mappo-shared-residual-box-sensing(shield-trained 4M)+shield"
    assert spec.observation_options()["agent_sensing"] == "shared"
    summary["args"].pop("agent_sensing")  # runs before the option: their own detections
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert spec.observation_options()["agent_sensing"] == "own"
    assert "-sensing" not in spec.name
