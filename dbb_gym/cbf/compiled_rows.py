"""The CBF rows of one box in one compiled pass (numba): eqs. (19)-(26) and recovery rows.

:func:`constraint_rows` computes what :meth:`~dbb_gym.cbf.filter.CBFQPFilter.
constraint_rows` computes with numpy (:func:`~dbb_gym.cbf.rows.cbf_rows` plus the
recovery rows), pair by pair without temporaries. Equal to the numpy path to rounding
(``tests/test_compiled_rows.py``). A building block of the batched shield (issue 12).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbb_gym.sim.kernels import njit

# all_pairs' fields (its docstring), the second axis of its output.
_ROW, _REC_B, _H0, _SCALE, _B, _H, _LENGTH, _REACH = 0, 5, 6, 7, 8, 9, 10, 11
_FIELDS = 12


@njit(cache=True, error_model="numpy")
def all_pairs(center: Any, dims: Any, yaw: float, center_rate: Any, dims_rate: Any,
              yaw_rate: float, points: Any, J: Any, q: Any, qd: Any, D: Any, alpha: float,
              exact: bool, cubic: bool, gain: float, recovery_rate: float, bound: Any
              ) -> Any:
    """The rows of every pair (obstacle j, virtual point l): ``out (K, 12, L)``.

    Along the second axis: the pair's recovery row ``row = -(g, u_x, u_y)`` (5 fields),
    its right-hand side and h0 ``= dist - D``; the eq. (25) row's scale ``-2 v_perp`` (that
    row is ``scale * row``), right-hand side and h; the recovery row's norm and its reach
    ``sum_i |row_i| bound_i``. The loop over the points has no branch (the compiler
    vectorises it).
    """
    L, K = points.shape[0], q.shape[0]
    sx, sy, sz = points[:, 0].copy(), points[:, 1].copy(), points[:, 2].copy()
    out = np.empty((K, _FIELDS, L))
    c, s = np.cos(yaw), np.sin(yaw)
    vc0 = c * center_rate[0] + s * center_rate[1]  # R^T c'
    vc1 = -s * center_rate[0] + c * center_rate[1]
    w = yaw_rate
    d0, d1, d2, dr0, dr1, dr2 = dims[0], dims[1], dims[2], dims_rate[0], dims_rate[1], dims_rate[2]
    J00, J01, J02, J10, J11, J12 = J[0, 0], J[0, 1], J[0, 2], J[1, 0], J[1, 1], J[1, 2]
    J20, J21, J22, J30, J31, J32 = J[2, 0], J[2, 1], J[2, 2], J[3, 0], J[3, 1], J[3, 2]
    b0, b1, b2, b3, b4 = bound[0], bound[1], bound[2], bound[3], bound[4]
    tangential_on = 1.0 if exact else 0.0
    for j in range(K):
        qx0, qy0 = q[j, 0] - center[0], q[j, 1] - center[1]
        qx, qy = qx0 * c + qy0 * s, -qx0 * s + qy0 * c  # (q - c)_xy R
        qdx, qdy = qd[j, 0] * c + qd[j, 1] * s, -qd[j, 0] * s + qd[j, 1] * c
        qz, qdz, Dj = q[j, 2] - center[2], qd[j, 2], D[j]
        o = out[j]
        for l in range(L):  # noqa: E741 - the paper's index
            px, py, pz = sx[l] * d0, sy[l] * d1, sz[l] * d2
            dpx, dpy = sx[l] * dr0, sy[l] * dr1
            vx, vy, vz = vc0 - w * py + dpx, vc1 + w * px + dpy, dr2 * (sz[l] - 0.5)
            ax0, ay0 = -w * w * px - 2.0 * w * dpy, -w * w * py + 2.0 * w * dpx
            rx, ry, rz = px - qx, py - qy, pz - qz
            rdx, rdy, rdz = vx - qdx, vy - qdy, vz - qdz
            dist = np.sqrt(rx * rx + ry * ry + rz * rz)
            dist = dist if dist > 1e-9 else 1e-9
            inv = 1.0 / dist
            ux, uy, uz = rx * inv, ry * inv, rz * inv
            v_perp = ux * rdx + uy * rdy + uz * rdz
            hk = 2.0 * alpha * (dist - Dj) - v_perp * v_perp
            c0, c1, c2, c3 = ux * sx[l], uy * sy[l], uz * (sz[l] - 0.5), uy * px - ux * py
            radial_drift = ux * ax0 + uy * ay0
            tangential = (rdx * rdx + rdy * rdy + rdz * rdz - v_perp * v_perp) * inv
            lf = 2.0 * v_perp * (alpha - radial_drift - tangential_on * tangential)
            g0 = -(c0 * J00 + c1 * J10 + c2 * J20 + c3 * J30)
            g1 = -(c0 * J01 + c1 * J11 + c2 * J21 + c3 * J31)
            g2 = -(c0 * J02 + c1 * J12 + c2 * J22 + c3 * J32)
            o[0, l], o[1, l], o[2, l], o[3, l], o[4, l] = g0, g1, g2, -ux, -uy
            o[_REC_B, l] = radial_drift + tangential + 2.0 * recovery_rate * v_perp \
                + recovery_rate * recovery_rate * (dist - Dj)
            o[_H0, l] = dist - Dj
            o[_SCALE, l] = -2.0 * v_perp
            o[_B, l] = lf + (gain * hk * hk * hk if cubic else gain * hk)
            o[_H, l] = hk
            o[_LENGTH, l] = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2 + ux * ux + uy * uy)
            o[_REACH, l] = abs(g0) * b0 + abs(g1) * b1 + abs(g2) * b2 + abs(ux) * b3 \
                + abs(uy) * b4
    return out


@njit(cache=True, error_model="numpy")
def constraint_rows(center: Any, dims: Any, yaw: float, center_rate: Any, dims_rate: Any,
                    yaw_rate: float, points: Any, J: Any, q: Any, qd: Any, D: Any,
                    alpha: float, exact: bool, cubic: bool, gain: float,
                    recovery_rate: float) -> tuple[Any, Any, Any]:
    """``(a (R, 5), b (R,), h (R,))`` with rows ``a u <= b`` (unnormalised).

    Pairs (point l, obstacle j) in the order l K + j; ``recovery_rate <= 0`` means none,
    else the eq. (25) rows of pairs outside D come first, then one recovery row per pair.
    """
    L, K = points.shape[0], q.shape[0]
    o = all_pairs(center, dims, yaw, center_rate, dims_rate, yaw_rate, points, J, q, qd, D,
                  alpha, exact, cubic, gain, recovery_rate, np.zeros(5))
    recovering = recovery_rate > 0.0
    rows = L * K  # every pair's eq. (25) row, or (recovering) every pair's recovery row
    if recovering:  # ... and the eq. (25) rows of the pairs outside D
        rows += int(np.sum(o[:, _H0, :] >= 0.0))
    a, b, h = np.empty((rows, 5)), np.empty(rows), np.empty(rows)
    r = 0
    for l in range(L):  # noqa: E741
        for j in range(K):
            if not recovering or o[j, _H0, l] >= 0.0:
                for i in range(5):
                    a[r, i] = o[j, _SCALE, l] * o[j, _ROW + i, l]
                b[r], h[r] = o[j, _B, l], o[j, _H, l]
                r += 1
    if recovering:
        for l in range(L):  # noqa: E741
            for j in range(K):
                for i in range(5):
                    a[r, i] = o[j, _ROW + i, l]
                b[r], h[r] = o[j, _REC_B, l], o[j, _H0, l]
                r += 1
    return a, b, h


@njit(cache=True, error_model="numpy")
def screened_rows(center: Any, dims: Any, yaw: float, center_rate: Any, dims_rate: Any,
                  yaw_rate: float, points: Any, J: Any, q: Any, qd: Any, D: Any,
                  alpha: float, exact: bool, cubic: bool, gain: float, recovery_rate: float,
                  bound: Any) -> tuple[Any, Any, Any, float]:
    """``(a, b, norm, stuck)``: :func:`constraint_rows` normalised and screened.

    The rows of :func:`constraint_rows`, in its order, each divided by its norm, and only
    those an input within ``bound`` (the box ``|u_i| <= bound_i``) can make active:
    ``sum_i |a_i| bound_i > b`` (the others hold for every admissible input). ``stuck``
    is the largest ``-b`` of the rows of (near) zero norm, which no input changes.
    Equal to rounding to :func:`constraint_rows` normalised and pruned as the numpy path
    does it (:meth:`~dbb_gym.cbf.filter.CBFQPFilter.solve`; ``tests/test_compiled_rows.py``),
    in one pass over the pairs that the compiler vectorises and with no array of all rows.
    """
    L, K = points.shape[0], q.shape[0]
    o = all_pairs(center, dims, yaw, center_rate, dims_rate, yaw_rate, points, J, q, qd, D,
                  alpha, exact, cubic, gain, recovery_rate, bound)
    recovering = recovery_rate > 0.0
    rows = L * K * (2 if recovering else 1)
    a, b, norm = np.empty((rows, 5)), np.empty(rows), np.empty(rows)
    count, stuck = 0, 0.0
    for family in range(2 if recovering else 1):  # the eq. (25) rows, then the recovery rows
        for l in range(L):  # noqa: E741 - the paper's index
            for j in range(K):
                if family == 0 and recovering and not o[j, _H0, l] >= 0.0:
                    continue
                k = abs(o[j, _SCALE, l]) if family == 0 else 1.0
                rhs = o[j, _B, l] if family == 0 else o[j, _REC_B, l]
                size = k * o[j, _LENGTH, l]
                if size < 1e-9:
                    stuck = max(stuck, -rhs)  # a violation no input changes
                elif k * o[j, _REACH, l] > rhs:  # an input in the box can make it active
                    sign = -1.0 if family == 0 and o[j, _SCALE, l] < 0.0 else 1.0
                    inv = sign / o[j, _LENGTH, l]
                    for i in range(5):
                        a[count, i] = o[j, _ROW + i, l] * inv
                    b[count], norm[count] = rhs / size, size
                    count += 1
    return a[:count], b[:count], norm[:count], stuck
