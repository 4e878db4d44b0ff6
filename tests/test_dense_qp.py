"""The dense Goldfarb-Idnani solver against OSQP, on random strictly convex QPs."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from dbb_gym.cbf.dense_qp import INFEASIBLE, SOLVED, solve_dense


def osqp_reference(p, q, A, lo, hi):
    model = osqp.OSQP()
    model.setup(P=sp.diags(p, format="csc"), q=q, A=sp.csc_matrix(A), l=lo, u=hi,
                verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=200000)
    result = model.solve(raise_error=False)
    return result.x if result.info.status_val == osqp.SolverStatus.OSQP_SOLVED else None


def random_qp(rng, feasible=True):
    n, m = int(rng.integers(2, 8)), int(rng.integers(1, 40))
    p, q = rng.uniform(0.1, 2.0, n), 3.0 * rng.normal(size=n)
    A, x0 = rng.normal(size=(m, n)), rng.normal(size=n)
    ax = A @ x0
    lo, hi = ax - rng.uniform(0, 1, m), ax + rng.uniform(0, 1, m)
    lo[rng.random(m) < 0.3] = -np.inf
    hi[rng.random(m) < 0.3] = np.inf
    equal = rng.random(m) < 0.05
    lo[equal] = hi[equal] = ax[equal]
    if not feasible:  # a_0 x >= a_0 x0 + 1 and -a_0 x >= 1 - a_0 x0: no x satisfies both
        A = np.vstack([A, A[:1], -A[:1]])
        lo, hi = np.r_[lo, ax[0] + 1.0, 1.0 - ax[0]], np.r_[hi, np.inf, np.inf]
    return p, q, A, lo, hi


@pytest.mark.parametrize("seed", range(4))
def test_dense_solver_equals_osqp(seed):
    rng = np.random.default_rng(seed)
    for _ in range(60):
        p, q, A, lo, hi = random_qp(rng)
        x, status = solve_dense(p, q, A, lo, hi)
        assert status == SOLVED
        np.testing.assert_allclose(x, osqp_reference(p, q, A, lo, hi), atol=1e-6)


def test_dense_solver_reports_infeasible_problems():
    rng = np.random.default_rng(9)
    for _ in range(30):
        _, status = solve_dense(*random_qp(rng, feasible=False))
        assert status == INFEASIBLE


def test_unconstrained_optimum_is_returned_when_feasible():
    p, q = np.array([2.0, 4.0]), np.array([-2.0, 4.0])
    A, lo, hi = np.eye(2), np.full(2, -10.0), np.full(2, 10.0)
    x, status = solve_dense(p, q, A, lo, hi)
    assert status == SOLVED
    np.testing.assert_allclose(x, [1.0, -1.0])
