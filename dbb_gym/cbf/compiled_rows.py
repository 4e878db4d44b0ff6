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


@njit(cache=True)
def constraint_rows(center: Any, dims: Any, yaw: float, center_rate: Any, dims_rate: Any,
                    yaw_rate: float, points: Any, J: Any, q: Any, qd: Any, D: Any,
                    alpha: float, exact: bool, cubic: bool, gain: float,
                    recovery_rate: float) -> tuple[Any, Any, Any]:
    """``(a (R, 5), b (R,), h (R,))`` with rows ``a u <= b`` (unnormalised).

    Pairs (point l, obstacle j) in the order l K + j; ``recovery_rate <= 0`` means none,
    else the eq. (25) rows of pairs outside D come first, then one recovery row per pair.
    """
    L, K = points.shape[0], q.shape[0]
    c, s = np.cos(yaw), np.sin(yaw)
    vc0 = c * center_rate[0] + s * center_rate[1]  # R^T c'
    vc1 = -s * center_rate[0] + c * center_rate[1]
    w = yaw_rate
    n_pairs = L * K
    a = np.empty((n_pairs, 5))
    b = np.empty(n_pairs)
    h = np.empty(n_pairs)
    rec_a = np.empty((n_pairs, 5))
    rec_b = np.empty(n_pairs)
    rec_h = np.empty(n_pairs)
    outside = np.zeros(n_pairs, np.bool_)
    coef = np.empty(4)
    for l in range(L):  # noqa: E741 - the paper's index
        sx, sy, sz = points[l, 0], points[l, 1], points[l, 2]
        px, py, pz = sx * dims[0], sy * dims[1], sz * dims[2]
        dpx, dpy = sx * dims_rate[0], sy * dims_rate[1]
        vx, vy, vz = vc0 - w * py + dpx, vc1 + w * px + dpy, dims_rate[2] * (sz - 0.5)
        ax0, ay0 = -w * w * px - 2.0 * w * dpy, -w * w * py + 2.0 * w * dpx
        for j in range(K):
            k = l * K + j
            qx0, qy0 = q[j, 0] - center[0], q[j, 1] - center[1]
            qx, qy = qx0 * c + qy0 * s, -qx0 * s + qy0 * c  # (q - c)_xy R
            qdx, qdy = qd[j, 0] * c + qd[j, 1] * s, -qd[j, 0] * s + qd[j, 1] * c
            rx, ry, rz = px - qx, py - qy, pz - (q[j, 2] - center[2])
            rdx, rdy, rdz = vx - qdx, vy - qdy, vz - qd[j, 2]
            dist = max(np.sqrt(rx * rx + ry * ry + rz * rz), 1e-9)
            ux, uy, uz = rx / dist, ry / dist, rz / dist
            v_perp = ux * rdx + uy * rdy + uz * rdz
            hk = 2.0 * alpha * (dist - D[j]) - v_perp * v_perp
            coef[0], coef[1], coef[2] = ux * sx, uy * sy, uz * (sz - 0.5)
            coef[3] = uy * px - ux * py
            radial_drift = ux * ax0 + uy * ay0
            tangential = (rdx * rdx + rdy * rdy + rdz * rdz - v_perp * v_perp) / dist
            lf = 2.0 * v_perp * (alpha - radial_drift - (tangential if exact else 0.0))
            scale = -2.0 * v_perp
            for m in range(3):
                g = coef[0] * J[0, m] + coef[1] * J[1, m] + coef[2] * J[2, m] \
                    + coef[3] * J[3, m]
                rec_a[k, m] = -g
                a[k, m] = -scale * g
            rec_a[k, 3], rec_a[k, 4] = -ux, -uy
            a[k, 3], a[k, 4] = -scale * ux, -scale * uy
            b[k] = lf + (gain * hk * hk * hk if cubic else gain * hk)
            h[k] = hk
            if recovery_rate > 0.0:
                h0 = dist - D[j]
                rec_b[k] = radial_drift + tangential + 2.0 * recovery_rate * v_perp \
                    + recovery_rate * recovery_rate * h0
                rec_h[k] = h0
                outside[k] = h0 >= 0.0
    if recovery_rate <= 0.0:
        return a, b, h
    n_out = 0
    for k in range(n_pairs):
        n_out += outside[k]
    rows = n_out + n_pairs
    a_all, b_all, h_all = np.empty((rows, 5)), np.empty(rows), np.empty(rows)
    r = 0
    for k in range(n_pairs):
        if outside[k]:
            a_all[r], b_all[r], h_all[r] = a[k], b[k], h[k]
            r += 1
    a_all[r:], b_all[r:], h_all[r:] = rec_a, rec_b, rec_h
    return a_all, b_all, h_all
