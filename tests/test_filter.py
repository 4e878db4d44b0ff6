import pickle
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from dbb_gym.cbf.filter import CBFQPFilter, FilterConfig, SafetyLimits
from dbb_gym.model.bbox import DBBState
from dbb_gym.model.dbb import DBBModel

J = np.array([[0.8, 0.05, 0], [-0.1, 0.75, 0], [-0.1, -0.4, 0], [0.02, -0.01, 0.97]])
MODEL = DBBModel(J)
DT = 0.05


def box_state(center=(0, 0, 1.2), dims=(2, 3, 0.95), yaw=0.0, center_rate=(0, 0, 0),
              dims_rate=(0, 0, 0), yaw_rate=0.0):
    f = lambda x: np.asarray(x, dtype=float)[None]  # noqa: E731
    return DBBState(f(center), f(dims), f(yaw), f(center_rate), f(dims_rate), f(yaw_rate))


def all_rows(filt, state, q, qd, D):
    a, b, _ = filt.constraint_rows(state.center[0], state.dims[0], float(state.yaw[0]),
                                   state.center_rate[0], state.dims_rate[0],
                                   float(state.yaw_rate[0]), q, qd, D)
    A_lim, lo, hi = filt.limit_rows(state.dims[0], float(state.yaw[0]), state.center_rate[0],
                                    state.dims_rate[0], float(state.yaw_rate[0]), DT)
    return a, b, A_lim, lo, hi


def test_no_obstacle_in_range_returns_nominal():
    filt = CBFQPFilter(MODEL)
    u_n = np.array([[0.1, -0.05, 0.02, 0.3, -0.1]])
    q = np.array([[[30.0, 0.0, 1.0]]])
    for sensed in (None, np.array([[False]])):
        u, (res,) = filt(box_state(center_rate=(0.2, 0, 0)), q, np.zeros((1, 1, 3)), [0.6], u_n,
                         DT, sensed=sensed)
        np.testing.assert_allclose(u, u_n, atol=1e-9)
        assert res.status == "optimal" and res.correction < 1e-9 and res.active == 0


def test_filter_corrects_an_approach_and_satisfies_every_row():
    filt = CBFQPFilter(MODEL)
    state = box_state(center_rate=(0.45, 0.0, 0.0))
    q, qd, D = np.array([[2.2, 0.2, 1.0]]), np.zeros((1, 3)), np.array([0.55])
    u_n = np.array([[0.0, 0.0, 0.0, 3.0, 0.0]])  # keeps accelerating into the obstacle
    u, (res,) = filt(state, q[None], qd[None], D, u_n, DT)
    assert res.status == "optimal" and res.active >= 1 and res.correction > 0.1
    a, b, A_lim, lo, hi = all_rows(filt, state, q, qd, D)
    assert np.all(a @ u[0] <= b + 1e-5 * np.linalg.norm(a, axis=1))
    assert np.all(A_lim @ u[0] >= lo - 1e-6) and np.all(A_lim @ u[0] <= hi + 1e-6)
    assert np.all(np.abs(u) <= filt.config.alpha + 1e-9)


def qp_reference(filt, a, b, A_lim, lo, hi, u_n):
    """The same QP solved by SciPy's SLSQP over all rows, for comparison."""
    w = np.asarray(filt.config.weights)
    alpha = filt.config.alpha
    cons = [{"type": "ineq", "fun": lambda u: b - a @ u, "jac": lambda u: -a},
            {"type": "ineq", "fun": lambda u: A_lim @ u - lo, "jac": lambda u: A_lim},
            {"type": "ineq", "fun": lambda u: hi - A_lim @ u, "jac": lambda u: -A_lim}]
    best = None
    for start in (np.zeros(5), np.clip(u_n, -alpha, alpha)):
        res = minimize(lambda u: np.sum(w * (u - u_n) ** 2), start,
                       jac=lambda u: 2 * w * (u - u_n), constraints=cons,
                       bounds=[(-alpha, alpha)] * 5, method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 500})
        if res.success and (best is None or res.fun < best.fun):
            best = res
    return best


@given(seed=st.integers(0, 2**16))
@settings(max_examples=30, deadline=None)
def test_filter_is_the_qp_optimum_and_feasible(seed):
    rng = np.random.default_rng(seed)
    filt = CBFQPFilter(MODEL, FilterConfig(num_points=152))
    state = box_state(center=(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.2),
                      yaw=rng.uniform(-np.pi, np.pi),
                      center_rate=(*rng.uniform(-0.45, 0.45, 2), 0.0),
                      dims_rate=rng.uniform(-0.1, 0.1, 3), yaw_rate=rng.uniform(-0.3, 0.3))
    angle = rng.uniform(0, 2 * np.pi, 2)
    radius = rng.uniform(2.3, 3.5, 2)
    q = np.c_[radius * np.cos(angle), radius * np.sin(angle), rng.uniform(0.5, 1.5, 2)]
    qd = np.c_[rng.uniform(-0.3, 0.3, (2, 2)), np.zeros(2)]
    D = np.array([0.55, 0.65])
    u_n = rng.uniform(-4, 4, (1, 5))
    u, (res,) = filt(state, q[None], qd[None], D, u_n, DT)
    assert np.all(np.isfinite(u)) and res.status in ("optimal", "relaxed", "fallback")
    a, b, A_lim, lo, hi = all_rows(filt, state, q, qd, D)
    if res.status == "optimal":
        scale = np.linalg.norm(a, axis=1)
        assert np.all(a @ u[0] <= b + 1e-5 * scale)
        assert np.all(A_lim @ u[0] >= lo - 1e-5) and np.all(A_lim @ u[0] <= hi + 1e-5)
        ref = qp_reference(filt, a, b, A_lim, lo, hi, u_n[0])
        if ref is not None:
            cost = np.sum(np.asarray(filt.config.weights) * (u[0] - u_n[0]) ** 2)
            assert cost <= ref.fun + 1e-6 * (1 + ref.fun)
    assert np.all(np.abs(u) <= filt.config.alpha + 1e-6)


def test_at_rest_inside_the_safety_distance_is_relaxed_not_raised():
    """docs/design.md §8: at rest inside D the CBF row has zero gradient: no input can fix it."""
    filt = CBFQPFilter(MODEL)
    q = np.array([[[1.3, 0.0, 1.0]]])  # closer than D = 0.55 to the x = +1 face
    u, (res,) = filt(box_state(), q, np.zeros((1, 1, 3)), [0.55], np.ones((1, 5)), DT)
    assert res.status == "relaxed" and res.slack > 0
    assert np.all(np.isfinite(u))


def test_recovery_rows_push_a_box_at_rest_inside_d_back_out():
    """With recovery rows the same situation has a solution that accelerates away from q."""
    q = np.array([[[1.3, 0.0, 1.0]]])
    u_n = np.array([[0.0, 0.0, 0.0, 1.0, 0.0]])  # pushes +x, into the obstacle
    plain = CBFQPFilter(MODEL, FilterConfig(alpha=1.0))
    u_plain, _ = plain(box_state(), q, np.zeros((1, 1, 3)), [0.55], u_n, DT)
    assert u_plain[0, 3] > 0.5  # the flat rows are relaxed: the push goes through
    filt = CBFQPFilter(MODEL, FilterConfig(alpha=1.0, recovery_rate=2.0))
    u, (res,) = filt(box_state(), q, np.zeros((1, 1, 3)), [0.55], u_n, DT)
    assert u[0, 3] < -0.1  # now the box accelerates in -x, away from the obstacle
    a, b, h = filt.constraint_rows(np.array([0, 0, 1.2]), np.array([2, 3, 0.95]), 0.0,
                                   np.zeros(3), np.zeros(3), 0.0, q[0], np.zeros((1, 3)),
                                   np.array([0.55]))
    recovery = slice(a.shape[0] - filt.num_points, None)  # the last row of every pair
    inside = h[recovery] < 0
    assert inside.any()
    assert a.shape[0] == filt.num_points + np.sum(~inside)  # no eq. (25) row inside D
    assert np.all(a[recovery][inside] @ u[0] <= b[recovery][inside] + 1e-5 + res.slack)


def test_contradicting_limits_are_relaxed():
    filt = CBFQPFilter(MODEL, FilterConfig(alpha=1.0))
    state = box_state(center_rate=(2.0, 0.0, 0.0))  # far above the 0.5 m/s limit
    u, (res,) = filt(state, np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), np.zeros(0),
                     np.zeros((1, 5)), DT)
    assert res.status == "relaxed" and res.slack > 0
    assert u[0, 3] == pytest.approx(-1.0, abs=1e-6)  # brakes as hard as the box allows


def test_solver_failure_falls_back_to_braking(monkeypatch):
    filt = CBFQPFilter(MODEL, FilterConfig(backend="osqp"))  # its workspaces can be broken
    for workspace in filt._workspace(0):
        monkeypatch.setattr(workspace, "solve", lambda *args: None)
    state = box_state(center_rate=(0.4, 0.0, 0.0), dims_rate=(0.1, 0, 0), yaw_rate=0.2)
    q = np.array([[[2.2, 0.2, 1.0]]])
    u, (res,) = filt(state, q, np.zeros((1, 1, 3)), [0.55], np.array([[0, 0, 0, 3.0, 0]]), DT)
    assert res.status == "fallback"
    np.testing.assert_allclose(u[0], filt.braking_input(0.0, state.center_rate[0],
                                                        state.dims_rate[0], 0.2, DT))
    assert u[0, 3] < 0 and u[0, 0] < 0 and u[0, 2] < 0


def test_filter_pickles_and_rejects_bad_input():
    filt = CBFQPFilter(MODEL)
    filt(box_state(), np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), np.zeros(0), np.zeros((1, 5)), DT)
    clone = pickle.loads(pickle.dumps(filt))
    u, _ = clone(box_state(), np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), np.zeros(0),
                 np.ones((1, 5)) * 0.01, DT)
    np.testing.assert_allclose(u, 0.01)
    with pytest.raises(ValueError, match="u_nominal must be finite"):
        filt(box_state(), np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), np.zeros(0),
             np.full((1, 5), np.nan), DT)
    with pytest.raises(ValueError, match="weights must be > 0 and sum to 1"):
        FilterConfig(weights=(0.2, 0.2, 0.2, 0.2, 0.3))
    with pytest.raises(ValueError, match="dims_min < dims_max"):
        SafetyLimits(dims_min=(1, 1, 1), dims_max=(0.5, 2, 2))


def test_limits_relax_before_the_cbf_rows():
    """A speed far above its limit and an obstacle ahead: the limit rows give way, the CBF
    rows (eq. 25 and recovery) stay satisfied."""
    cfg = FilterConfig(alpha=1.0, recovery_rate=2.0, staged_relaxation=True)
    filt = CBFQPFilter(MODEL, cfg)
    state = box_state(center_rate=(0.0, 2.0, 0.0))  # 2 m/s along y, limit 0.5 m/s
    q, qd, D = np.array([[2.1, 0.0, 1.0]]), np.zeros((1, 3)), np.array([0.55])
    u_n = np.array([[0.0, 0.0, 0.0, 1.0, 1.0]])  # pushes towards the obstacle (+x)
    u, (res,) = filt(state, q[None], qd[None], D, u_n, DT)
    assert res.status == "relaxed" and res.slack > 0 and res.cbf_slack == 0.0
    a, b, A_lim, lo, hi = all_rows(filt, state, q, qd, D)
    assert np.all(a @ u[0] <= b + 1e-5 * np.linalg.norm(a, axis=1))
    assert np.any(A_lim @ u[0] > hi + 1e-3)  # the speed row is the one relaxed
    joint, (res,) = CBFQPFilter(MODEL, replace(cfg, staged_relaxation=False))(
        state, q[None], qd[None], D, u_n, DT)
    assert res.status == "relaxed" and res.cbf_slack > 0  # one relaxed QP gives them up


def test_dims_barrier_rows_are_the_exponential_cbf():
    omega, lim = 0.5, SafetyLimits(dims_min=(1.5, 2.25, 0.1), dims_max=(2.6, 3.9, 1.5))
    filt = CBFQPFilter(MODEL, FilterConfig(limits=lim, dims_barrier_rate=omega))
    d, d_rate = np.array([1.7, 3.0, 0.9]), np.array([-0.3, 0.2, 0.1])
    A, lo, hi = filt.limit_rows(d, 0.0, np.zeros(3), d_rate, 0.0, DT)
    np.testing.assert_allclose(A[:3], MODEL.extended_matrix[:3])  # d'' = J u
    np.testing.assert_allclose(lo[:3], -2 * omega * d_rate - omega**2 * (d - lim.dims_min))
    np.testing.assert_allclose(hi[:3], -2 * omega * d_rate + omega**2 * (lim.dims_max - d))


def test_dims_barrier_keeps_a_compression_within_the_limit():
    """Model closed loop d'' = J u: a nominal input that compresses d_x at full scale is
    braked before d^min (eq. 34 with a one-step horizon would be infeasible too late)."""
    lim = SafetyLimits(dims_min=(1.5, 2.25, 0.1), dims_max=(2.6, 3.9, 1.5),
                       center_speed_max=0.5, dims_rate_max=0.5)
    filt = CBFQPFilter(MODEL, FilterConfig(alpha=1.0, limits=lim, dims_barrier_rate=0.5))
    d, d_rate = np.array([2.0, 3.0, 0.95]), np.zeros(3)
    u_n = np.array([[-1.0, 0.0, 0.0, 0.0, 0.0]])
    lowest = d[0]
    for _ in range(400):  # 20 s
        u, (res,) = filt(box_state(dims=d, dims_rate=d_rate), np.zeros((1, 0, 3)),
                         np.zeros((1, 0, 3)), np.zeros(0), u_n, DT)
        assert res.status == "optimal"
        d_acc = MODEL.extended_matrix[:3] @ u[0]
        d, d_rate = d + d_rate * DT + 0.5 * d_acc * DT**2, d_rate + d_acc * DT
        lowest = min(lowest, d[0])
    assert lim.dims_min[0] - 1e-3 <= lowest < lim.dims_min[0] + 0.05
