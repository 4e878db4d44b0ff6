"""The compiled CBF rows equal the filter's numpy rows."""

import numpy as np
import pytest

from dbb_gym.cbf.compiled_rows import constraint_rows, screened_rows
from dbb_gym.cbf.filter import CBFQPFilter, FilterConfig
from dbb_gym.cbf.rows import ClassK
from dbb_gym.model.dbb import DBBModel

J = np.array([[0.81, 0.0, 0.0], [-0.19, 0.68, 0.0], [-0.09, -0.40, 0.0], [0.0, 0.0, 0.98]])


@pytest.mark.parametrize("form", ["exact", "paper"])
@pytest.mark.parametrize("recovery", [None, 2.0])
@pytest.mark.parametrize("kind", ["linear", "cubic"])
def test_compiled_rows_equal_the_numpy_rows(form, recovery, kind):
    config = FilterConfig(num_points=152, form=form, recovery_rate=recovery,
                          class_k=ClassK(kind, 0.5 if kind == "linear" else 50.0))
    shield = CBFQPFilter(DBBModel(J), config)
    rng = np.random.default_rng(0)
    for _ in range(20):
        center = np.r_[rng.normal(size=2) * 3, 1.2]
        dims, yaw = np.array([2.0, 3.0, 0.95]) * rng.uniform(0.8, 1.2, 3), rng.uniform(-3, 3)
        center_rate, dims_rate = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.2
        yaw_rate = rng.normal() * 0.3
        k = int(rng.integers(1, 4))
        q = np.c_[center[:2] + rng.normal(size=(k, 2)) * 2.0, rng.uniform(0.5, 1.5, k)]
        qd, D = rng.normal(size=(k, 3)) * 0.2, rng.uniform(0.3, 1.2, k)
        want = shield.constraint_rows(center, dims, yaw, center_rate, dims_rate, yaw_rate,
                                      q, qd, D)
        got = constraint_rows(center, dims, yaw, center_rate, dims_rate, yaw_rate,
                              shield.points, J, q, qd, D, config.braking or config.alpha,
                              form == "exact", kind == "cubic", config.class_k.gain,
                              recovery or 0.0)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape
            np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("recovery", [None, 2.0])
@pytest.mark.parametrize("kind", ["linear", "cubic"])
def test_the_screened_rows_are_the_normalised_rows_a_box_input_can_make_active(recovery,
                                                                              kind):
    """screened_rows = constraint_rows normalised and pruned as the numpy filter does it
    (CBFQPFilter.solve): the same rows in the same order (to rounding), and each row the
    rule drops holds at every corner of the input box (its worst inputs)."""
    config = FilterConfig(num_points=152, recovery_rate=recovery,
                          class_k=ClassK(kind, 0.5 if kind == "linear" else 50.0))
    shield = CBFQPFilter(DBBModel(J), config)
    bound = np.array([0.6, 0.6, 0.5, 1.0, 1.0])
    corners = np.array(np.meshgrid(*[[-x, x] for x in bound])).reshape(5, -1)
    rng = np.random.default_rng(1)
    kept_some = dropped_some = 0
    for _ in range(30):
        center = np.r_[rng.normal(size=2), 1.2]
        dims, yaw = np.array([2.0, 3.0, 0.95]) * rng.uniform(0.8, 1.2, 3), rng.uniform(-3, 3)
        center_rate, dims_rate = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.2
        k = int(rng.integers(1, 4))
        q = np.c_[center[:2] + rng.normal(size=(k, 2)) * 2.0, rng.uniform(0.5, 1.5, k)]
        qd, D = rng.normal(size=(k, 3)) * 0.2, rng.uniform(0.3, 1.2, k)
        args = (center, dims, yaw, center_rate, dims_rate, rng.normal() * 0.3, shield.points,
                J, q, qd, D, 1.0, True, kind == "cubic", config.class_k.gain, recovery or 0.0)
        a_raw, b_raw, _ = constraint_rows(*args)
        norm = np.linalg.norm(a_raw, axis=1)
        flat = norm < 1e-9
        stuck = float(np.max(-b_raw[flat], initial=0.0))
        a, b, norm = a_raw[~flat] / norm[~flat, None], b_raw[~flat] / norm[~flat], norm[~flat]
        kept = np.abs(a) @ bound > b
        got = screened_rows(*args, bound)
        assert got[0].shape == a[kept].shape
        for g, w in zip(got, (a[kept], b[kept], norm[kept], stuck), strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
        worst = np.max(a[~kept] @ corners, axis=1)
        assert np.all(worst <= b[~kept] + 1e-12)
        kept_some += kept.any()
        dropped_some += (~kept).any()
    assert kept_some and dropped_some  # both branches met
