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
