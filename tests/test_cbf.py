import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from dbb_gym.cbf.rows import ClassK, cbf_rows, virtual_point_positions
from dbb_gym.model.dbb import DBBModel, rotation_2d
from dbb_gym.model.virtual_points import face_points

J = np.array([[0.8, 0.05, 0], [-0.1, 0.75, 0], [-0.1, -0.4, 0], [0.02, -0.01, 0.97]])
MODEL = DBBModel(J)
POINTS = face_points(lattice=(3, 4, 3))
ALPHA = 10.0
Z_TOP = 1.7


def model_trajectory(c0, cd0, d0, dd0, th0, w0, u):
    """The DBB model under constant u: d'' = J u, c''_xy = R(theta) [u4, u5], top face fixed."""
    acc = J @ u[:3]

    def rhs(t, y):  # y = [c_xy, c_xy']
        theta = th0 + w0 * t + 0.5 * acc[3] * t**2
        return np.r_[y[2:], rotation_2d(theta) @ u[3:]]

    # Forward and backward from t = 0, where the given state holds.
    back = solve_ivp(rhs, (0.0, -0.1), np.r_[c0, cd0], dense_output=True, rtol=1e-12, atol=1e-12)
    fwd = solve_ivp(rhs, (0.0, 0.6), np.r_[c0, cd0], dense_output=True, rtol=1e-12, atol=1e-12)

    def state(t):
        y = fwd.sol(t) if t >= 0 else back.sol(t)
        d = d0 + dd0 * t + 0.5 * acc[:3] * t**2
        dd = dd0 + acc[:3] * t
        theta = th0 + w0 * t + 0.5 * acc[3] * t**2
        w = w0 + acc[3] * t
        center = np.r_[y[:2], Z_TOP - d[2] / 2]
        center_rate = np.r_[y[2:], -dd[2] / 2]
        return center, center_rate, d, dd, theta, w

    return state


def relative_motion(state, t, q0, qd):
    """r = P_l - q_j from positions alone, and r' by central differences: (L, K, 3) each."""
    eps = 1e-5

    def rel(tt):
        c, _, d, _, theta, _ = state(tt)
        P = virtual_point_positions(c, d, theta, POINTS)
        return P[:, None, :] - (q0 + qd * tt)[None]

    return rel(t), (rel(t + eps) - rel(t - eps)) / (2 * eps)


def barrier(state, t, q0, qd, D):
    """h of eq. (24), (L K,)."""
    r, rd = relative_motion(state, t, q0, qd)
    dist = np.linalg.norm(r, axis=-1)
    v_perp = np.einsum("lkd,lkd->lk", r, rd) / dist
    return (2 * ALPHA * (dist - D) - v_perp**2).ravel()


state_args = st.tuples(
    st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.3, 0.3), st.floats(-0.5, 0.5),
    st.floats(-np.pi, np.pi), st.floats(-0.5, 0.5), st.integers(0, 2**16),
)


@pytest.mark.parametrize("form", ["exact", "paper"])
@given(args=state_args)
@settings(max_examples=25, deadline=None)
def test_cbf_rows_match_finite_difference_along_model_trajectory(form, args):
    """Eqs. (24)-(26): h' = lf + lg u equals d/dt of h along the model (exact form); the
    paper's form differs from it by exactly the dropped tangential term."""
    vx, vy, ddx, w0, th0, wz, seed = args
    rng = np.random.default_rng(seed)
    c0, cd0 = rng.uniform(-1, 1, 2), np.array([vx, vy])
    d0, dd0 = np.array([2.0, 3.0, 0.9]), np.array([ddx, -ddx, 0.1 * ddx])
    u = rng.uniform(-1, 1, 5)
    state = model_trajectory(c0, cd0, d0, dd0, th0, w0 + wz, u)
    q0 = np.array([[3.0, 0.5, 1.2], [-0.5, -3.5, 0.8]])
    qd = np.array([[-0.3, 0.1, 0.0], [0.0, 0.2, 0.05]])
    D = np.array([0.55, 0.95])
    t, eps = 0.2, 1e-4
    c, cd, d, dd, theta, w = state(t)
    rows = cbf_rows(c, d, theta, cd, dd, w, POINTS, MODEL, q0 + qd * t, qd, D, ALPHA, form)
    h_fd = barrier(state, t, q0, qd, D)
    np.testing.assert_allclose(rows.h, h_fd, atol=1e-6)
    h_dot_fd = (barrier(state, t + eps, q0, qd, D) - barrier(state, t - eps, q0, qd, D)) / (2 * eps)
    h_dot = rows.lf + rows.lg @ u
    if form == "exact":
        np.testing.assert_allclose(h_dot, h_dot_fd, atol=1e-4 * (1 + np.abs(h_dot_fd).max()))
    else:
        # The paper's form drops T = (|r'|^2 - r_perp'^2) / |r| of d(r_perp')/dt:
        # lf_paper - lf_exact = 2 r_perp' T.
        exact = cbf_rows(c, d, theta, cd, dd, w, POINTS, MODEL, q0 + qd * t, qd, D, ALPHA)
        np.testing.assert_allclose(rows.lg, exact.lg)
        r, rd = relative_motion(state, t, q0, qd)
        dist = np.linalg.norm(r, axis=-1)
        v_perp = np.einsum("lkd,lkd->lk", r, rd) / dist
        T = (np.einsum("lkd,lkd->lk", rd, rd) - v_perp**2) / dist
        np.testing.assert_allclose(rows.lf - exact.lf, (2 * v_perp * T).ravel(), atol=1e-6)


@given(args=state_args)
@settings(max_examples=25, deadline=None)
def test_recovery_terms_match_finite_differences_of_the_distance(args):
    """h_0 = |r| - D: speed = h_0' and accel_drift + accel_gain u = h_0'' along the model."""
    vx, vy, ddx, w0, th0, wz, seed = args
    rng = np.random.default_rng(seed)
    d0, dd0 = np.array([2.0, 3.0, 0.9]), np.array([ddx, -ddx, 0.1 * ddx])
    u = rng.uniform(-1, 1, 5)
    state = model_trajectory(rng.uniform(-1, 1, 2), np.array([vx, vy]), d0, dd0, th0, w0 + wz, u)
    q0 = np.array([[3.0, 0.5, 1.2], [-0.5, -3.5, 0.8]])
    qd = np.array([[-0.3, 0.1, 0.0], [0.0, 0.2, 0.05]])
    t, eps = 0.2, 1e-4

    def distance(tt):
        return np.linalg.norm(relative_motion(state, tt, q0, qd)[0], axis=-1).ravel()

    c, cd, d, dd, theta, w = state(t)
    rows = cbf_rows(c, d, theta, cd, dd, w, POINTS, MODEL, q0 + qd * t, qd, [0.5, 0.9], ALPHA)
    speed_fd = (distance(t + eps) - distance(t - eps)) / (2 * eps)
    accel_fd = (distance(t + eps) - 2 * distance(t) + distance(t - eps)) / eps**2
    np.testing.assert_allclose(rows.speed, speed_fd, atol=1e-6)
    np.testing.assert_allclose(rows.accel_drift + rows.accel_gain @ u, accel_fd, atol=2e-3)


def test_paper_form_is_more_conservative_when_approaching():
    c, d = np.array([0.0, 0.0, 1.2]), np.array([2.0, 3.0, 1.0])
    q, qd = np.array([[3.0, 0.4, 1.0]]), np.zeros((1, 3))
    rate = np.array([0.4, 0.2, 0.0])  # moving towards the obstacle, with a tangential part
    exact = cbf_rows(c, d, 0.1, rate, np.zeros(3), 0.1, POINTS, MODEL, q, qd, [0.6], ALPHA)
    paper = cbf_rows(c, d, 0.1, rate, np.zeros(3), 0.1, POINTS, MODEL, q, qd, [0.6], ALPHA,
                     "paper")
    r = virtual_point_positions(c, d, 0.1, POINTS) - q
    v = rate + 0.1 * np.c_[-(r[:, 1] + q[0, 1] - c[1]), r[:, 0] + q[0, 0] - c[0], 0 * r[:, 0]]
    approaching = np.einsum("ld,ld->l", r, v) < 0
    assert approaching.any()
    assert np.all(paper.lf[approaching] <= exact.lf[approaching] + 1e-12)
    assert np.all(paper.lf[~approaching] >= exact.lf[~approaching] - 1e-12)


def test_class_k_functions():
    h = np.array([-1.0, 0.0, 0.2])
    np.testing.assert_allclose(ClassK("linear", 0.5)(h), [-0.5, 0.0, 0.1])
    np.testing.assert_allclose(ClassK("cubic", 5000.0)(h), [-5000.0, 0.0, 40.0])
    with pytest.raises(ValueError, match="class_k.kind"):
        ClassK("quadratic", 1.0)
    with pytest.raises(ValueError, match="class_k.gain"):
        ClassK("linear", 0.0)
