import numpy as np
import pytest

from dbb_gym.model.virtual_points import choose_lattice, face_points, lattice_count
from dbb_gym.sim.obstacles import Obstacle, ObstacleField, clearance


def test_constant_velocity_and_waypoint_motion():
    moving = Obstacle((0, 0, 1), 0.3, 0.5, velocity=(1.0, -0.5, 0.0))
    pos, vel = moving.state_at(np.array([0.0, 2.0]))
    np.testing.assert_allclose(pos, [[0, 0, 1], [2, -1, 1]])
    np.testing.assert_allclose(vel, [[1, -0.5, 0]] * 2)
    patrol = Obstacle((9, 9, 9), 0.3, 0.5, waypoints=((0, 0, 1), (2, 0, 1), (2, 2, 1)), speed=1.0)
    assert patrol.position == (0.0, 0.0, 1.0)
    pos, vel = patrol.state_at(np.array([1.0, 3.0, 5.0, 4.0 + 3.0]))
    np.testing.assert_allclose(pos, [[1, 0, 1], [2, 1, 1], [2, 1, 1], [1, 0, 1]])
    np.testing.assert_allclose(vel, [[1, 0, 0], [0, 1, 0], [0, -1, 0], [-1, 0, 0]])
    loop = Obstacle((0, 0, 0), 0.3, 0.5, waypoints=((0, 0, 1), (2, 0, 1), (2, 2, 1)), speed=1.0,
                    loop=True)
    total = 4 + np.sqrt(8)
    np.testing.assert_allclose(loop.state_at(np.array([total + 1.0]))[0], [[1, 0, 1]], atol=1e-9)


def test_sensing_range_and_clearance():
    field = ObstacleField((Obstacle((5, 0, 1), 0.5, 0.6), Obstacle((0, 20, 1), 1.0, 1.5)),
                          sensing_range=4.0)
    centers, _ = field.states(np.zeros(1))
    grippers = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    # Gripper (1, 0, 1.7) to obstacle 1 surface: sqrt(16 + 0.49) - 0.5 = 3.56 < 4.
    np.testing.assert_array_equal(field.sensed(centers, grippers, 1.7), [[True, False]])
    nodes = np.array([[[4.0, 0.0, 1.0], [0.0, 18.5, 1.0]]])
    np.testing.assert_allclose(clearance(nodes, centers, field.radii), [0.5])
    inside = np.array([[[5.2, 0.0, 1.0]]])
    assert clearance(inside, centers, field.radii)[0] == pytest.approx(-0.3)
    assert clearance(nodes, np.zeros((1, 0, 3)), np.zeros(0))[0] == np.inf


def test_bad_obstacles_raise():
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        Obstacle((0, 0, 0), 0.0, 1.0)
    with pytest.raises(ValueError, match="safety_distance must exceed radius"):
        Obstacle((0, 0, 0), 1.0, 0.9)
    with pytest.raises(ValueError, match="position must be finite"):
        Obstacle((np.nan, 0, 0), 1.0, 1.5)
    with pytest.raises(ValueError, match="sensing_range"):
        ObstacleField((), sensing_range=-1.0)


def test_virtual_points_paper_count_and_faces():
    assert choose_lattice(488, (2.0, 3.0, 1.0)) == (12, 16, 4)
    pts = face_points(488, (2.0, 3.0, 1.0))
    assert pts.shape == (488, 3) and lattice_count((12, 16, 4)) == 488
    assert np.all(np.isclose(np.abs(pts), 0.5).any(axis=1))  # every point on a face
    assert np.all(np.abs(pts) <= 0.5)
    assert len(np.unique(pts, axis=0)) == 488
    assert len(face_points(152, (0.4, 0.55, 0.2))) == 152
    scaled = pts * np.array([2.0, 3.0, 1.0])  # p_vl = diag(d) s_l
    gaps = np.linalg.norm(scaled[:, None] - scaled[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min(axis=1).max() < 0.34  # no point farther than one lattice step from another
