"""The per-step measurements of the plant, compiled (numba), environment by environment.

A control period of one environment is a few dozen tiny array operations besides the
physics: the box's yaw (Procrustes), its bounding box, the grasp rates, eq. (9) with the
formation keeping and the mesh's clearances. In numpy each is a chain of calls on arrays
of a handful of numbers, and the call overhead dominates a single environment's step.
These kernels compute the same formulas in one pass per environment; the numpy functions
they stand in for (named in each docstring) stay as the reference and are used without
numba. The two agree to rounding (``tests/test_model_kernels.py``), not bit for bit: the
order of a few sums differs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbb_gym.sim.kernels import AVAILABLE, njit

#: The numpy functions hand over to these kernels (numba installed; tests switch it off).
ENABLED = AVAILABLE

__all__ = ["ENABLED", "box_with_yaw", "clearances", "gripper_accelerations", "gripper_map",
           "grasp_rates", "nearest_obstacles", "procrustes_rotation"]


@njit(cache=True)
def procrustes_rotation(points: Any, reference: Any) -> Any:
    """:func:`dbb_gym.model.bbox.procrustes_rotation`: ``(B,)`` from two ``(B, M, 2)`` sets."""
    B, M = points.shape[0], points.shape[1]
    out = np.empty(B)
    for b in range(B):
        qx = qy = rx = ry = 0.0
        for m in range(M):
            qx += points[b, m, 0]
            qy += points[b, m, 1]
            rx += reference[b, m, 0]
            ry += reference[b, m, 1]
        qx, qy, rx, ry = qx / M, qy / M, rx / M, ry / M
        cross = dot = 0.0
        for m in range(M):
            q0, q1 = points[b, m, 0] - qx, points[b, m, 1] - qy
            r0, r1 = reference[b, m, 0] - rx, reference[b, m, 1] - ry
            cross += r0 * q1 - r1 * q0
            dot += r0 * q0 + r1 * q1
        out[b] = np.arctan2(cross, dot)
    return out


@njit(cache=True)
def box_with_yaw(points: Any, yaw: Any) -> tuple[Any, Any]:
    """:func:`dbb_gym.model.bbox.box_with_yaw`: centres and dims ``(B, 3)`` of ``(B, M, 3)``."""
    B, M = points.shape[0], points.shape[1]
    center, dims = np.empty((B, 3)), np.empty((B, 3))
    for b in range(B):
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for m in range(M):
            x, y = points[b, m, 0], points[b, m, 1]
            local = (c * x + s * y, -s * x + c * y, points[b, m, 2])  # R^T p
            for k in range(3):
                lo[k] = min(lo[k], local[k])
                hi[k] = max(hi[k], local[k])
        mx, my = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
        center[b, 0], center[b, 1] = c * mx - s * my, s * mx + c * my
        center[b, 2] = 0.5 * (lo[2] + hi[2])
        for k in range(3):
            dims[b, k] = hi[k] - lo[k]
    return center, dims


@njit(cache=True)
def grasp_rates(positions: Any, velocities: Any, center: Any, yaw: Any,
                tolerance: float) -> tuple[Any, Any, Any]:
    """:func:`dbb_gym.engine.plant.grasp_rates`: c'_xy, d'_xy ``(B, 2)`` and theta' ``(B,)``."""
    B, N = positions.shape[0], positions.shape[1]
    center_rate, dims_rate, yaw_rate = np.empty((B, 2)), np.empty((B, 2)), np.empty(B)
    p_bb, v_bb = np.empty((N, 2)), np.empty((N, 2))
    for b in range(B):
        px = py = vx = vy = 0.0
        for i in range(N):
            px += positions[b, i, 0]
            py += positions[b, i, 1]
            vx += velocities[b, i, 0]
            vy += velocities[b, i, 1]
        px, py, vx, vy = px / N, py / N, vx / N, vy / N
        moment = inertia = 0.0
        for i in range(N):
            r0, r1 = positions[b, i, 0] - px, positions[b, i, 1] - py
            w0, w1 = velocities[b, i, 0] - vx, velocities[b, i, 1] - vy
            moment += r0 * w1 - r1 * w0
            inertia += r0 * r0 + r1 * r1
        w = moment / inertia
        cx, cy = center[b, 0], center[b, 1]
        crx, cry = vx - w * (cy - py), vy + w * (cx - px)  # v_g + theta' x (c - p_g)
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        for i in range(N):
            dx, dy = positions[b, i, 0] - cx, positions[b, i, 1] - cy
            ex, ey = velocities[b, i, 0] - crx, velocities[b, i, 1] - cry
            p_bb[i, 0], p_bb[i, 1] = c * dx + s * dy, -s * dx + c * dy
            v_bb[i, 0] = c * ex + s * ey + w * p_bb[i, 1]
            v_bb[i, 1] = -s * ex + c * ey - w * p_bb[i, 0]
        for k in range(2):
            top, bottom = p_bb[0, k], p_bb[0, k]
            for i in range(N):
                top, bottom = max(top, p_bb[i, k]), min(bottom, p_bb[i, k])
            v_hi = n_hi = v_lo = n_lo = 0.0
            for i in range(N):
                if p_bb[i, k] >= top - tolerance:
                    v_hi += v_bb[i, k]
                    n_hi += 1.0
                if p_bb[i, k] <= bottom + tolerance:
                    v_lo += v_bb[i, k]
                    n_lo += 1.0
            dims_rate[b, k] = v_hi / n_hi - v_lo / n_lo
        center_rate[b, 0], center_rate[b, 1], yaw_rate[b] = crx, cry, w
    return center_rate, dims_rate, yaw_rate


@njit(cache=True)
def _in_box(positions: Any, velocities: Any, center: Any, center_rate: Any, c: float,
            s: float, w: float, b: int, p_bb: Any, pd_bb: Any) -> None:
    """Eq. (10) and the BB-relative velocity of environment b's grippers, into p_bb, pd_bb."""
    for i in range(positions.shape[1]):
        dx, dy = positions[b, i, 0] - center[b, 0], positions[b, i, 1] - center[b, 1]
        ex = velocities[b, i, 0] - center_rate[b, 0]
        ey = velocities[b, i, 1] - center_rate[b, 1]
        p_bb[i, 0], p_bb[i, 1] = c * dx + s * dy, -s * dx + c * dy
        pd_bb[i, 0] = c * ex + s * ey + w * p_bb[i, 1]  # R^T (p' - c') - w x p_bb
        pd_bb[i, 1] = -s * ex + c * ey - w * p_bb[i, 0]


@njit(cache=True)
def _formation(p_bb: Any, pd_bb: Any, projector: Any, gain: float, out: Any) -> None:
    """BB-frame formation keeping ``-k P p_bb - 2 sqrt(k) P p'_bb`` (flat x0, y0, ...)."""
    n2 = out.shape[0]
    damping = 2.0 * np.sqrt(gain)
    for r in range(n2):
        e = e_dot = 0.0
        for j in range(n2):
            e += projector[r, j] * p_bb[j // 2, j % 2]
            e_dot += projector[r, j] * pd_bb[j // 2, j % 2]
        out[r] = -gain * e - damping * e_dot


@njit(cache=True)
def gripper_accelerations(positions: Any, velocities: Any, center: Any, center_rate: Any,
                          yaw: Any, yaw_rate: Any, u: Any, projector: Any,
                          gain: float) -> Any:
    """Eq. (9) plus, for ``gain > 0``, the formation keeping: ``(B, N, 2)``.

    :func:`dbb_gym.model.dbb.gripper_accelerations` and
    ``TransportCore.formation_correction`` (projector ``(B, 2N, 2N)``), world frame.
    """
    B, N = positions.shape[0], positions.shape[1]
    out = np.empty((B, N, 2))
    p_bb, pd_bb, keep = np.empty((N, 2)), np.empty((N, 2)), np.zeros(2 * N)
    for b in range(B):
        c, s, w = np.cos(yaw[b]), np.sin(yaw[b]), yaw_rate[b]
        _in_box(positions, velocities, center, center_rate, c, s, w, b, p_bb, pd_bb)
        if gain > 0.0:
            _formation(p_bb, pd_bb, projector[b], gain, keep)
        for i in range(N):
            x, y = p_bb[i, 0], p_bb[i, 1]
            ax = (u[b, 3] - u[b, 2] * y - w * w * x - 2.0 * w * pd_bb[i, 1]
                  + 0.5 * u[b, 0] * np.sign(x)) + keep[2 * i]
            ay = (u[b, 4] + u[b, 2] * x - w * w * y + 2.0 * w * pd_bb[i, 0]
                  + 0.5 * u[b, 1] * np.sign(y)) + keep[2 * i + 1]
            out[b, i, 0], out[b, i, 1] = c * ax - s * ay, s * ax + c * ay
    return out


@njit(cache=True)
def gripper_map(positions: Any, velocities: Any, center: Any, center_rate: Any, yaw: Any,
                yaw_rate: Any, projector: Any, gain: float) -> tuple[Any, Any]:
    """Eq. (9) as ``G u + f``: ``G (B, 2N, 5)``, ``f (B, 2N)``.

    :func:`dbb_gym.model.dbb.gripper_map`, with the formation keeping in f for ``gain > 0``.
    """
    B, N = positions.shape[0], positions.shape[1]
    G, f = np.zeros((B, 2 * N, 5)), np.empty((B, 2 * N))
    p_bb, pd_bb, keep = np.empty((N, 2)), np.empty((N, 2)), np.zeros(2 * N)
    for b in range(B):
        c, s, w = np.cos(yaw[b]), np.sin(yaw[b]), yaw_rate[b]
        _in_box(positions, velocities, center, center_rate, c, s, w, b, p_bb, pd_bb)
        if gain > 0.0:
            _formation(p_bb, pd_bb, projector[b], gain, keep)
        for i in range(N):
            x, y = p_bb[i, 0], p_bb[i, 1]
            gx, gy = 0.5 * np.sign(x), 0.5 * np.sign(y)
            # Columns in BB axes: (gx, 0), (0, gy), z x p = (-y, x), e_x, e_y; then R.
            G[b, 2 * i, 0], G[b, 2 * i + 1, 0] = c * gx, s * gx
            G[b, 2 * i, 1], G[b, 2 * i + 1, 1] = -s * gy, c * gy
            G[b, 2 * i, 2], G[b, 2 * i + 1, 2] = -c * y - s * x, -s * y + c * x
            G[b, 2 * i, 3], G[b, 2 * i + 1, 3] = c, s
            G[b, 2 * i, 4], G[b, 2 * i + 1, 4] = -s, c
            fx = -w * w * x - 2.0 * w * pd_bb[i, 1] + keep[2 * i]
            fy = -w * w * y + 2.0 * w * pd_bb[i, 0] + keep[2 * i + 1]
            f[b, 2 * i], f[b, 2 * i + 1] = c * fx - s * fy, s * fx + c * fy
    return G, f


@njit(cache=True)
def clearances(nodes: Any, centers: Any, valid: Any, radii: Any,
               safety_distances: Any) -> Any:
    """``(2, B)`` clearances from the radii and from the safety distances.

    ``TransportCore.clearances``: min over nodes and valid obstacles of ``|node - q| - rho``
    and of ``|node - q| - D`` (+inf without obstacles).
    """
    B, n, K = nodes.shape[0], nodes.shape[1], centers.shape[1]
    out = np.full((2, B), np.inf)
    for b in range(B):
        for k in range(K):
            if not valid[b, k]:
                continue
            qx, qy, qz = centers[b, k, 0], centers[b, k, 1], centers[b, k, 2]
            nearest2 = np.inf
            for m in range(n):
                dx, dy, dz = nodes[b, m, 0] - qx, nodes[b, m, 1] - qy, nodes[b, m, 2] - qz
                nearest2 = min(nearest2, dx * dx + dy * dy + dz * dz)
            nearest = np.sqrt(nearest2)
            out[0, b] = min(out[0, b], nearest - radii[b, k])
            out[1, b] = min(out[1, b], nearest - safety_distances[b, k])
    return out


@njit(cache=True)
def smallest(values: Any, count: int) -> Any:
    """Indices of the ``count`` smallest values, ascending, ties by index.

    The first ``count`` entries of ``np.argsort(values, kind="stable")``, by insertion into
    a sorted list of ``count`` (one pass; most values are rejected at one comparison).
    """
    n = values.shape[0]
    count = max(0, min(count, n))
    best = np.empty(count, np.int64)
    if count == 0:  # no slot (K = 0) or no value: nothing to keep, nothing to compare with
        return best
    size = 0
    for i in range(n):
        v = values[i]
        if size == count:
            if not v < values[best[size - 1]]:
                continue
            size -= 1  # the largest kept value leaves
        pos = size
        while pos > 0 and values[best[pos - 1]] > v:
            best[pos] = best[pos - 1]
            pos -= 1
        best[pos] = i
        size += 1
    return best


@njit(cache=True)
def nearest_obstacles(centers: Any, velocities: Any, box_center: Any, box_rate: Any,
                      yaw: Any, sensed: Any, radii: Any, safety_distances: Any, count: int,
                      sensing_range: float, speed: float, length: float) -> Any:
    """The observation's obstacle part ``(B, count, 9)``.

    The ``count`` sensed obstacles nearest the box centre, with the features of
    ``ObservationLayout.slot_features`` (zeros when fewer are sensed).
    """
    B, K = centers.shape[0], centers.shape[1]
    out = np.zeros((B, count, 9))
    distance = np.empty(K)
    for b in range(B):
        for k in range(K):
            dx = centers[b, k, 0] - box_center[b, 0]
            dy = centers[b, k, 1] - box_center[b, 1]
            dz = centers[b, k, 2] - box_center[b, 2]
            distance[k] = np.sqrt(dx * dx + dy * dy + dz * dz) if sensed[b, k] else np.inf
        order = smallest(distance, count)  # (not np.argsort: its quicksort compiles long)
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        for slot in range(min(count, K)):
            k = order[slot]
            if not np.isfinite(distance[k]):
                break
            rx = centers[b, k, 0] - box_center[b, 0]
            ry = centers[b, k, 1] - box_center[b, 1]
            vx = velocities[b, k, 0] - box_rate[b, 0]
            vy = velocities[b, k, 1] - box_rate[b, 1]
            feature = out[b, slot]
            feature[0] = (c * rx + s * ry) / sensing_range  # R^T r
            feature[1] = (-s * rx + c * ry) / sensing_range
            feature[2] = (centers[b, k, 2] - box_center[b, 2]) / sensing_range
            feature[3] = (c * vx + s * vy) / speed
            feature[4] = (-s * vx + c * vy) / speed
            feature[5] = velocities[b, k, 2] / speed
            feature[6] = radii[b, k] / length
            feature[7] = safety_distances[b, k] / length
            feature[8] = 1.0
    return out
