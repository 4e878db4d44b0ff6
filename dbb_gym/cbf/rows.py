"""Control barrier function rows for the virtual points, Section IV-B (eqs. 19-30).

docs/design.md §7: the paper mixes frames (eq. 19 uses the velocity relative to the
rotating BB frame, eq. 22 needs the inertial relative velocity). Here every quantity is
inertial and expressed in the world frame; all are affine in u:

* ``P_l = c + R diag(d) s_l`` (z: ``c_z + d_z s_z``),
* ``P_l' = c' + R' diag(d) s_l + R diag(d') s_l`` with ``c_z' = -d_z'/2`` (the top face
  stays at the grippers' height, docs/design.md §1),
* ``P_l'' = M_l u + n_l`` with ``c''_xy = R [u4, u5]``, ``c_z'' = -d_z''/2``,
  ``[d'', theta''] = J u[:3]``, ``R'' = theta'' R S - theta'^2 R`` (S the planar cross
  matrix), ``n_l = -theta'^2 R D s + 2 theta' R S D' s``.

For an obstacle j with centre q_j, velocity q_j' and safety distance D_j, ``r = P_l - q_j``,
``r_perp' = r^T r' / |r|`` and the candidate CBF (eq. 24)
``h = 2 alpha (|r| - D_j) - r_perp'^2``. Its derivative is

``h' = 2 r_perp' (alpha - r^T r'' / |r| - T)``, ``T = (|r'|^2 - r_perp'^2) / |r|``,

which :func:`cbf_rows` returns as ``h' = lf + lg u``. ``form="exact"`` keeps the
tangential term T; ``form="paper"`` drops it as eq. (26) does (more conservative while
approaching, since then ``-2 r_perp' T >= 0``). The constraint of eq. (25) is
``h' >= -epsilon(h)``, i.e. ``-lg u <= lf + epsilon(h)``.

Not in the paper: lg vanishes with r_perp', so a box that is inside D at rest (or moving
tangentially) has rows no input can satisfy, and nothing pushes it out. The rows also
carry the relative-degree-2 form of the same distance, ``h_0 = |r| - D``:
``h_0'' = r^T r'' / |r| + T = accel_drift + accel_gain u``, from which
:class:`~dbb_gym.cbf.filter.CBFQPFilter` builds the optional *recovery* rows
``h_0'' >= -2 omega h_0' - omega^2 h_0`` (an exponential CBF, critically damped), whose
input gain is the point's radial acceleration and never vanishes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model.dbb import DBBModel, rotation_2d

CBF_FORMS = ("exact", "paper")
_S = np.array([[0.0, -1.0], [1.0, 0.0]])  # planar cross matrix: omega x p = omega S p


@dataclass(frozen=True)
class ClassK:
    """Extended class-K function epsilon of eq. (25).

    Attributes:
        kind: ``"linear"`` (``gain * h``; paper V-B/C: 0.5) or ``"cubic"``
            (``gain * h^3``; paper V-D: 5000).
        gain: positive gain.
    """

    kind: str = "linear"
    gain: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in ("linear", "cubic"):
            raise ValueError(f"class_k.kind must be 'linear' or 'cubic', got {self.kind!r}")
        check.positive("class_k.gain", self.gain)

    def __call__(self, h: NDArray[np.float64]) -> NDArray[np.float64]:
        """epsilon(h)."""
        return self.gain * h if self.kind == "linear" else self.gain * h**3


def virtual_point_positions(
    center: NDArray[np.float64], dims: NDArray[np.float64], yaw: float,
    points: NDArray[np.float64],
) -> NDArray[np.float64]:
    """World positions ``(L, 3)`` of the virtual points: ``P_l = c + R diag(d) s_l``."""
    s = np.asarray(points, dtype=np.float64)
    d = np.asarray(dims, dtype=np.float64)
    out = np.empty(s.shape)
    out[:, :2] = np.asarray(center)[:2] + (s[:, :2] * d[:2]) @ rotation_2d(float(yaw)).T
    out[:, 2] = center[2] + d[2] * s[:, 2]
    return out


@dataclass(frozen=True)
class CBFRows:
    """CBF values and derivatives for every (virtual point, obstacle) pair.

    ``h' = lf + lg u``; the safety constraint is ``-lg u <= lf + epsilon(h)``.

    Attributes:
        h: ``(R,)`` barrier values (eq. 24).
        lf: ``(R,)`` drift part of h'.
        lg: ``(R, 5)`` input part of h'.
        distance: ``(R,)`` |r| (m).
        speed: ``(R,)`` r_perp' = h_0' (m/s), negative while approaching.
        accel_drift: ``(R,)`` drift part of h_0'' (m/s^2).
        accel_gain: ``(R, 5)`` input part of h_0'' (the point's radial acceleration per u).
        point: ``(R,)`` virtual-point index l. obstacle: ``(R,)`` obstacle index j.
    """

    h: NDArray[np.float64]
    lf: NDArray[np.float64]
    lg: NDArray[np.float64]
    distance: NDArray[np.float64]
    speed: NDArray[np.float64]
    accel_drift: NDArray[np.float64]
    accel_gain: NDArray[np.float64]
    point: NDArray[np.intp]
    obstacle: NDArray[np.intp]


def cbf_rows(
    center: NDArray[np.float64],
    dims: NDArray[np.float64],
    yaw: float,
    center_rate: NDArray[np.float64],
    dims_rate: NDArray[np.float64],
    yaw_rate: float,
    points: NDArray[np.float64],
    model: DBBModel,
    obstacle_positions: NDArray[np.float64],
    obstacle_velocities: NDArray[np.float64],
    safety_distances: NDArray[np.float64],
    alpha: float,
    form: str = "exact",
) -> CBFRows:
    """CBF value h and ``h' = lf + lg u`` for every (point, obstacle) pair. Eqs. (19)-(26).

    Inertial quantities as in the module docstring, expressed in the BB axes (a rotation
    of the world frame, so distances and projections are unchanged): with ``Ds = diag(d) s``
    and ``S`` the planar cross matrix, ``R^T (P - c)_xy = Ds``,
    ``R^T P'_xy = R^T c' + theta' S Ds + diag(d') s`` and the acceleration's drift
    ``-theta'^2 Ds + 2 theta' S diag(d') s``; its input part is
    ``theta'' S Ds + diag(s) d''_xy + [u4, u5]`` and ``z'' = d_z'' (s_z - 1/2)``.

    Args:
        center: ``(3,)`` c (m). dims: ``(3,)`` d (m). yaw: theta (rad).
        center_rate: ``(3,)`` c' (m/s; x, y used). dims_rate: ``(3,)`` d' (m/s).
        yaw_rate: theta' (rad/s).
        points: ``(L, 3)`` normalised virtual points s_l in [-1/2, 1/2]^3.
        model: the DBB model (J).
        obstacle_positions: ``(K, 3)`` q_j (m). obstacle_velocities: ``(K, 3)`` (m/s).
        safety_distances: ``(K,)`` D_j (m).
        alpha: braking deceleration alpha_l (m/s^2).
        form: ``"exact"`` or ``"paper"`` (module docstring).
    """
    if form not in CBF_FORMS:
        raise ValueError(f"form must be one of {CBF_FORMS}, got {form!r}")
    s = np.asarray(points, dtype=np.float64)
    d, dd = np.asarray(dims, dtype=np.float64), np.asarray(dims_rate, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    w = float(yaw_rate)
    R = rotation_2d(float(yaw))
    q = np.asarray(obstacle_positions, dtype=np.float64).reshape(-1, 3)
    qd = np.asarray(obstacle_velocities, dtype=np.float64).reshape(-1, 3)
    D = np.asarray(safety_distances, dtype=np.float64).reshape(-1)
    L, K = s.shape[0], q.shape[0]
    # Points (L, 1) and obstacles (1, K) in BB axes (origin c), component by component.
    sx, sy, sz = s[:, 0:1], s[:, 1:2], s[:, 2:3]
    px, py, pz = sx * d[0], sy * d[1], sz * d[2]
    vc = R.T @ np.asarray(center_rate, dtype=np.float64)[:2]
    dpx, dpy = sx * dd[0], sy * dd[1]
    vx, vy, vz = vc[0] - w * py + dpx, vc[1] + w * px + dpy, dd[2] * (sz - 0.5)
    ax0, ay0 = -w * w * px - 2.0 * w * dpy, -w * w * py + 2.0 * w * dpx  # drift
    q_xy = (q[:, :2] - c[:2]) @ R
    qd_xy = qd[:, :2] @ R
    rx, ry, rz = px - q_xy[:, 0], py - q_xy[:, 1], pz - (q[:, 2] - c[2])
    rdx, rdy, rdz = vx - qd_xy[:, 0], vy - qd_xy[:, 1], vz - qd[:, 2]
    dist = np.maximum(np.sqrt(rx * rx + ry * ry + rz * rz), 1e-9)  # (L, K)
    ux, uy, uz = rx / dist, ry / dist, rz / dist
    v_perp = ux * rdx + uy * rdy + uz * rdz
    h = 2.0 * alpha * (dist - D) - v_perp**2
    # Radial input gain: coefficients of [d_x'', d_y'', d_z'', theta''] (times J) and [u4, u5].
    coef = np.empty((L, K, 4))
    coef[..., 0] = ux * sx
    coef[..., 1] = uy * sy
    coef[..., 2] = uz * (sz - 0.5)
    coef[..., 3] = uy * px - ux * py  # unit . (S Ds)
    lg = np.empty((L, K, 5))
    lg[..., :3] = coef @ model.interaction_matrix
    lg[..., 3], lg[..., 4] = ux, uy
    radial_drift = ux * ax0 + uy * ay0
    tangential = (rdx * rdx + rdy * rdy + rdz * rdz - v_perp**2) / dist
    accel_drift = radial_drift + tangential  # h_0'' = accel_drift + lg_radial u
    if form == "exact":
        lf = 2.0 * v_perp * (alpha - radial_drift - tangential)
    else:
        lf = 2.0 * v_perp * (alpha - radial_drift)
    accel_gain = lg.reshape(-1, 5).copy()
    lg *= -2.0 * v_perp[..., None]
    point, obstacle = np.divmod(np.arange(L * K), K)
    return CBFRows(h.ravel(), lf.ravel(), lg.reshape(-1, 5), dist.ravel(), v_perp.ravel(),
                   accel_drift.ravel(), accel_gain, point, obstacle)
