"""The filter's two QP backends give the same answers on the QPs the shield meets."""

from collections import Counter
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from dbb_gym import ENV_ID
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.engine.shield import shield_distances
from dbb_gym.policies import ObstacleSeekingPolicy
from dbb_gym.safety import CBFQPFilter, CBFSafetyFilter, FilterConfig
from dbb_gym.sim import kernels


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_active_set_backend_equals_osqp_along_adversarial_rollouts(seed):
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario=RandomScenarioGenerator(difficulty=0.5)),
                          timing=False)
    task = env.task
    policy = ObstacleSeekingPolicy(env, seed=seed)
    obs, _ = env.reset(seed=seed)
    config = env.shield.filter.config
    filters = {b: CBFQPFilter(task.model, replace(config, backend=b))
               for b in ("osqp", "active-set")}
    statuses: Counter[str] = Counter()
    osqp_gave_up = 0
    for _ in range(300):
        action = policy.predict(obs)[0]
        snap, core = task.snapshot, task.core
        pos, vel = snap.obstacles
        u_n = task.check_actions(action) * task.scale
        out = {b: f(core.state, pos, vel, shield_distances(task), u_n, core.dt, snap.sensed)
               for b, f in filters.items()}
        (u_ref, (r_ref,)), (u_act, (r_act,)) = out["osqp"], out["active-set"]
        statuses[r_ref.status] += 1
        obs, *_ = env.step(action)
        if r_act.status == "optimal" and r_ref.status == "relaxed" and r_ref.slack < 0.01:
            # A hard QP whose feasible set is a sliver: OSQP at eps 1e-8 declares it
            # infeasible and relaxes it by a hair; the exact method solves it.
            osqp_gave_up += 1
            continue
        assert r_act.status == r_ref.status
        np.testing.assert_allclose(u_act, u_ref, atol=1e-6)
    assert statuses["optimal"] > 0
    assert osqp_gave_up <= 6  # measured: 0-4 of 300 steps


def test_backend_is_validated():
    with pytest.raises(ValueError, match="backend"):
        FilterConfig(backend="cvxpy")


def test_compiled_active_set_path_equals_its_numpy_logic(monkeypatch):
    """The compiled rows + QP logic give the numpy path's answers (same dense solver)."""
    import dbb_gym.cbf.filter as filter_module
    from dbb_gym.sim import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario=RandomScenarioGenerator(difficulty=1.0)),
                          timing=False)
    task = env.task
    policy = ObstacleSeekingPolicy(env, seed=4)
    obs, _ = env.reset(seed=4)
    dense = CBFQPFilter(task.model, replace(env.shield.filter.config, backend="active-set"))
    statuses: Counter[str] = Counter()
    for _ in range(300):
        action = policy.predict(obs)[0]
        snap, core = task.snapshot, task.core
        pos, vel = snap.obstacles
        args = (core.state, pos, vel, shield_distances(task),
                task.check_actions(action) * task.scale, core.dt, snap.sensed)
        u_fast, (r_fast,) = dense(*args)
        monkeypatch.setattr(filter_module.kernels, "AVAILABLE", False)
        u_ref, (r_ref,) = dense(*args)
        monkeypatch.setattr(filter_module.kernels, "AVAILABLE", True)
        assert (r_fast.status, r_fast.active) == (r_ref.status, r_ref.active)
        np.testing.assert_allclose(u_fast, u_ref, atol=1e-9)
        assert r_fast.slack == pytest.approx(r_ref.slack, abs=1e-9)
        statuses[r_ref.status] += 1
        obs, *_ = env.step(action)
    assert statuses["optimal"] > 0


def _squeezed_instance(rng):
    """A random box squeezed, fast and near (or inside) 1-3 obstacles."""
    from dbb_gym.model.bbox import DBBState

    state = DBBState(
        center=np.array([[0.0, 0.0, 1.2]]), dims=np.array([[2.0, 3.0, 0.95]])
        * rng.uniform(0.7, 1.35, (1, 3)), yaw=rng.uniform(-3, 3, 1),
        center_rate=rng.normal(size=(1, 3)) * 0.3, dims_rate=rng.normal(size=(1, 3)) * 0.1,
        yaw_rate=rng.normal(size=1) * 0.5)
    k = int(rng.integers(1, 4))
    angle = rng.uniform(0, 2 * np.pi, k)
    radius = rng.uniform(1.0, 4.0, k)
    pos = np.c_[radius * np.cos(angle), radius * np.sin(angle), np.full(k, 1.2)][None]
    vel = rng.normal(size=(1, k, 3)) * 0.3
    return state, pos, vel, rng.uniform(0.5, 1.2, (1, k)), rng.uniform(-1, 1, (1, 5))


def test_compiled_path_equals_numpy_logic_on_hard_instances(monkeypatch):
    """Random boxes squeezed, fast and close to (or inside) obstacles: relaxed and
    fallback answers too."""
    import dbb_gym.cbf.filter as filter_module
    from dbb_gym.sim import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), timing=False)
    dense = CBFQPFilter(env.task.model, replace(env.shield.filter.config, backend="active-set"))
    rng = np.random.default_rng(11)
    statuses: Counter[str] = Counter()
    for _ in range(300):
        state, pos, vel, D, u_n = _squeezed_instance(rng)
        u_fast, (r_fast,) = dense(state, pos, vel, D, u_n, 0.05)
        monkeypatch.setattr(filter_module.kernels, "AVAILABLE", False)
        u_ref, (r_ref,) = dense(state, pos, vel, D, u_n, 0.05)
        monkeypatch.setattr(filter_module.kernels, "AVAILABLE", True)
        assert r_fast.status == r_ref.status
        np.testing.assert_allclose(u_fast, u_ref, atol=1e-7)
        statuses[r_ref.status] += 1
    assert statuses["relaxed"] > 10 and statuses["optimal"] > 10, statuses


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_working_set_selection_is_the_stable_argsort_prefix():
    from dbb_gym.model.kernels import smallest

    rng = np.random.default_rng(4)
    for n, k in [(0, 3), (5, 32), (100, 32), (2000, 32), (50, 1)]:
        values = rng.normal(size=n)
        if n > 10:
            values[::7] = values[3]  # ties
        expect = np.argsort(values, kind="stable")[:k]
        np.testing.assert_array_equal(smallest(values, k), expect)



@pytest.mark.parametrize("backend", ["active-set", "osqp"])
def test_a_second_model_adds_its_rows_and_the_input_keeps_both(backend, monkeypatch):
    """``also_models``: the answer keeps both models' CBF and limit rows (so every J
    between them, the rows being linear in J); with the same model twice it is the single
    model's answer; the compiled batch equals the numpy logic."""
    import dbb_gym.cbf.filter as filter_module
    from dbb_gym.model.dbb import DBBModel

    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), timing=False)
    config = replace(env.shield.filter.config, backend=backend)
    model = env.task.model
    filt = CBFQPFilter(model, config)
    rng = np.random.default_rng(5)
    statuses: Counter[str] = Counter()
    for _ in range(150):
        state, pos, vel, D, u_n = _squeezed_instance(rng)
        J2 = model.interaction_matrix * rng.uniform(0.5, 1.6, (4, 3))
        other = DBBModel(J2)
        u, (res,) = filt(state, pos, vel, D, u_n, 0.05, also_models=[other])
        statuses[res.status] += 1
        if res.status == "optimal":
            for m in (model, other):
                a, b, _ = filt.constraint_rows(state.center[0], state.dims[0], state.yaw[0],
                                               state.center_rate[0], state.dims_rate[0],
                                               state.yaw_rate[0], pos[0], vel[0], D[0], m)
                assert np.all(a @ u[0] <= b + 1e-5 * (1 + np.abs(b)))
                A, lo, hi = filt.limit_rows(state.dims[0], state.yaw[0], state.center_rate[0],
                                            state.dims_rate[0], state.yaw_rate[0], 0.05, m)
                assert np.all(A @ u[0] >= lo - 1e-5) and np.all(A @ u[0] <= hi + 1e-5)
        same, (r_same,) = filt(state, pos, vel, D, u_n, 0.05, also_models=[model])
        single, (r_single,) = filt(state, pos, vel, D, u_n, 0.05)
        if backend == "active-set" or r_single.status == r_same.status == "optimal":
            # (OSQP's relaxed answers move with duplicated rows: compared when optimal)
            assert r_same.status == r_single.status
            np.testing.assert_allclose(same, single, atol=1e-6)
        if backend == "active-set" and kernels.AVAILABLE:
            monkeypatch.setattr(filter_module.kernels, "AVAILABLE", False)
            ref, (r_ref,) = filt(state, pos, vel, D, u_n, 0.05, also_models=[other])
            monkeypatch.setattr(filter_module.kernels, "AVAILABLE", True)
            assert r_ref.status == res.status
            np.testing.assert_allclose(u, ref, atol=1e-7)
    assert statuses["optimal"] > 10 and statuses["relaxed"] > 10, statuses
    with pytest.raises(ValueError, match="also_models"):
        filt(state, pos, vel, D, u_n, 0.05, also_models=[model, model])
