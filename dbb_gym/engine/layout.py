"""Where each quantity sits in an observation: how it is written and how it is read back.

:class:`ObservationLayout` is the one definition of the flat observation (the table in
:class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`'s docstring) and of the
PettingZoo agent observation: it writes them from a
:class:`~dbb_gym.engine.snapshot.StepSnapshot` (:meth:`~ObservationLayout.flat`,
:meth:`~ObservationLayout.parts`, :meth:`~ObservationLayout.agents`), the spaces take their
sizes from it, and the policies read their inputs through :meth:`~ObservationLayout.box`
and :meth:`~ObservationLayout.grippers`, so a change of layout changes all of them
together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym.model import kernels as compiled

if TYPE_CHECKING:
    from dbb_gym.engine.snapshot import StepSnapshot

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
        agent_sensing: an agent observation's obstacles, those in its own gripper's range
            (``"own"``) or in any gripper's (``"shared"``;
            :attr:`~dbb_gym.engine.config.TaskConfig.agent_sensing`).
    """

    num_grippers: int
    num_obstacles: int
    length: float
    speed: float
    yaw_rate_scale: float
    sensing_range: float
    correction_dim: int = 0
    agent_sensing: str = "own"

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

    # ---------------------------------------------------------------- writing
    def write_box(self, snap: StepSnapshot, elapsed: NDArray[np.float64],
                  out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The box part ``(B, 19)`` (:data:`BOX_FIELDS`); ``elapsed``: the time feature."""
        st, L, V, W = snap.core.state, self.length, self.speed, self.yaw_rate_scale
        R = snap.rotation
        e_c, e_d, e_theta = snap.errors
        f = BOX_FIELDS
        box = np.empty((len(st.yaw), BOX_FEATURES)) if out is None else out
        box[:, f["center_error"]] = np.einsum("bji,bj->bi", R, e_c) / L  # R^T e_c
        box[:, f["dims_error"]] = e_d / L
        sin_cos = f["yaw_error"].start
        box[:, sin_cos], box[:, sin_cos + 1] = np.sin(e_theta), np.cos(e_theta)
        box[:, f["dims"]] = st.dims / L
        sin_cos = f["yaw"].start
        box[:, sin_cos], box[:, sin_cos + 1] = np.sin(st.yaw), np.cos(st.yaw)
        box[:, f["center_rate"]] = np.einsum("bji,bj->bi", R, st.center_rate[:, :2]) / V
        box[:, f["dims_rate"]] = st.dims_rate / V
        box[:, f["yaw_rate"].start] = st.yaw_rate / W
        box[:, f["time"].start] = elapsed
        return box

    def gripper_features(self, snap: StepSnapshot) -> NDArray[np.float64]:
        """``(B, N, 4)``: each gripper's position rel. to c / L, velocity / V, BB axes."""
        core = snap.core
        R = snap.rotation
        p_bb = np.einsum("bji,bnj->bni", R,
                         core.grippers_measured - core.state.center[:, None, :2])
        v_bb = np.einsum("bji,bnj->bni", R, core.sim.gripper_velocities)
        return np.concatenate([p_bb / self.length, v_bb / self.speed], axis=2)

    def slot_features(self, snap: StepSnapshot) -> NDArray[np.float64]:
        """The 9 features (:data:`OBSTACLE_FIELDS`) of every obstacle slot, ``(B, K_slots, 9)``."""
        core, L, V, rng = snap.core, self.length, self.speed, self.sensing_range
        st = core.state
        pos, vel = snap.obstacles
        R = snap.rotation
        rel = pos - st.center[:, None, :]
        rel_v = vel - np.concatenate([st.center_rate[:, None, :2],
                                      np.zeros((len(st.yaw), 1, 1))], axis=2)
        return np.concatenate([
            np.einsum("bji,bkj->bki", R, rel[..., :2]) / rng, rel[..., 2:] / rng,
            np.einsum("bji,bkj->bki", R, rel_v[..., :2]) / V, rel_v[..., 2:] / V,
            core.radii[..., None] / L, core.safety_distances[..., None] / L,
            np.ones_like(core.radii)[..., None],
        ], axis=2)

    def nearest(self, feats: NDArray[np.float64], distance: NDArray[np.float64]
                ) -> NDArray[np.float64]:
        """The K slots of smallest ``distance`` (inf: not seen) along the slot axis (-2).

        Fewer than K seen: the rest are zeros (an empty slot).
        """
        k, slots = self.num_obstacles, feats.shape[-2]
        if not np.isfinite(distance).any():  # nothing seen
            return np.zeros((*feats.shape[:-2], k, feats.shape[-1]))
        if slots < k:  # fewer slots than observed obstacles: pad
            pad = [(0, 0)] * distance.ndim
            pad[-1] = (0, k - slots)
            distance = np.pad(distance, pad, constant_values=np.inf)
            feats = np.pad(feats, [*pad, (0, 0)])
        order = np.argsort(distance, axis=-1)[..., :k]
        chosen = np.take_along_axis(feats, order[..., None], axis=-2)
        chosen[~np.isfinite(np.take_along_axis(distance, order, axis=-1))] = 0.0
        return chosen

    def sensed_obstacles(self, snap: StepSnapshot) -> NDArray[np.float64]:
        """The K sensed obstacles nearest the box centre, ``(B, K, 9)``."""
        core = snap.core
        pos, vel = snap.obstacles
        st = core.state
        if compiled.ENABLED:
            return compiled.nearest_obstacles(
                np.ascontiguousarray(pos), np.ascontiguousarray(vel), st.center,
                st.center_rate, st.yaw, snap.sensed, core.radii, core.safety_distances,
                self.num_obstacles, self.sensing_range, self.speed, self.length)
        distance = np.where(snap.sensed, np.linalg.norm(pos - st.center[:, None, :], axis=2),
                            np.inf)
        return self.nearest(self.slot_features(snap), distance)

    def agent_obstacles(self, snap: StepSnapshot) -> NDArray[np.float64]:
        """``(B, N, K, 9)``: each agent's K obstacle slots (:attr:`agent_sensing`).

        The K obstacles nearest the box centre among those within the agent's own range,
        ``|q_j - p_i| - rho_j <= R``; with ``agent_sensing="shared"`` within any
        gripper's, the flat observation's slots.
        """
        b, n = len(snap.core.state.yaw), self.num_grippers
        if self.agent_sensing == "shared":
            return np.broadcast_to(self.sensed_obstacles(snap)[:, None],
                                   (b, n, self.num_obstacles, OBSTACLE_FEATURES))
        core = snap.core
        pos, vel = snap.obstacles
        own = snap.sensed_by_gripper
        st = core.state
        if compiled.ENABLED:  # the flat observation's kernel on B N (box, agent) rows
            rows = lambda x: np.ascontiguousarray(np.repeat(x, n, axis=0))  # noqa: E731
            seen = compiled.nearest_obstacles(
                rows(pos), rows(vel), rows(st.center), rows(st.center_rate), rows(st.yaw),
                np.ascontiguousarray(own.reshape(b * n, -1)), rows(core.radii),
                rows(core.safety_distances), self.num_obstacles, self.sensing_range,
                self.speed, self.length)
            return seen.reshape(b, n, self.num_obstacles, OBSTACLE_FEATURES)
        feats = self.slot_features(snap)  # (B, K_slots, 9)
        distance = np.where(own, np.linalg.norm(pos - st.center[:, None, :],
                                                axis=2)[:, None, :], np.inf)
        return self.nearest(np.broadcast_to(feats[:, None], (b, n, *feats.shape[1:])),
                            distance)

    def parts(self, snap: StepSnapshot, elapsed: NDArray[np.float64],
              correction: NDArray[np.float64]) -> dict[str, NDArray[np.float32]]:
        """The flat observation's parts, float32, unclipped (the env docstring's table).

        ``correction``: the shield's last change of the action ``(B, action_dim)``.
        """
        b = len(elapsed)
        parts = {"box": self.write_box(snap, elapsed).astype(np.float32),
                 "grippers": self.gripper_features(snap).reshape(b, -1).astype(np.float32),
                 "obstacles": self.sensed_obstacles(snap).reshape(b, -1).astype(np.float32)}
        if self.correction_dim:
            parts["correction"] = correction.astype(np.float32)
        return parts

    def flat(self, snap: StepSnapshot, elapsed: NDArray[np.float64],
             correction: NDArray[np.float64]) -> NDArray[np.float32]:
        """The flat observation ``(B, size)``, clipped to [-OBS_LIMIT, OBS_LIMIT]."""
        # Written in float64 and rounded once: clipping to OBS_LIMIT (a float32 number)
        # commutes with the rounding, so this equals the float32 parts concatenated.
        b = len(elapsed)
        out = np.empty((b, self.size))
        self.write_box(snap, elapsed, out[:, self.box_part])
        out[:, self.grippers_part] = self.gripper_features(snap).reshape(b, -1)
        out[:, self.obstacles] = self.sensed_obstacles(snap).reshape(b, -1)
        out[:, self.correction] = correction[:, :self.correction_dim]
        if not np.isfinite(out).all():
            np.nan_to_num(out, copy=False)
        return np.clip(out, -OBS_LIMIT, OBS_LIMIT, out=out).astype(np.float32)

    def agents(self, snap: StepSnapshot, elapsed: NDArray[np.float64],
               correction: NDArray[np.float64], agent_id: bool = False
               ) -> NDArray[np.float32]:
        """PettingZoo agent observations ``(B, N, agent_size)`` (:meth:`agent_size`).

        Each agent sees the box part, its own gripper and the K nearest obstacles within
        its own sensing range (``|q_j - p_i| - rho_j <= R``; within any gripper's with
        ``agent_sensing="shared"``), then its own 2 components of
        ``correction`` (``(B, 2N)``, the joint gripper action's) and, with ``agent_id``, the
        one-hot of its index.
        """
        b, n, k = len(elapsed), self.num_grippers, self.num_obstacles
        seen = self.agent_obstacles(snap)
        pieces: list[NDArray[Any]] = [
            np.broadcast_to(self.write_box(snap, elapsed).astype(np.float32)[:, None, :],
                            (b, n, BOX_FEATURES)),
            self.gripper_features(snap).astype(np.float32),
            seen.reshape(b, n, k * OBSTACLE_FEATURES)]
        if self.correction_dim:
            if correction.shape[1] != 2 * n:
                raise ValueError("agent observations with observe_correction need "
                                 "action_mode='grippers'")
            pieces.append(correction.reshape(b, n, 2).astype(np.float32))
        if agent_id:
            pieces.append(np.broadcast_to(np.eye(n, dtype=np.float32), (b, n, n)))
        out = np.concatenate(pieces, axis=2)
        return np.clip(np.nan_to_num(out), -OBS_LIMIT, OBS_LIMIT).astype(np.float32)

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
