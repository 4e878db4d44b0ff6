"""Where each quantity sits in an observation, and how to read it back.

:class:`ObservationLayout` is the one definition of the flat observation (the table in
:class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`'s docstring) and of the
PettingZoo agent observation: the engine writes observations through it, the spaces take
their sizes from it, and the policies read their inputs through :meth:`box` and
:meth:`grippers`, so a change of layout changes all of them together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: Named slices of the box part (indices 0-18), in order; scaling in the env docstring.
BOX_FIELDS: dict[str, slice] = {
    "center_error": slice(0, 2),  # e_c in BB axes / L
    "dims_error": slice(2, 5),  # e_d / L
    "yaw_error": slice(5, 7),  # sin, cos e_theta
    "dims": slice(7, 10),  # d / L
    "yaw": slice(10, 12),  # sin, cos theta
    "center_rate": slice(12, 14),  # c' in BB axes / V
    "dims_rate": slice(14, 17),  # d' / V
    "yaw_rate": slice(17, 18),  # theta' / W
    "time": slice(18, 19),  # elapsed fraction of the episode
}
BOX_FEATURES = 19
GRIPPER_FEATURES = 4  # position rel. to c (BB axes) / L, velocity (BB axes) / V
#: Named slices of one obstacle slot.
OBSTACLE_FIELDS: dict[str, slice] = {
    "position": slice(0, 3),  # q - c (x, y in BB axes; z) / R
    "velocity": slice(3, 6),  # q' - c' (BB axes; z) / V
    "radius": slice(6, 7),  # / L
    "safety_distance": slice(7, 8),  # / L
    "valid": slice(8, 9),  # 1; an empty slot is all 0
}
OBSTACLE_FEATURES = 9
#: Every observation entry is clipped to [-OBS_LIMIT, OBS_LIMIT].
OBS_LIMIT = 100.0


@dataclass(frozen=True)
class BoxReading:
    """The box part of observations in physical units, each with a leading batch axis."""

    center_error: NDArray[np.float64]  # (M, 2) e_c in BB axes (m)
    dims_error: NDArray[np.float64]  # (M, 3) e_d (m)
    yaw_error: NDArray[np.float64]  # (M,) e_theta (rad)
    yaw: NDArray[np.float64]  # (M,) theta (rad)
    center_rate: NDArray[np.float64]  # (M, 2) c' in BB axes (m/s)
    dims_rate: NDArray[np.float64]  # (M, 3) d' (m/s)
    yaw_rate: NDArray[np.float64]  # (M,) theta' (rad/s)


@dataclass(frozen=True)
class ObservationLayout:
    """The flat observation of N grippers and K obstacle slots, with its scales.

    Attributes:
        num_grippers: N.
        num_obstacles: K.
        length: L, the sheet's longer side (m).
        speed: V, the speed limit c'^max (m/s).
        yaw_rate_scale: W, theta'^max (rad/s).
        sensing_range: R (m).
        correction_dim: length of the shield's last correction at the end of the flat
            observation (the action's length with ``observe_correction``, else 0); an
            agent observation holds its own gripper's 2 components of it.
    """

    num_grippers: int
    num_obstacles: int
    length: float
    speed: float
    yaw_rate_scale: float
    sensing_range: float
    correction_dim: int = 0

    @property
    def size(self) -> int:
        """Length of the flat observation, ``19 + 4N + 9K`` (+ the correction's length)."""
        return self.correction.stop

    @property
    def box_part(self) -> slice:
        """The box state and target errors (shared by every agent)."""
        return slice(0, BOX_FEATURES)

    @property
    def grippers_part(self) -> slice:
        """The N grippers' positions and velocities."""
        return slice(BOX_FEATURES, BOX_FEATURES + GRIPPER_FEATURES * self.num_grippers)

    @property
    def obstacles(self) -> slice:
        """The K obstacle slots."""
        start = self.grippers_part.stop
        return slice(start, start + OBSTACLE_FEATURES * self.num_obstacles)

    @property
    def correction(self) -> slice:
        """The shield's last correction (empty unless ``observe_correction``)."""
        start = self.obstacles.stop
        return slice(start, start + self.correction_dim)

    def obstacle_slot(self, k: int, field: str | None = None) -> slice:
        """Slot k (0 = nearest sensed), or one of its :data:`OBSTACLE_FIELDS`."""
        start = self.obstacles.start + OBSTACLE_FEATURES * k
        if field is None:
            return slice(start, start + OBSTACLE_FEATURES)
        part = OBSTACLE_FIELDS[field]
        return slice(start + part.start, start + part.stop)

    def agent_size(self, agent_id: bool = False) -> int:
        """Length of a PettingZoo agent observation.

        Box, own gripper, K slots, then (with ``observe_correction``) the agent's own 2
        components of the correction and (with ``agent_id``) its one-hot.
        """
        size = BOX_FEATURES + GRIPPER_FEATURES + OBSTACLE_FEATURES * self.num_obstacles
        size += 2 if self.correction_dim else 0
        return size + (self.num_grippers if agent_id else 0)

    # ---------------------------------------------------------------- reading back
    def box(self, obs: NDArray[np.floating]) -> BoxReading:
        """The box part of observations ``(M, >= 19)`` (flat or agent) in physical units."""
        o = np.asarray(obs, dtype=np.float64)
        L, V, W = self.length, self.speed, self.yaw_rate_scale
        f = BOX_FIELDS
        angle = lambda part: np.arctan2(o[:, part.start], o[:, part.start + 1])  # noqa: E731
        return BoxReading(
            center_error=o[:, f["center_error"]] * L, dims_error=o[:, f["dims_error"]] * L,
            yaw_error=angle(f["yaw_error"]), yaw=angle(f["yaw"]),
            center_rate=o[:, f["center_rate"]] * V, dims_rate=o[:, f["dims_rate"]] * V,
            yaw_rate=o[:, f["yaw_rate"].start] * W,
        )

    def grippers(self, obs: NDArray[np.floating], agent: bool = False
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Gripper positions rel. to c and velocities, BB axes, ``(M, n, 2)`` each (m, m/s).

        ``agent=True`` reads the agent observation's own gripper (n = 1), else all N.
        """
        o = np.asarray(obs, dtype=np.float64)
        n = 1 if agent else self.num_grippers
        part = o[:, BOX_FEATURES:BOX_FEATURES + GRIPPER_FEATURES * n].reshape(-1, n, 4)
        return part[..., 0:2] * self.length, part[..., 2:4] * self.speed
