"""The CBF-QP filter of B environments in one compiled call (numba).

:func:`solve_rows` is :meth:`~dbb_gym.cbf.filter.CBFQPFilter.solve` after the rows are
built, normalised and pruned (:func:`~dbb_gym.cbf.compiled_rows.screened_rows`): accept
u_n when it is feasible, else solve the screened hard QP, then (staged) the limit-relaxed
and the fully relaxed QPs, else brake — with the dense active-set solver
(:mod:`dbb_gym.cbf.dense_qp`) and the same tolerances, so that its answers are those of
the numpy path with ``backend="active-set"``.
:func:`limit_rows` and :func:`braking_input` are the filter's methods of the same names;
:func:`filter_batch` runs rows, limits and QP logic for every environment
(``tests/test_filter_backends.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbb_gym.cbf.compiled_rows import screened_rows
from dbb_gym.cbf.dense_qp import SOLVED, solve_dense
from dbb_gym.model.kernels import smallest
from dbb_gym.sim.kernels import batched, njit, prange

OPTIMAL, RELAXED, FALLBACK = 0, 1, 2
_HARD, _LIMITS, _ALL = 0, 1, 2  # the QP's stages, passed as np.int64: one compilation


@njit(cache=True, error_model="numpy")
def matvec(A: Any, x: Any) -> Any:
    """``A @ x`` in plain loops.

    For the filter's short rows a BLAS call (and its shape checks, compiled with their
    messages) costs more than the product.
    """
    out = np.empty(A.shape[0])
    for i in range(A.shape[0]):
        total = 0.0
        for j in range(A.shape[1]):
            total += A[i, j] * x[j]
        out[i] = total
    return out


@njit(cache=True)
def _assemble(a: Any, b: Any, norm: Any, working: Any, count: int, A_lim: Any, lo: Any,
              hi: Any, n: int, K: int, bound: Any, hold_cbf_slack: bool
              ) -> tuple[Any, Any, Any]:
    """The QP's rows: as ``CBFQPFilter._assemble`` (working set, limits, box, slacks)."""
    M = A_lim.shape[0]
    relax = n == 7
    m = K + (2 * M if relax else M) + 5 + (2 if relax else 0)
    A = np.zeros((m, n))
    low, high = np.full(m, -np.inf), np.full(m, np.inf)
    for i in range(count):
        k = working[i]
        for j in range(5):  # (element by element: no broadcasting code to compile)
            A[i, j] = a[k, j]
        high[i] = b[k]
        if relax:
            A[i, 5] = -1.0 / norm[k]
    if relax:
        for i in range(M):
            for j in range(5):
                A[K + i, j] = A[K + M + i, j] = A_lim[i, j]
            A[K + i, 6], low[K + i] = 1.0, lo[i]
            A[K + M + i, 6], high[K + M + i] = -1.0, hi[i]
        row = K + 2 * M
    else:
        for i in range(M):
            for j in range(5):
                A[K + i, j] = A_lim[i, j]
            low[K + i], high[K + i] = lo[i], hi[i]
        row = K + M
    for i in range(5):
        A[row + i, i] = 1.0
        low[row + i], high[row + i] = -bound[i], bound[i]
    if relax:
        A[row + 5, 5] = A[row + 6, 6] = 1.0
        low[row + 5] = low[row + 6] = 0.0
        if hold_cbf_slack:
            high[row + 5] = 0.0
    return A, low, high


@njit(cache=True)
def _screened(a: Any, b: Any, norm: Any, A_lim: Any, lo: Any, hi: Any, u_n: Any, bound: Any,
              w: Any, slack_penalty: float, K: int, stage: int | np.int64, feas_tol: float,
              active_tol: float) -> tuple[Any, bool]:
    """The QP over all rows with a working set of K CBF rows (``CBFQPFilter._screened``)."""
    n = 5 if stage == _HARD else 7
    p, q = np.full(n, slack_penalty), np.zeros(n)
    for i in range(5):
        p[i], q[i] = w[i], -w[i] * u_n[i]
    r = a.shape[0]
    margin = b - matvec(a, u_n) if r > 0 else np.empty(0)
    count = min(K, r)
    working = np.empty(K, np.int64)
    first = smallest(margin, count)
    for i in range(count):
        working[i] = first[i]
    for _ in range(8):
        A, low, high = _assemble(a, b, norm, working, count, A_lim, lo, hi, n, K, bound,
                                 stage == _LIMITS)
        x, status = solve_dense(p, q, A, low, high)
        if status != SOLVED:
            return x, False
        u = x[:5]
        for i in range(5):
            if abs(u[i]) > bound[i] + feas_tol:
                return x, False
        if stage == _HARD:
            lim_val = matvec(A_lim, u)
            for i in range(lim_val.shape[0]):
                if lim_val[i] < lo[i] - feas_tol or lim_val[i] > hi[i] + feas_tol:
                    return x, False
        if r == 0:
            return x, True
        violation = matvec(a, u) - b
        if stage == _ALL:
            violation = violation - x[5] / norm
        worst = -np.inf
        for i in range(r):
            worst = max(worst, violation[i])
        if worst <= feas_tol:
            return x, True
        # Keep the working rows still (nearly) active, then the most violated others.
        in_set = np.zeros(r, np.bool_)
        kept = 0
        new = np.empty(K, np.int64)
        for i in range(count):
            k = working[i]
            if violation[k] > -active_tol:
                new[kept] = k
                in_set[k] = True
                kept += 1
        for k in smallest(-violation, K):  # enough: at most `kept` of them are in the set
            if kept == K:
                break
            if not in_set[k]:
                new[kept] = k
                in_set[k] = True
                kept += 1
        working, count = new, kept
    return np.zeros(n), False


@njit(cache=True)
def solve_rows(a: Any, b: Any, norm: Any, stuck: float, A_lim: Any, lo: Any, hi: Any,
               u_n: Any, bound: Any, w: Any, slack_penalty: float, K: int, staged: bool,
               braking: Any, feas_tol: float, active_tol: float
               ) -> tuple[Any, int, float, float, int]:
    """``(u, status, slack, cbf_slack, active)`` for one environment's normalised rows.

    ``a, b, norm, stuck`` as :func:`~dbb_gym.cbf.compiled_rows.screened_rows` gives them:
    u_n if it is feasible, else the screened QPs.
    """
    u = u_n.copy()
    solved = False
    if staged or stuck <= feas_tol:
        feasible = True
        for j in range(5):
            feasible &= abs(u_n[j]) <= bound[j]
        lim_val = matvec(A_lim, u_n)
        for i in range(lim_val.shape[0]):
            feasible &= lo[i] <= lim_val[i] <= hi[i]
        if a.shape[0] > 0:
            values = matvec(a, u_n)
            for i in range(values.shape[0]):
                feasible &= values[i] <= b[i]
        if feasible:
            solved = True
        else:
            x, solved = _screened(a, b, norm, A_lim, lo, hi, u_n, bound, w, slack_penalty, K,
                                  np.int64(_HARD), feas_tol, active_tol)
            if solved:
                u = x[:5].copy()
    status = OPTIMAL
    slack = stuck if staged else 0.0
    cbf_slack = 0.0
    if not solved:
        status = RELAXED
        ok, stage = False, _ALL
        x = np.zeros(7)
        if staged:
            x, ok = _screened(a, b, norm, A_lim, lo, hi, u_n, bound, w, slack_penalty, K,
                              np.int64(_LIMITS), feas_tol, active_tol)
            stage = _LIMITS if ok else _ALL
        if not ok:
            x, ok = _screened(a, b, norm, A_lim, lo, hi, u_n, bound, w, slack_penalty, K,
                              np.int64(_ALL), feas_tol, active_tol)
        if not ok:
            status = FALLBACK
            u = braking.copy()
        else:
            u = x[:5].copy()
            slack = max(max(x[5], x[6], 0.0), stuck)
            cbf_slack = max(x[5] if stage == _ALL else 0.0, stuck)
    if status == OPTIMAL and stuck > feas_tol:
        status, cbf_slack = RELAXED, stuck
    active = 0
    if a.shape[0] > 0:
        active += int(np.sum(matvec(a, u) >= b - active_tol))
    lim_val = matvec(A_lim, u)
    for i in range(lim_val.shape[0]):
        if lim_val[i] <= lo[i] + active_tol or lim_val[i] >= hi[i] - active_tol:
            active += 1
    return u, status, slack, cbf_slack, active


@njit(cache=True)
def limit_rows(limit_matrix: Any, dims: Any, yaw: float, center_rate: Any, dims_rate: Any,
               yaw_rate: float, h: float, dims_min: Any, dims_max: Any, yaw_rate_max: float,
               center_speed_max: float, dims_rate_max: float, dims_barrier_rate: float
               ) -> tuple[Any, Any, Any]:
    """``CBFQPFilter.limit_rows`` (eqs. 34-35 with the frame fix); a rate <= 0 means none."""
    A = limit_matrix.copy()
    c, s = np.cos(yaw), np.sin(yaw)
    A[4, 3], A[4, 4], A[5, 3], A[5, 4] = c, -s, s, c
    M = A.shape[0]
    lo, hi = np.full(M, -np.inf), np.full(M, np.inf)
    w = dims_barrier_rate
    for i in range(3):
        if w <= 0.0:  # eq. (34): d + d' h + d'' h^2 / 2 within the limits
            drift = 2.0 * (dims[i] / h**2 + dims_rate[i] / h)
            lo[i] = 2.0 * dims_min[i] / h**2 - drift
            hi[i] = 2.0 * dims_max[i] / h**2 - drift
        else:
            lo[i] = -2.0 * w * dims_rate[i] - w * w * (dims[i] - dims_min[i])
            hi[i] = -2.0 * w * dims_rate[i] + w * w * (dims_max[i] - dims[i])
    lo[3], hi[3] = (-yaw_rate_max - yaw_rate) / h, (yaw_rate_max - yaw_rate) / h
    for i in range(2):
        lo[4 + i] = (-center_speed_max - center_rate[i]) / h
        hi[4 + i] = (center_speed_max - center_rate[i]) / h
        if dims_rate_max > 0.0:
            lo[6 + i] = (-dims_rate_max - dims_rate[i]) / h
            hi[6 + i] = (dims_rate_max - dims_rate[i]) / h
    return A, lo, hi


@njit(cache=True)
def braking_input(yaw: float, center_rate: Any, dims_rate: Any, yaw_rate: float, h: float,
                  j32: float, bound: Any) -> Any:
    """``CBFQPFilter.braking_input``: decelerate d_x, d_y, theta and c within h."""
    u = np.empty(5)
    u[0], u[1] = -dims_rate[0] / h, -dims_rate[1] / h
    u[2] = -yaw_rate / (h * j32) if abs(j32) > 1e-6 else -yaw_rate / h
    c, s = np.cos(yaw), np.sin(yaw)
    vx, vy = -center_rate[0] / h, -center_rate[1] / h
    u[3], u[4] = c * vx + s * vy, -s * vx + c * vy
    for i in range(5):
        u[i] = min(max(u[i], -bound[i]), bound[i])
    return u


@njit(cache=True, error_model="numpy")
def _sensed(q: Any, qd: Any, D: Any, sensed: Any) -> tuple[Any, Any, Any]:
    """The sensed obstacles' rows of ``q, qd (K, 3)`` and ``D (K,)``, in order (copies)."""
    count = 0
    for k in range(sensed.shape[0]):
        count += sensed[k]
    q_s, qd_s, D_s = np.empty((count, 3)), np.empty((count, 3)), np.empty(count)
    i = 0
    for k in range(sensed.shape[0]):
        if sensed[k]:
            for c in range(3):
                q_s[i, c], qd_s[i, c] = q[k, c], qd[k, c]
            D_s[i] = D[k]
            i += 1
    return q_s, qd_s, D_s


@batched
def filter_batch(center: Any, dims: Any, yaw: Any, center_rate: Any, dims_rate: Any,
                 yaw_rate: Any, limit_dims: Any, limit_rates: Any, q: Any, qd: Any, D: Any,
                 sensed: Any, u_n: Any, points: Any,
                 J: Any, limit_matrix: Any, J2: Any, limit_matrix2: Any, paired: bool,
                 paired_rows: Any, h: float, dims_min: Any, dims_max: Any,
                 yaw_rate_max: float, center_speed_max: float, dims_rate_max: float,
                 dims_barrier_rate: float, alpha: float, exact: bool, cubic: bool,
                 gain: float, recovery_rate: float, bound: Any, w: Any, slack_penalty: float,
                 K: int, staged: bool, feas_tol: float, active_tol: float
                 ) -> tuple[Any, Any, Any, Any, Any]:
    """The whole filter for B environments in one call: rows, limits, QPs, fallback.

    ``limit_dims``, ``limit_rates`` ``(B, 3)``: the d and d' the limit rows hold (the box's,
    or with a grasp envelope its d_x, d_y the grasp's, ``GraspEnvelope``).
    Each environment has its own model: J ``(B, 4, 3)`` and limit_matrix ``(B, 8, 5)``;
    with ``paired``, the input is also kept safe for a second model (J2, limit_matrix2):
    its CBF rows and its limit rows ``paired_rows`` (those that depend on J) are added.
    Returns ``u (B, 5)`` and per environment the status code, slack, CBF slack and the
    number of active rows. The environments run in parallel (:mod:`dbb_gym.sim.kernels`,
    *Every core*).
    """
    B = center.shape[0]
    u_out = np.empty((B, 5))
    status = np.empty(B, np.int64)
    slack, cbf_slack = np.empty(B), np.empty(B)
    active = np.empty(B, np.int64)
    for e in prange(B):  # independent environments: any thread count, same result
        qe, qde, De = _sensed(q[e], qd[e], D[e], sensed[e])
        a, b, norm, stuck = screened_rows(
            center[e], dims[e], yaw[e], center_rate[e], dims_rate[e], yaw_rate[e], points,
            J[e], qe, qde, De, alpha, exact, cubic, gain, recovery_rate, bound)
        A_lim, lo, hi = limit_rows(limit_matrix[e], limit_dims[e], yaw[e], center_rate[e],
                                   limit_rates[e], yaw_rate[e], h, dims_min, dims_max,
                                   yaw_rate_max, center_speed_max, dims_rate_max,
                                   dims_barrier_rate)
        if paired:
            a2, b2, norm2, stuck2 = screened_rows(
                center[e], dims[e], yaw[e], center_rate[e], dims_rate[e], yaw_rate[e], points,
                J2[e], qe, qde, De, alpha, exact, cubic, gain, recovery_rate, bound)
            a, b, norm = np.vstack((a, a2)), np.concatenate((b, b2)), np.concatenate((norm, norm2))
            stuck = max(stuck, stuck2)
            A_lim = np.vstack((A_lim, limit_matrix2[e][paired_rows]))
            lo, hi = np.concatenate((lo, lo[paired_rows])), np.concatenate((hi, hi[paired_rows]))
        braking = braking_input(yaw[e], center_rate[e], dims_rate[e], yaw_rate[e], h,
                                J[e, 3, 2], bound)
        u, status[e], slack[e], cbf_slack[e], active[e] = solve_rows(
            a, b, norm, stuck, A_lim, lo, hi, u_n[e], bound, w, slack_penalty, K, staged,
            braking, feas_tol, active_tol)
        for i in range(5):
            u_out[e, i] = u[i]
    return u_out, status, slack, cbf_slack, active
