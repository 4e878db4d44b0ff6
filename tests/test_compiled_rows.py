"""The compiled CBF rows equal the filter's numpy rows."""

import numpy as np
import pytest

from dbb_gym.cbf.compiled_rows import constraint_rows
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
