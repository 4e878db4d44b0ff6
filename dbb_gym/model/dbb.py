"""Deformable bounding box (DBB) model, Section III-A of the paper.

The model maps the deformation inputs ``[G_x'', G_y'', phi'']`` to the accelerations of
the box's dimensions and yaw through a constant interaction matrix J (eq. 4), and the
control vector ``u = [G_x'', G_y'', phi'', c_tx''^BB, c_ty''^BB]`` (eq. 18) to the
grippers' accelerations (eqs. 9-11).

Frames (docs/design.md §1): world z up; R = R_z(theta) (eq. 11) maps BB coordinates to
the world; a point in BB coordinates is ``p_BB = R^T (p - c)``. Only the planar (x, y)
part of eq. 9 is used: grippers move on a plane at fixed height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model import kernels as compiled

# Proposition 1 is checked where grasp layouts are defined (sim/); re-exported here.
from dbb_gym.sim.sheet import check_proposition_1  # noqa: F401

#: Columns of J that must be zero: deformations do not depend on phi'' (Section III-A).
FREE_PARAMETERS = 9


def rotation_2d(theta: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """Planar block of R (eq. 11), shape ``(..., 2, 2)``."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.empty((*np.shape(c), 2, 2))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


def wrap_angle(angle: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=np.float64), 2.0 * np.pi)


def cross_z(omega: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    """``[0, 0, omega] x [p_x, p_y, 0]`` in the plane: ``omega * [-p_y, p_x]``."""
    out = np.empty(np.broadcast_shapes(np.shape(omega) + (2,), p.shape))
    out[..., 0] = omega * -p[..., 1]
    out[..., 1] = omega * p[..., 0]
    return out


@dataclass(frozen=True)
class DBBModel:
    """Identified DBB model: the interaction matrix J of eq. (4).

    Attributes:
        interaction_matrix: ``(4, 3)`` J mapping ``[G_x'', G_y'', phi'']`` to
            ``[d_x'', d_y'', d_z'', theta'']``; ``k13 = k23 = k33 = 0``.
    """

    interaction_matrix: NDArray[np.float64]

    def __post_init__(self) -> None:
        J = check.finite_array("interaction_matrix", self.interaction_matrix, (4, 3))
        if np.any(J[:3, 2] != 0.0):
            raise ValueError(
                "interaction_matrix: k13, k23, k33 must be 0 (deformations do not depend "
                f"on phi'', Section III-A), got {J[:3, 2].tolist()}"
            )
        J = J.copy()
        J.flags.writeable = False
        object.__setattr__(self, "interaction_matrix", J)

    @property
    def J(self) -> NDArray[np.float64]:  # noqa: N802 - the paper's symbol
        """Alias of :attr:`interaction_matrix`."""
        return self.interaction_matrix

    @property
    def extended_matrix(self) -> NDArray[np.float64]:
        """J_ext of eq. (28), ``(6, 5)``: maps u to ``[d'', theta'', c_tx''^BB, c_ty''^BB]``."""
        J_ext = np.zeros((6, 5))
        J_ext[:4, :3] = self.interaction_matrix
        J_ext[4:, 3:] = np.eye(2)
        return J_ext

    def predict(self, inputs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. (4): ``[d_x'', d_y'', d_z'', theta'']`` ``(..., 4)`` for inputs ``(..., 3)``."""
        return np.asarray(inputs, dtype=np.float64) @ self.interaction_matrix.T

    def to_list(self) -> list[list[float]]:
        """J as a nested list (the ``"J"`` entry of the identification JSON)."""
        return self.interaction_matrix.tolist()


_NO_PROJECTOR = np.zeros((0, 0, 0))  # the kernels' formation projector, unused at gain 0


def _contiguous(*arrays: NDArray[np.float64] | float) -> list[NDArray[np.float64]]:
    """The arguments as C-contiguous float64 arrays (what the kernels take)."""
    return [np.ascontiguousarray(a, dtype=np.float64) for a in arrays]


def _grippers_in_box(
    gripper_positions: NDArray[np.float64], gripper_velocities: NDArray[np.float64],
    center: NDArray[np.float64], center_velocity: NDArray[np.float64],
    yaw: NDArray[np.float64], yaw_rate: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
           NDArray[np.float64]]:
    """R ``(B, 2, 2)``, p_i^BB (eq. 10) and p_i'^BB ``(B, N, 2)``, theta' ``(B,)`` of eq. (9).

    p_i'^BB is the gripper's velocity relative to the rotating BB frame,
    ``R^T (p_i' - c') - theta' x p_i^BB``.
    """
    p = np.asarray(gripper_positions, dtype=np.float64)
    pd = np.asarray(gripper_velocities, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)[..., :2]
    cd = np.asarray(center_velocity, dtype=np.float64)[..., :2]
    w = np.asarray(yaw_rate, dtype=np.float64)
    R = rotation_2d(np.asarray(yaw, dtype=np.float64))
    p_bb = np.einsum("bji,bnj->bni", R, p - c[:, None])  # R^T (p - c)
    pd_bb = np.einsum("bji,bnj->bni", R, pd - cd[:, None]) - cross_z(w[:, None], p_bb)
    return R, p_bb, pd_bb, w


def gripper_accelerations(
    gripper_positions: NDArray[np.float64],
    gripper_velocities: NDArray[np.float64],
    center: NDArray[np.float64],
    center_velocity: NDArray[np.float64],
    yaw: NDArray[np.float64],
    yaw_rate: NDArray[np.float64],
    u: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Planar gripper accelerations from the control vector u. Eqs. (9)-(11) of the paper.

    ``p_i'' = R (c_t''^BB + phi'' x p_i^BB + phi' x (phi' x p_i^BB) + 2 phi' x p_i'^BB
    + G'' o sgn(p_i^BB) / 2)`` with ``p_i^BB = R^T (p_i - c)`` (eq. 10) and ``p_i'^BB``
    the gripper's velocity relative to the rotating BB frame,
    ``R^T (p_i' - c') - phi' x p_i^BB``; ``phi' = theta'`` (docs/design.md §4).

    Args:
        gripper_positions: ``(B, N, 2)`` planar positions p_i (m).
        gripper_velocities: ``(B, N, 2)`` planar velocities (m/s).
        center: ``(B, 2)`` planar BB centroid c (m) (a ``(B, 3)`` array is accepted;
            z is ignored).
        center_velocity: ``(B, 2)`` or ``(B, 3)`` centroid velocity (m/s).
        yaw: ``(B,)`` BB yaw theta (rad).
        yaw_rate: ``(B,)`` BB yaw rate (rad/s).
        u: ``(B, 5)`` control vector of eq. (18) (m/s^2, rad/s^2).

    Returns:
        ``(B, N, 2)`` gripper accelerations in the world frame (m/s^2).
    """
    if compiled.ENABLED:
        p, pd, c, cd, th, w, uu = _contiguous(gripper_positions, gripper_velocities, center,
                                              center_velocity, yaw, yaw_rate, u)
        return compiled.gripper_accelerations(p, pd, c, cd, th, w, uu, _NO_PROJECTOR, 0.0)
    R, p_bb, pd_bb, w = _grippers_in_box(gripper_positions, gripper_velocities, center,
                                         center_velocity, yaw, yaw_rate)
    u = np.asarray(u, dtype=np.float64)
    a_bb = (
        u[:, None, 3:5]
        + cross_z(u[:, None, 2], p_bb)
        - (w * w)[:, None, None] * p_bb
        + 2.0 * cross_z(w[:, None], pd_bb)
        + 0.5 * u[:, None, 0:2] * np.sign(p_bb)
    )
    return np.einsum("bij,bnj->bni", R, a_bb)


def gripper_map(
    gripper_positions: NDArray[np.float64],
    gripper_velocities: NDArray[np.float64],
    center: NDArray[np.float64],
    center_velocity: NDArray[np.float64],
    yaw: NDArray[np.float64],
    yaw_rate: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Eq. (9) as the affine map it is: gripper accelerations ``= G u + f``.

    Columns of G in BB axes: ``G_x''`` and ``G_y''`` move gripper i by ``sgn(p_i^BB) / 2``
    along their axis, ``phi''`` by ``z x p_i^BB``, ``c_t''^BB`` by the unit axes; f holds
    the centripetal and Coriolis terms. Arguments as :func:`gripper_accelerations`.

    Returns:
        ``G (B, 2N, 5)`` and ``f (B, 2N)`` in the world frame, rows ordered x0, y0, x1, ...
    """
    if compiled.ENABLED:
        p, pd, c, cd, th, w = _contiguous(gripper_positions, gripper_velocities, center,
                                          center_velocity, yaw, yaw_rate)
        return compiled.gripper_map(p, pd, c, cd, th, w, _NO_PROJECTOR, 0.0)
    R, p_bb, pd_bb, w = _grippers_in_box(gripper_positions, gripper_velocities, center,
                                         center_velocity, yaw, yaw_rate)
    b, n = p_bb.shape[:2]
    G_bb = np.zeros((b, n, 2, 5))
    G_bb[:, :, 0, 0] = 0.5 * np.sign(p_bb[..., 0])
    G_bb[:, :, 1, 1] = 0.5 * np.sign(p_bb[..., 1])
    G_bb[:, :, :, 2] = cross_z(np.ones((b, n)), p_bb)
    G_bb[:, :, 0, 3] = G_bb[:, :, 1, 4] = 1.0
    f_bb = -(w * w)[:, None, None] * p_bb + 2.0 * cross_z(w[:, None], pd_bb)
    G = np.einsum("bij,bnjk->bnik", R, G_bb).reshape(b, 2 * n, 5)
    f = np.einsum("bij,bnj->bni", R, f_bb).reshape(b, 2 * n)
    return G, f
