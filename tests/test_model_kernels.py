"""The compiled per-step measurements equal their numpy references (dbb_gym/model/kernels.py).

Each public function runs once with the kernels and once with them switched off, on random
batches (several batch sizes, gripper counts, degenerate ties), and the answers agree to
rounding.
"""

import numpy as np
import pytest

from dbb_gym.engine import plant
from dbb_gym.model import bbox, dbb
from dbb_gym.model import kernels as compiled

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")
TOL = {"rtol": 1e-12, "atol": 1e-12}


def both(monkeypatch, func, *args):
    """func(*args) with the kernels, then with the numpy reference."""
    fast = func(*args)
    with monkeypatch.context() as m:
        m.setattr(compiled, "ENABLED", False)
        reference = func(*args)
    return fast, reference


def batch(rng, b, n):
    yaw = rng.uniform(-np.pi, np.pi, b)
    grippers = rng.normal(size=(b, n, 2)) * 2.0
    return (grippers, rng.normal(size=(b, n, 2)), rng.normal(size=(b, 3)),
            rng.normal(size=(b, 3)), yaw, rng.normal(size=b))


@pytest.mark.parametrize(("b", "n"), [(1, 3), (4, 4), (7, 5)])
def test_eq9_and_its_affine_map(monkeypatch, b, n):
    rng = np.random.default_rng(b * 10 + n)
    args = batch(rng, b, n)
    u = rng.normal(size=(b, 5))
    fast, ref = both(monkeypatch, dbb.gripper_accelerations, *args, u)
    np.testing.assert_allclose(fast, ref, **TOL)
    (G, f), (G_ref, f_ref) = both(monkeypatch, dbb.gripper_map, *args)
    np.testing.assert_allclose(G, G_ref, **TOL)
    np.testing.assert_allclose(f, f_ref, **TOL)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", G, u) + f, fast.reshape(b, -1), **TOL)


def test_box_tracking_and_grasp_rates(monkeypatch):
    rng = np.random.default_rng(5)
    for b, m in [(1, 77), (3, 10), (5, 4)]:
        points = rng.normal(size=(b, m, 3))
        yaw = rng.uniform(-np.pi, np.pi, b)
        fast, ref = both(monkeypatch, bbox.box_with_yaw, points, yaw)
        np.testing.assert_allclose(fast.center, ref.center, **TOL)
        np.testing.assert_allclose(fast.dims, ref.dims, **TOL)
        reference = rng.normal(size=(b, m, 2))
        fast, ref = both(monkeypatch, bbox.procrustes_rotation, points[..., :2], reference)
        np.testing.assert_allclose(fast, ref, **TOL)
    grippers, velocities, center, _, yaw, _ = batch(rng, 6, 4)
    grippers[0] = [[-1, -1.5], [1, -1.5], [1, 1.5], [-1, 1.5]]  # ties at both extremes
    yaw[0] = 0.0
    fast, ref = both(monkeypatch, plant.grasp_rates, grippers, velocities, center, yaw)
    for a, r in zip(fast, ref, strict=True):
        np.testing.assert_allclose(a, r, **TOL)


def test_plant_measurements_with_formation_keeping(monkeypatch):
    """The plant's eq. (9) + formation keeping, its affine map and the clearances."""
    from dbb_gym.engine.task import TaskBatch

    task = TaskBatch(num_envs=3, scenario="random", formation_gain=1.5)
    rngs = [np.random.default_rng(s) for s in range(3)]
    task.reset(np.ones(3, bool), rngs)
    u = np.random.default_rng(0).uniform(-0.3, 0.3, (3, 5))
    for _ in range(30):
        task.core.step(u)
    core = task.core
    fast, ref = both(monkeypatch, core.gripper_accelerations, u)
    np.testing.assert_allclose(fast, ref, **TOL)
    fast, ref = both(monkeypatch, core.clearances)
    np.testing.assert_allclose(fast, ref, **TOL)

    def affine():
        task._snapshot = None
        return task.snapshot.gripper_map

    (G, f), (G_ref, f_ref) = both(monkeypatch, affine)
    np.testing.assert_allclose(G, G_ref, **TOL)
    np.testing.assert_allclose(f, f_ref, **TOL)


@pytest.mark.parametrize("num_obstacles", [1, 3, 6])
def test_observation_obstacle_slots(monkeypatch, num_obstacles):
    """The K nearest sensed obstacles, fewer slots than K, none sensed: as the numpy path."""
    from dbb_gym.engine.task import TaskBatch

    task = TaskBatch(num_envs=4, scenario="random", num_obstacles=num_obstacles)
    task.reset(np.ones(4, bool), [np.random.default_rng(s) for s in range(4)])
    u = np.random.default_rng(1).uniform(-0.3, 0.3, (4, 5))
    seen = 0
    for _ in range(40):
        task.core.step(u)
        task._snapshot = None
        seen += int(task.snapshot.sensed.sum())
        fast, ref = both(monkeypatch, task.observation)
        np.testing.assert_allclose(fast, ref, rtol=1e-6, atol=1e-7)
    assert seen > 0
