"""An exact dense solver for the filter's small QPs (Goldfarb-Idnani dual active set).

``min 1/2 x' diag(p) x + q' x`` subject to ``lo <= A x <= hi`` for n <= 8 variables and a few
dozen rows, the shape of every QP :class:`~dbb_gym.cbf.filter.CBFQPFilter` solves. With
``y = sqrt(p) x`` the problem is the projection of the unconstrained optimum onto a
polyhedron, which the dual active-set method of Goldfarb and Idnani (1983) solves exactly
in a finite number of steps: start at the unconstrained optimum, add the most violated
row, and move primal and dual variables together, dropping a row whose multiplier would
turn negative; the orthogonal factor J and the triangular R of the active rows are
updated by Givens rotations. A row with ``lo == hi`` is an equality (added first, never
dropped). An infeasible problem is reported (a row no dual step can satisfy), never
returned as a solution.

:func:`solve_dense` is compiled with numba when available (``cache=True``); the same code
runs as Python otherwise. ``tests/test_dense_qp.py`` checks it against OSQP.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym.sim.kernels import njit

#: Status codes of :func:`solve_dense`.
SOLVED, INFEASIBLE, MAX_ITER = 0, 1, 2


@njit(cache=True)
def _givens(a: float, b: float) -> tuple[float, float, float]:
    """(c, s, h) with ``[c s; -s c] [a; b] = [h; 0]``."""
    h = np.hypot(a, b)
    if h == 0.0:
        return 1.0, 0.0, 0.0
    return a / h, b / h, h


@njit(cache=True)
def _add(J: Any, R: Any, d: Any, iq: int | np.int64) -> None:
    """Append the active row whose ``J' c`` is d: rotate d[iq:] onto d[iq], new R column."""
    n = d.shape[0]
    for j in range(n - 1, iq, -1):
        c, s, h = _givens(d[j - 1], d[j])
        d[j - 1], d[j] = h, 0.0
        for k in range(n):
            a, b = J[k, j - 1], J[k, j]
            J[k, j - 1] = c * a + s * b
            J[k, j] = -s * a + c * b
    for k in range(iq + 1):
        R[k, iq] = d[k]


@njit(cache=True)
def _drop(J: Any, R: Any, iq: int | np.int64, leaving: int | np.int64) -> None:
    """Remove active row ``leaving`` (of iq): shift R's columns, restore triangularity."""
    n = J.shape[0]
    for col in range(leaving, iq - 1):
        for k in range(n):
            R[k, col] = R[k, col + 1]
    for k in range(n):
        R[k, iq - 1] = 0.0
    for k in range(leaving, iq - 1):
        c, s, h = _givens(R[k, k], R[k + 1, k])
        R[k, k], R[k + 1, k] = h, 0.0
        for col in range(k + 1, iq - 1):
            a, b = R[k, col], R[k + 1, col]
            R[k, col] = c * a + s * b
            R[k + 1, col] = -s * a + c * b
        for row in range(n):
            a, b = J[row, k], J[row, k + 1]
            J[row, k] = c * a + s * b
            J[row, k + 1] = -s * a + c * b


@njit(cache=True)
def _dot(a: Any, b: Any) -> float:
    total = 0.0
    for k in range(a.shape[0]):
        total += a[k] * b[k]
    return total


@njit(cache=True)
def _solve_one_sided(C: Any, b: Any, num_eq: int | np.int64, y: Any,
                     max_iter: int | np.int64, tol: float) -> int:
    """GI on ``C y >= b`` (rows < num_eq are equalities) from the unconstrained optimum y."""
    m, n = C.shape
    J = np.eye(n)
    R = np.zeros((n, n))
    active = np.full(n, -1)
    u = np.zeros(n)
    d, z, r = np.empty(n), np.empty(n), np.empty(n)
    in_active = np.zeros(m, np.bool_)
    # np.int64: a literal 0 would make numba compile the callees once more for it
    iq, next_eq, it = np.int64(0), 0, 0
    while it < max_iter:
        it += 1
        if next_eq < num_eq:  # equalities first, in order, approached from either side
            p = next_eq
            next_eq += 1
            sign = -1.0 if _dot(C[p], y) - b[p] > 0.0 else 1.0
        else:  # then the most violated inequality (relative to its bound's size)
            p, worst = -1, -tol
            for i in range(num_eq, m):
                if not in_active[i]:
                    s_i = (_dot(C[i], y) - b[i]) / (1.0 + abs(b[i]))
                    if s_i < worst:
                        p, worst = i, s_i
            if p < 0:
                return SOLVED
            sign = 1.0
        violation = sign * (_dot(C[p], y) - b[p])
        u_p, added = 0.0, False
        while it < max_iter:
            it += 1
            for k in range(n):  # d = J' (sign c_p)
                acc = 0.0
                for j in range(n):
                    acc += J[j, k] * C[p, j]
                d[k] = sign * acc
            for k in range(n):  # primal direction in the active rows' null space
                acc = 0.0
                for j in range(iq, n):
                    acc += J[k, j] * d[j]
                z[k] = acc
            for j in range(iq - 1, -1, -1):  # dual direction: R r = d[:iq]
                acc = d[j]
                for k in range(j + 1, iq):
                    acc -= R[j, k] * r[k]
                r[j] = acc / R[j, j]
            drop: int | np.int64
            t1, drop = np.inf, np.int64(-1)
            for j in range(iq):
                if active[j] >= num_eq and r[j] > 0.0 and u[j] / r[j] < t1:
                    t1, drop = u[j] / r[j], j
            zc = sign * _dot(z, C[p])
            t2 = max(-violation / zc, 0.0) if zc > 1e-14 else np.inf
            if t2 == np.inf and p < num_eq and abs(violation) <= tol * (1.0 + abs(b[p])):
                added = True  # a redundant, satisfied equality
                break
            t = min(t1, t2)
            if t == np.inf:
                return INFEASIBLE
            if t2 < np.inf:
                for k in range(n):
                    y[k] += t * z[k]
                violation = sign * (_dot(C[p], y) - b[p])
            for j in range(iq):
                u[j] -= t * r[j]
            u_p += t
            if t == t2:  # row p joins the active set
                _add(J, R, d, iq)
                active[iq], u[iq] = p, u_p
                in_active[p] = True
                iq += 1
                added = True
                break
            in_active[active[drop]] = False  # row `drop` leaves; retry p
            _drop(J, R, iq, drop)
            for j in range(drop, iq - 1):
                active[j], u[j] = active[j + 1], u[j + 1]
            iq -= 1
        if not added:
            return MAX_ITER
    return MAX_ITER


@njit(cache=True)
def solve_dense(p_diag: Any, q: Any, A: Any, lo: Any, hi: Any, tol: float = 1e-10,
                max_iter: int = 200) -> tuple[Any, int]:
    """``argmin 1/2 x' diag(p) x + q' x`` s.t. ``lo <= A x <= hi`` and a status code.

    Args:
        p_diag: ``(n,)`` positive diagonal of P.
        q: ``(n,)`` linear term.
        A: ``(m, n)`` rows; lo, hi: ``(m,)`` bounds (``-inf`` / ``inf`` for none).
        tol: relative feasibility tolerance of a row.
        max_iter: bound on active-set changes.

    Returns:
        ``(x, status)``: x ``(n,)`` and :data:`SOLVED`, :data:`INFEASIBLE` or
        :data:`MAX_ITER` (x is then not a solution).
    """
    m, n = A.shape
    scale = np.sqrt(p_diag)
    num_eq, num_rows = np.int64(0), 0  # np.int64: not a literal (one compilation)
    for i in range(m):
        if lo[i] == hi[i]:
            num_eq += 1
        else:
            num_rows += (lo[i] > -np.inf) + (hi[i] < np.inf)
    C = np.empty((num_eq + num_rows, n))
    b = np.empty(num_eq + num_rows)
    e, k = 0, num_eq
    for i in range(m):  # (element by element: no broadcasting code to compile)
        if lo[i] == hi[i]:
            for j in range(n):
                C[e, j] = A[i, j] / scale[j]
            b[e] = lo[i]
            e += 1
            continue
        if lo[i] > -np.inf:
            for j in range(n):
                C[k, j] = A[i, j] / scale[j]
            b[k] = lo[i]
            k += 1
        if hi[i] < np.inf:
            for j in range(n):
                C[k, j] = -(A[i, j] / scale[j])
            b[k] = -hi[i]
            k += 1
    y = -q / scale
    status = _solve_one_sided(C, b, num_eq, y, np.int64(max_iter), tol)
    return y / scale, status


def solve(p_diag: NDArray[np.float64], q: NDArray[np.float64], A: NDArray[np.float64],
          lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """:func:`solve_dense` for float64 inputs; None unless solved."""
    x, status = solve_dense(np.ascontiguousarray(p_diag, dtype=np.float64),
                            np.ascontiguousarray(q, dtype=np.float64),
                            np.ascontiguousarray(A, dtype=np.float64),
                            np.ascontiguousarray(lo, dtype=np.float64),
                            np.ascontiguousarray(hi, dtype=np.float64))
    return x if status == SOLVED and np.all(np.isfinite(x)) else None
