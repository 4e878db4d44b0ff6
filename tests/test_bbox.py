import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym.model.bbox import (
    BoundingBoxTracker,
    box_with_yaw,
    initial_yaw,
    min_area_rectangle,
)
from dbb_gym.model.dbb import rotation_2d, wrap_angle


def box_corners(center, dims, yaw):
    signs = np.array([[sx, sy, sz] for sx in (-.5, .5) for sy in (-.5, .5) for sz in (-.5, .5)])
    local = signs * dims
    xy = local[:, :2] @ rotation_2d(yaw).T + center[:2]
    return np.c_[xy, local[:, 2] + center[2]]


def grid_sheet(dims, yaw=0.0, center=(0.0, 0.0), n=(7, 11)):
    """Flat grid of points (M, 3) and its 4 corner 'grippers' (4, 2)."""
    xs = np.linspace(-dims[0] / 2, dims[0] / 2, n[0])
    ys = np.linspace(-dims[1] / 2, dims[1] / 2, n[1])
    gx, gy = np.meshgrid(xs, ys)
    local = np.c_[gx.ravel(), gy.ravel()]
    xy = local @ rotation_2d(yaw).T + center
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(dims) / 2
    return np.c_[xy, np.full(len(xy), 1.7)], corners @ rotation_2d(yaw).T + center


def test_box_is_exact_on_a_synthetic_box():
    center, dims, yaw = np.array([3.0, -1.0, 1.2]), np.array([2.0, 3.0, 0.9]), 0.4
    pts = box_corners(center, dims, yaw)
    box = box_with_yaw(pts[None], np.array([yaw]))
    np.testing.assert_allclose(box.center[0], center, atol=1e-12)
    np.testing.assert_allclose(box.dims[0], dims, atol=1e-12)
    tracker = BoundingBoxTracker("kabsch", nominal_dims=(2.0, 3.0), reference_yaw=0.5)
    state = tracker.reset(pts[None])
    np.testing.assert_allclose(state.yaw, [yaw], atol=1e-9)
    np.testing.assert_allclose(state.dims[0], dims, atol=1e-9)
    np.testing.assert_allclose(state.center[0], center, atol=1e-9)


def test_initial_yaw_orders_axes_by_nominal_sides():
    pts = box_corners(np.zeros(3), np.array([2.0, 3.0, 1.0]), 0.3)[:, :2]
    assert initial_yaw(pts, (2.0, 3.0)) == pytest.approx(0.3)
    assert initial_yaw(pts, (3.0, 2.0)) == pytest.approx(0.3 - np.pi / 2)
    assert initial_yaw(pts, (2.0, 3.0), reference_yaw=np.pi) == pytest.approx(0.3 - np.pi)


points_strategy = st.integers(0, 2**16).map(
    lambda seed: np.random.default_rng(seed).uniform(-2, 2, size=(30, 3)))


@given(points=points_strategy, shift=st.tuples(*[st.floats(-50, 50)] * 3),
       turn=st.floats(-np.pi, np.pi), yaw=st.floats(-np.pi, np.pi))
@settings(max_examples=60, deadline=None)
def test_box_is_translation_and_rotation_equivariant(points, shift, turn, yaw):
    moved = points.copy()
    moved[:, :2] = points[:, :2] @ rotation_2d(turn).T
    moved += np.asarray(shift)
    before = box_with_yaw(points[None], np.array([yaw]))
    after = box_with_yaw(moved[None], np.array([yaw + turn]))
    np.testing.assert_allclose(after.dims, before.dims, atol=1e-9)
    expected = before.center[0].copy()
    expected[:2] = expected[:2] @ rotation_2d(turn).T
    np.testing.assert_allclose(after.center[0], expected + np.asarray(shift), atol=1e-9)
    # The t = 0 minimal rectangle turns with the points (mod pi/2) and keeps its extents.
    a0, e0 = min_area_rectangle(points[:, :2])
    a1, e1 = min_area_rectangle(moved[:, :2])
    assert abs(wrap_angle(4 * (a1 - a0 - turn))) < 1e-6
    np.testing.assert_allclose(np.sort(e1), np.sort(e0), atol=1e-9)


def deformation_run(method, final_dims, turn=0.25, steps=120):
    """A 2 x 3 sheet deforms to ``final_dims`` while turning by ``turn`` rad."""
    pts, grip = grid_sheet((2.0, 3.0))
    tracker = BoundingBoxTracker(method, nominal_dims=(2.0, 3.0))
    tracker.reset(pts[None], grip[None])
    yaws, truths = [], []
    for k in range(1, steps + 1):
        s = k / steps
        dims = (1 - s) * np.array([2.0, 3.0]) + s * np.asarray(final_dims)
        pts, grip = grid_sheet(dims, yaw=s * turn, center=(s, 2 * s))
        yaws.append(tracker.update(pts[None], grip[None], 0.05).yaw[0])
        truths.append(s * turn)
    return np.array(yaws), np.array(truths)


@pytest.mark.parametrize("method", ["grasp", "kabsch"])
def test_yaw_is_continuous_through_a_square_shape(method):
    yaws, truths = deformation_run(method, (2.4, 2.4))
    # The shapes are not rigid, so Procrustes is not exact for the mesh; it stays close.
    assert np.max(np.abs(yaws - truths)) < 0.02
    assert np.max(np.abs(np.diff(yaws))) < 0.01


def test_pca_yaw_breaks_when_variances_cross():
    """docs/design.md §3.2: the paper's PCA yaw jumps by ~90 degrees past the square shape."""
    yaws, truths = deformation_run("pca", (2.8, 2.0))
    jump = np.max(np.abs(np.diff(yaws)))
    assert jump > 1.0
    assert abs(abs(yaws[-1] - truths[-1]) - np.pi / 2) < 0.05


@pytest.mark.parametrize("method", ["grasp", "kabsch", "pca"])
def test_yaw_is_continuous_through_a_full_turn(method):
    pts, grip = grid_sheet((2.0, 3.0), center=(4.0, 1.0))
    tracker = BoundingBoxTracker(method, nominal_dims=(2.0, 3.0))
    tracker.reset(pts[None], grip[None])
    steps = 90
    for k in range(1, steps + 1):
        turn = 2 * np.pi * k / steps
        pts, grip = grid_sheet((2.0, 3.0), yaw=turn, center=(4.0, 1.0))
        state = tracker.update(pts[None], grip[None], 0.1)
        assert state.yaw[0] == pytest.approx(turn, abs=1e-9)
        assert state.yaw_rate[0] == pytest.approx(2 * np.pi / steps / 0.1, rel=1e-6)
    np.testing.assert_allclose(state.dims[0, :2], [2.0, 3.0], atol=1e-9)


def test_partial_reset_keeps_other_environments():
    pts, grip = grid_sheet((2.0, 3.0))
    tracker = BoundingBoxTracker("grasp", nominal_dims=(2.0, 3.0))
    tracker.reset(np.stack([pts, pts]), np.stack([grip, grip]))
    pts1, grip1 = grid_sheet((2.0, 3.0), yaw=0.3)
    tracker.update(np.stack([pts1, pts1]), np.stack([grip1, grip1]), 0.05)
    state = tracker.reset(np.stack([pts, pts]), np.stack([grip, grip]),
                          env_mask=np.array([True, False]))
    np.testing.assert_allclose(state.yaw, [0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(state.yaw_rate, [0.0, 6.0], atol=1e-9)


def test_tracker_rejects_bad_input():
    with pytest.raises(ValueError, match="method must be one of"):
        BoundingBoxTracker("mean")
    tracker = BoundingBoxTracker("kabsch")
    with pytest.raises(ValueError, match="points must be finite"):
        tracker.reset(np.full((1, 5, 3), np.nan))
    with pytest.raises(ValueError, match="grasp_points are required"):
        BoundingBoxTracker("grasp").reset(np.zeros((1, 5, 3)))
