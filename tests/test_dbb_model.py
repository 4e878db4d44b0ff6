import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym.model.configurations import PAPER_SHEET
from dbb_gym.model.dbb import (
    DBBModel,
    check_proposition_1,
    gripper_accelerations,
    rotation_2d,
)
from dbb_gym.sim.sheet import GraspLayout

LAYOUTS = [GraspLayout.corners, GraspLayout.paper_three, GraspLayout.paper_five]


def layout_points(factory):
    return PAPER_SHEET.rest_positions()[list(factory(PAPER_SHEET).nodes), :2]


@given(
    yaw=st.floats(-np.pi, np.pi), yaw_rate=st.floats(-1.0, 1.0),
    yaw_acc=st.floats(-1.0, 1.0), seed=st.integers(0, 2**16),
)
@settings(max_examples=40, deadline=None)
def test_eq9_rigid_motion_matches_finite_differences(yaw, yaw_rate, yaw_acc, seed):
    """With G'' = 0, eq. (9) is the acceleration of points fixed to a moving rigid box."""
    rng = np.random.default_rng(seed)
    body = rng.uniform(-2, 2, size=(5, 2))  # gripper positions in the BB frame
    c0, v0, a_world = rng.uniform(-3, 3, 2), rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)

    def trajectory(t):
        c = c0 + v0 * t + 0.5 * a_world * t**2
        theta = yaw + yaw_rate * t + 0.5 * yaw_acc * t**2
        return c + body @ rotation_2d(theta).T

    h = 1e-4
    p = trajectory(0.0)
    p_dot = (trajectory(h) - trajectory(-h)) / (2 * h)
    p_ddot_fd = (trajectory(h) - 2 * p + trajectory(-h)) / h**2
    u = np.r_[0.0, 0.0, yaw_acc, rotation_2d(yaw).T @ a_world]  # c_t''^BB = R^T c''
    acc = gripper_accelerations(p[None], p_dot[None], c0[None], v0[None], np.array([yaw]),
                                np.array([yaw_rate]), u[None])[0]
    np.testing.assert_allclose(acc, p_ddot_fd, atol=1e-5)


def test_eq9_rigid_motion_preserves_distances(rng):
    """Integrating eq. (9) with G'' = 0 keeps every pairwise gripper distance."""
    p = layout_points(GraspLayout.corners)[None].copy()
    v = np.zeros_like(p)
    c, cv, yaw, w = p.mean(1), np.zeros((1, 2)), np.zeros(1), np.zeros(1)
    dist0 = np.linalg.norm(p[0, :, None] - p[0, None], axis=-1)
    dt = 1e-3
    u = np.array([[0.0, 0.0, 0.4, 0.3, -0.2]])
    for _ in range(2000):  # 2 s, semi-implicit Euler on grippers and box alike
        a = gripper_accelerations(p, v, c, cv, yaw, w, u)
        v += dt * a
        p += dt * v
        w += dt * u[:, 2]
        yaw += dt * w
        cv += dt * (rotation_2d(yaw - dt * w)[0] @ u[0, 3:])[None]
        c += dt * cv
    dist = np.linalg.norm(p[0, :, None] - p[0, None], axis=-1)
    np.testing.assert_allclose(dist, dist0, atol=5e-3)
    assert abs(yaw[0] - 0.8) < 1e-2


@pytest.mark.parametrize("factory", LAYOUTS)
@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_eq9_deformation_input_keeps_center_and_changes_dims(factory, yaw, rng):
    """G'' alone: the grippers' box grows at G'' about a fixed centre (Remark 1)."""
    body = layout_points(factory)
    R = rotation_2d(yaw)
    c = np.array([1.5, -0.5])
    p = (c + body @ R.T)[None]
    g = rng.uniform(-0.5, 0.5, size=2)
    u = np.r_[g, 0.0, 0.0, 0.0][None]
    acc = gripper_accelerations(p, np.zeros_like(p), c[None], np.zeros((1, 2)),
                                np.array([yaw]), np.zeros(1), u)[0]
    acc_bb = acc @ R  # R^T a per gripper
    for axis in range(2):
        coord = body[:, axis]
        hi, lo = coord.max(), coord.min()
        acc_hi = acc_bb[np.isclose(coord, hi), axis]
        acc_lo = acc_bb[np.isclose(coord, lo), axis]
        np.testing.assert_allclose(acc_hi - acc_lo[0], g[axis])  # d'' = G''
        np.testing.assert_allclose(acc_hi + acc_lo[0], 0.0, atol=1e-12)  # centre stays


def test_proposition_1_accepts_paper_layouts_and_rejects_one_sided():
    for factory in LAYOUTS:
        check_proposition_1(layout_points(factory), np.zeros(2))
    with pytest.raises(ValueError, match=r"Proposition 1.*allowed range: \(0, pi\)"):
        check_proposition_1(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.1]]), np.zeros(2))
    with pytest.raises(ValueError, match="N >= 3"):
        check_proposition_1(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.zeros(2))
    with pytest.raises(ValueError, match="grasp_points must be finite"):
        check_proposition_1(np.array([[1.0, 0.0], [np.nan, 1.0], [-1.0, -1.0]]), np.zeros(2))


def test_model_structure_and_extended_matrix():
    J = np.array([[0.8, 0.1, 0], [-0.2, 0.7, 0], [-0.1, -0.4, 0], [0.01, 0.02, 0.98]])
    model = DBBModel(J)
    J_ext = model.extended_matrix
    assert J_ext.shape == (6, 5)
    np.testing.assert_array_equal(J_ext[:4, :3], J)
    np.testing.assert_array_equal(J_ext[4:, 3:], np.eye(2))
    np.testing.assert_allclose(model.predict(np.array([1.0, 0.0, 0.0])), J[:, 0])
    with pytest.raises(ValueError, match="k13, k23, k33 must be 0"):
        DBBModel(np.ones((4, 3)))
    with pytest.raises(ValueError, match=r"interaction_matrix must have shape \(4, 3\)"):
        DBBModel(np.ones((3, 3)))
