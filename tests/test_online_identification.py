"""Recursive least squares on J (dbb_gym.model.online): convergence, tracking, guards."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym.model.dbb import DBBModel
from dbb_gym.model.identification import least_squares
from dbb_gym.model.online import RecursiveLeastSquares, excitation_gate, identity_prior

TRUE_J = np.array([[0.81, 0.02, 0.0], [-0.19, 0.68, 0.0], [-0.09, -0.40, 0.0],
                   [0.01, -0.02, 0.98]])


def _inputs(rng, n):
    return rng.uniform(-1.0, 1.0, size=(n, 3)) * [0.4, 0.4, 0.3]


@given(seed=st.integers(0, 10_000))
@settings(max_examples=20, deadline=None)
def test_noise_free_measurements_recover_j(seed):
    rng = np.random.default_rng(seed)
    rls = RecursiveLeastSquares(identity_prior(), forgetting=1.0, prior_variance=1e6)
    for x in _inputs(rng, 60):
        rls.update(x[None], (TRUE_J @ x)[None])
    assert np.allclose(rls.J[0], TRUE_J, atol=1e-4)


def test_noisy_measurements_converge_like_batch_least_squares():
    rng = np.random.default_rng(0)
    X = _inputs(rng, 3000)
    Y = X @ TRUE_J.T + rng.normal(scale=0.01, size=(3000, 4))
    rls = RecursiveLeastSquares(identity_prior(), forgetting=1.0, prior_variance=1e6)
    for x, y in zip(X, Y, strict=True):
        rls.update(x[None], y[None])
    batch = least_squares(X, Y).interaction_matrix
    assert np.allclose(rls.J[0], batch, atol=1e-3)
    assert np.allclose(rls.J[0], TRUE_J, atol=0.01)
    assert np.all(rls.J[0, :3, 2] == 0.0)  # the structural zeros stay


def test_forgetting_tracks_a_changed_sheet():
    rng = np.random.default_rng(1)
    stiffer = TRUE_J * [[1.3], [1.3], [0.7], [1.0]]
    rls = RecursiveLeastSquares(TRUE_J, forgetting=0.98)
    for x in _inputs(rng, 400):
        rls.update(x[None], (stiffer @ x)[None])
    assert np.allclose(rls.J[0], stiffer, atol=1e-3)


def test_resting_inputs_leave_the_estimate_and_the_covariance_bounded():
    rls = RecursiveLeastSquares(TRUE_J, forgetting=0.9, max_trace=50.0)
    for _ in range(500):
        error = rls.update(np.zeros((1, 3)), np.full((1, 4), 0.3))
    assert np.array_equal(rls.J[0], TRUE_J)
    assert np.allclose(error, 0.3)
    rng = np.random.default_rng(2)
    for x in 1e-2 * _inputs(rng, 500):  # barely excited: P grows, the cap holds it
        rls.update(x[None], (TRUE_J @ x)[None])
    assert all(np.trace(P[0]) <= 50.0 + 1e-9 for P in rls.P)


def test_batch_mask_non_finite_data_and_reset():
    rng = np.random.default_rng(3)
    rls = RecursiveLeastSquares(identity_prior(), num_envs=3, forgetting=1.0,
                                prior_variance=1e6)
    for x in _inputs(rng, 80):
        y = TRUE_J @ x
        rls.update(np.tile(x, (3, 1)), np.stack([y, np.full(4, np.nan), y]),
                   mask=np.array([True, True, False]))
    assert np.allclose(rls.J[0], TRUE_J, atol=1e-4)
    assert np.array_equal(rls.J[1], identity_prior())  # non-finite data: no update
    assert np.array_equal(rls.J[2], identity_prior())  # masked out
    assert rls.updates.tolist() == [80, 0, 0]
    rls.reset([0])
    assert np.array_equal(rls.J[0], identity_prior()) and rls.updates[0] == 0
    assert all(isinstance(m, DBBModel) for m in rls.models())


@pytest.mark.parametrize("kwargs, match", [
    ({"forgetting": 0.0}, "forgetting"), ({"forgetting": 1.5}, "forgetting"),
    ({"prior_variance": 0.0}, "prior_variance"), ({"min_excitation": -1.0}, "min_excitation"),
    ({"max_trace": 0.0}, "max_trace"), ({"num_envs": 0}, "num_envs"),
    ({"trust": 0.0}, "trust"), ({"rows": ()}, "rows"), ({"rows": (0, 4)}, "rows")])
def test_bad_options_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RecursiveLeastSquares(TRUE_J, **kwargs)


@given(seed=st.integers(0, 10_000), trust=st.floats(0.05, 0.6))
@settings(max_examples=20, deadline=None)
def test_the_estimate_stays_in_the_trust_box_and_unlearned_rows_keep_the_prior(seed, trust):
    """Data from a J far from the prior: each learned entry stays within prior +- trust and
    ends near the truth clipped to it; the rows left out keep the prior.

    "Near": a row with no clipped entry is recovered (worst 0.0011 over 3,000 draws of seed
    and trust; 0.01 asked). A row with a clipped entry is not exactly the clipped truth:
    its other entries absorb, by the inputs' sample correlation, what the clipped one
    cannot fit (worst 0.022 over the same draws, hypothesis found 0.020 at seed 2064;
    0.05 asked)."""
    rng = np.random.default_rng(seed)
    prior = identity_prior()
    rls = RecursiveLeastSquares(prior, trust=trust, rows=(0, 1, 3))
    for x in _inputs(rng, 300):
        rls.update(x[None], (TRUE_J @ x)[None])
    J = rls.J[0]
    assert np.all(np.abs(J - prior) <= trust + 1e-12)
    assert np.array_equal(J[2], prior[2])  # d_z'' not learned
    low, high = prior - trust, prior + trust
    expected = np.clip(TRUE_J, low, high)
    clipped = ((TRUE_J < low) | (TRUE_J > high)).any(axis=1)
    for r in (0, 1, 3):
        np.testing.assert_allclose(J[r], expected[r], atol=0.05 if clipped[r] else 0.01)


def test_the_excitation_gate_scales_with_the_input_bound():
    assert excitation_gate(10.0) == pytest.approx(1e-3)  # the paper-scale presets
    assert excitation_gate(0.05) == pytest.approx(5e-5)  # the cloth
    with pytest.raises(ValueError, match="bound"):
        excitation_gate(0.0)


def test_the_online_shield_keeps_the_offline_models_rows_too(monkeypatch):
    """model="online": every step's CBF-QP gets the offline J as its second model."""
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.safety import CBFQPFilter, CBFSafetyFilter

    seen = []
    real = CBFQPFilter.filter_checked  # the shield's call

    def spy(self, *args, **kwargs):
        seen.append((args[7], kwargs.get("also_models", args[8] if len(args) > 8 else None)))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(CBFQPFilter, "filter_checked", spy)
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static"), model="online")
    env.reset(seed=0)
    offline = env.unwrapped.task.model
    for _ in range(5):
        env.step(np.zeros(5, np.float32))
    assert len(seen) == 5
    for models, also in seen:
        assert [m.interaction_matrix.tolist() for m in also] == [
            offline.interaction_matrix.tolist()]
        assert models is not None and models[0] is not offline


def test_a_prior_breaking_the_structure_is_refused():
    bad = TRUE_J.copy()
    bad[0, 2] = 0.1
    with pytest.raises(ValueError, match="k13"):
        RecursiveLeastSquares(bad)


def online_ratios(starts: tuple[float, ...]) -> np.ndarray:
    """``(starts, 2)``: per start of dbb-gym reproduce --online (the static preset moved
    by dx), the online J's RMS error of d_x'' and d_y'' over the run's second half over
    the offline J's, on the run's own box accelerations."""
    from dbb_gym.analysis.reproduce import metrics, run_scenario
    from dbb_gym.scenarios import preset

    ratios = []
    for dx in starts:
        sc = preset("static")
        x, y = sc.start_position
        m = metrics(run_scenario(sc.replace(duration=60.0, start_position=(x + dx, y)),
                                 online=True))
        record = m["online"]
        online = np.asarray(record["rms_error_online_second_half"])
        offline = np.asarray(record["rms_error_offline_second_half"])
        ratios.append(online[:2] / offline[:2])
        assert np.asarray(record["J_final"]).shape == (4, 3)
        assert not m["collided"]
    return np.array(ratios)


def test_online_identification_in_the_closed_loop_predicts_d_x_better_than_offline():
    """The online J's d_x'' error is a fraction of the offline J's from every start
    (ratio 0.03-0.21 over 16 runs of 8 starts, before and after issue 28's round-off
    changes); d_y'' is the slow test's (a 60 s closed loop is chaotic: its ratio spreads
    over 0.2-1.3 from start to start)."""
    assert np.all(online_ratios((0.0, -0.05))[:, 0] < 0.5)


@pytest.mark.slow
def test_online_identification_in_the_closed_loop_predicts_better_than_offline():
    """Over eight starts the median ratio is below 0.9 for d_x'' and d_y'' (measured: 0.11
    and 0.72 on the code before issue 28's round-off changes, 0.10 and 0.72 after; per
    start d_y'' 0.21-1.10 and 0.21-1.32)."""
    ratios = online_ratios((0.0, 0.05, -0.05, 0.02, -0.02, 0.08, -0.08, 0.1))
    assert np.all(ratios[:, 0] < 0.5)
    assert np.all(np.median(ratios, axis=0) < 0.9), ratios


def test_the_online_id_command_compares_both_models(tmp_path, monkeypatch):
    import json

    import dbb_gym.analysis.online as study
    from dbb_gym.cli import main

    real = study.run_scenario
    monkeypatch.setattr(study, "run_scenario",
                        lambda sc, **kw: real(sc.replace(duration=4.0), **kw))
    main(["online-id", "--out", str(tmp_path), "--num-random", "1", "--no-presets",
          "--quiet"])
    rows = json.loads((tmp_path / "online.json").read_text())["rows"]
    assert [r["model"] for r in rows] == ["offline", "online"]
    assert all(len(r["rms_error"]) == 4 for r in rows)
    assert rows[0]["stiffness"] == rows[1]["stiffness"]


def test_the_shield_learns_online_and_starts_each_episode_from_the_offline_model():
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.policies import NominalPolicy
    from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter

    generator = RandomScenarioGenerator(random_material=True)
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario=generator), model="online")
    policy = NominalPolicy(env)
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        task, online = env.unwrapped.task, env.shield.online
        assert np.array_equal(online.J[0], task.models[0].interaction_matrix)
        for _ in range(60):
            obs, *_, info = env.step(policy.predict(obs)[0])
        assert online.updates[0] >= 50 and info["cbf"]["status"] != "fallback"
        assert not np.array_equal(online.J[0], task.models[0].interaction_matrix)
        assert np.all(np.abs(online.J[0] - task.models[0].interaction_matrix) <= 0.5 + 1e-12)
    venv = CBFSafetyVectorFilter(gym.make_vec(dbb_gym.ENV_ID, num_envs=2,
                                              vectorization_mode="vector_entry_point"),
                                 model="online")
    venv.reset(seed=0)
    venv.step(np.zeros((2, 5), np.float32))
    with pytest.raises(ValueError, match="model"):
        CBFSafetyFilter(gym.make(dbb_gym.ENV_ID), model="adaptive")


def test_the_closed_loop_estimator_learns_one_period_behind():
    """learn() updates from the input recorded by applied() and the rates' change since;
    before any input (and after a reset) it leaves the estimate alone."""
    from types import SimpleNamespace

    from dbb_gym.model.online import ClosedLoopEstimator

    def state(rates):
        return SimpleNamespace(dims_rate=np.asarray(rates)[:, :3],
                               yaw_rate=np.asarray(rates)[:, 3])

    loop = ClosedLoopEstimator(TRUE_J, 2, bound=1.0)
    rls = RecursiveLeastSquares(TRUE_J, 2, min_excitation=excitation_gate(1.0), trust=0.5,
                                rows=(0, 1, 3))
    r0, r1 = np.zeros((2, 4)), np.array([[0.1, -0.2, 0.0, 0.05], [0.3, 0.1, 0.0, -0.1]])
    loop.learn(state(r0), 0.05)
    assert (loop.updates == 0).all()  # nothing applied yet
    u = np.array([[0.4, -0.3, 0.2, 0.0, 0.0], [-0.1, 0.5, 0.3, 1.0, 1.0]])
    loop.applied(u, state(r0))
    models = loop.learn(state(r1), 0.05)
    rls.update(u[:, :3], (r1 - r0) / 0.05)
    np.testing.assert_array_equal(loop.J, rls.J)
    np.testing.assert_array_equal(models[1].interaction_matrix, rls.J[1])
    loop.reset([1])
    before = loop.J.copy()
    loop.learn(state(2 * r1), 0.05)  # env 1 was reset: no input since
    np.testing.assert_array_equal(loop.J[1], TRUE_J)
    assert not np.array_equal(loop.J[0], before[0])
