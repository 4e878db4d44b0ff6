"""Spherical obstacles, static or moving, and the sensing range (docs/design.md §2).

Obstacles are not physical contacts: a collision is a mesh node inside a sphere. The
clearance metric is the paper's (Fig. 4): ``min over nodes and obstacles of
||node - q_j|| - rho_j``; negative means collision.

Motion: an obstacle either moves at constant ``velocity`` (zero = static), or follows a
polyline of ``waypoints`` at constant ``speed``, back and forth (ping-pong) when ``loop``
is false, cyclically (returning to the first waypoint) when it is true.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check


@dataclass(frozen=True)
class Obstacle:
    """One spherical obstacle.

    Attributes:
        position: ``(3,)`` centre q_j at t = 0 (m).
        radius: physical radius rho_j (m), > 0.
        safety_distance: D_j, the minimum distance kept between the BB's virtual points
            and q_j (m); must exceed ``radius``.
        velocity: ``(3,)`` constant velocity (m/s); ignored when waypoints are given.
        waypoints: ``(W, 3)`` polyline followed at ``speed`` (starts at the first one).
        speed: speed along the waypoints (m/s).
        loop: cycle through the waypoints instead of going back and forth.
    """

    position: tuple[float, float, float]
    radius: float
    safety_distance: float
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    waypoints: tuple[tuple[float, float, float], ...] = field(default=())
    speed: float = 0.0
    loop: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", tuple(
            check.finite_array("position", self.position, (3,)).tolist()))
        object.__setattr__(self, "velocity", tuple(
            check.finite_array("velocity", self.velocity, (3,)).tolist()))
        check.positive("radius", self.radius)
        check.positive("safety_distance", self.safety_distance)
        if self.safety_distance <= self.radius:
            raise ValueError(
                f"safety_distance must exceed radius = {self.radius}, got {self.safety_distance}")
        if self.waypoints:
            wp = check.finite_array("waypoints", self.waypoints, (None, 3))
            if wp.shape[0] < 2:
                raise ValueError("waypoints needs at least 2 points")
            object.__setattr__(self, "waypoints", tuple(map(tuple, wp.tolist())))
            object.__setattr__(self, "position", tuple(wp[0].tolist()))
            check.positive("speed", self.speed)

    @property
    def is_static(self) -> bool:
        """True if the obstacle never moves."""
        return not self.waypoints and not any(self.velocity)

    def state_at(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centre and velocity at times ``t`` ``(B,)``: two ``(B, 3)`` arrays."""
        t = np.asarray(t, dtype=np.float64)
        if not self.waypoints:
            v = np.broadcast_to(np.asarray(self.velocity), t.shape + (3,))
            return np.asarray(self.position) + t[..., None] * v, v.copy()
        wp = np.asarray(self.waypoints)
        if self.loop:
            wp = np.vstack([wp, wp[:1]])
        seg = np.diff(wp, axis=0)
        length = np.linalg.norm(seg, axis=1)
        cum = np.r_[0.0, np.cumsum(length)]
        total = cum[-1]
        s = self.speed * t
        direction = np.ones_like(s)
        if self.loop:
            s = np.mod(s, total)
        else:
            s = np.mod(s, 2.0 * total)
            direction = np.where(s > total, -1.0, 1.0)
            s = np.where(s > total, 2.0 * total - s, s)
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(length) - 1)
        frac = (s - cum[k]) / np.maximum(length[k], 1e-12)
        pos = wp[k] + frac[..., None] * seg[k]
        vel = (direction * self.speed / np.maximum(length[k], 1e-12))[..., None] * seg[k]
        return pos, vel


@dataclass(frozen=True)
class ObstacleField:
    """A set of obstacles shared by every environment of a batch, and a sensing range.

    Attributes:
        obstacles: the obstacles (may be empty).
        sensing_range: R (m): an obstacle is known to the controller while its surface
            is within R of any gripper.
    """

    obstacles: tuple[Obstacle, ...] = ()
    sensing_range: float = 4.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        check.positive("sensing_range", self.sensing_range)

    def __len__(self) -> int:
        return len(self.obstacles)

    @property
    def radii(self) -> NDArray[np.float64]:
        """``(K,)`` radii rho_j (m)."""
        return np.array([o.radius for o in self.obstacles], dtype=np.float64)

    @property
    def safety_distances(self) -> NDArray[np.float64]:
        """``(K,)`` safety distances D_j (m)."""
        return np.array([o.safety_distance for o in self.obstacles], dtype=np.float64)

    def states(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centres and velocities at times ``t`` ``(B,)``: two ``(B, K, 3)`` arrays."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if not self.obstacles:
            return np.zeros(t.shape + (0, 3)), np.zeros(t.shape + (0, 3))
        pv = [o.state_at(t) for o in self.obstacles]
        return np.stack([p for p, _ in pv], axis=-2), np.stack([v for _, v in pv], axis=-2)

    def sensed(
        self, centers: NDArray[np.float64], gripper_positions: NDArray[np.float64],
        gripper_height: float,
    ) -> NDArray[np.bool_]:
        """``(B, K)`` mask of obstacles within the sensing range of any gripper.

        Args:
            centers: ``(B, K, 3)`` obstacle centres (m).
            gripper_positions: ``(B, N, 2)`` planar gripper positions (m).
            gripper_height: the grippers' z (m).
        """
        if centers.shape[-2] == 0:
            return np.zeros(centers.shape[:-1], dtype=bool)
        g = np.concatenate(
            [gripper_positions, np.full(gripper_positions.shape[:-1] + (1,), gripper_height)], -1)
        dist = np.linalg.norm(centers[:, :, None, :] - g[:, None, :, :], axis=-1)  # (B, K, N)
        return dist.min(axis=-1) - self.radii <= self.sensing_range


def clearance(
    nodes: NDArray[np.float64], centers: NDArray[np.float64], radii: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Minimum over nodes and obstacles of ``||node - q_j|| - rho_j`` (m), shape ``(B,)``.

    ``+inf`` where there is no obstacle. Negative means a node is inside an obstacle.

    Args:
        nodes: ``(B, n, 3)`` mesh nodes.
        centers: ``(B, K, 3)`` obstacle centres.
        radii: ``(K,)`` or ``(B, K)`` obstacle radii.
    """
    if centers.shape[-2] == 0:
        return np.full(nodes.shape[0], np.inf)
    radii = np.asarray(radii)
    diff = nodes[:, :, None, :] - centers[:, None, :, :]
    dist = np.sqrt(np.einsum("bnkd,bnkd->bnk", diff, diff))
    dist -= radii[:, None, :] if radii.ndim == 2 else radii
    return dist.min(axis=(1, 2))


#: Position of the placeholder in unused obstacle slots: far away, never sensed.
FAR_AWAY = 1e6


class ObstacleBatch:
    """Per-environment obstacle sets in fixed-size slots, for batched environments.

    Each of the B environments holds up to ``max_obstacles`` obstacles; unused slots hold
    a placeholder far away (``FAR_AWAY``) that is never sensed and never the nearest.
    Constant-velocity obstacles are evaluated with array arithmetic; waypoint obstacles
    are grouped by identity so that an obstacle shared by many environments (a preset) is
    evaluated once per step for all of them.

    Args:
        num_envs: B.
        max_obstacles: K, slots per environment.
        sensing_range: R (m).
    """

    def __init__(self, num_envs: int, max_obstacles: int, sensing_range: float) -> None:
        self.num_envs = check.integer_at_least("num_envs", num_envs, 1)
        self.max_obstacles = check.integer_at_least("max_obstacles", max_obstacles, 0)
        self.sensing_range = check.positive("sensing_range", sensing_range)
        b, k = num_envs, max_obstacles
        self.start = np.full((b, k, 3), FAR_AWAY)
        self.velocity = np.zeros((b, k, 3))
        self.radii = np.full((b, k), 1e-3)
        self.safety_distances = np.full((b, k), 2e-3)
        self.valid = np.zeros((b, k), dtype=bool)
        self._patrols: dict[Obstacle, list[tuple[int, int]]] = {}

    def assign(self, env: int, obstacles: tuple[Obstacle, ...]) -> None:
        """Put ``obstacles`` in environment ``env``'s slots (the rest become placeholders)."""
        if len(obstacles) > self.max_obstacles:
            raise ValueError(f"obstacles: environment {env} has {len(obstacles)}, at most "
                             f"{self.max_obstacles} fit (max_obstacles)")
        for slots in self._patrols.values():
            slots[:] = [s for s in slots if s[0] != env]
        self.start[env], self.velocity[env] = FAR_AWAY, 0.0
        self.radii[env], self.safety_distances[env], self.valid[env] = 1e-3, 2e-3, False
        for j, obstacle in enumerate(obstacles):
            self.start[env, j] = obstacle.position
            self.velocity[env, j] = 0.0 if obstacle.waypoints else obstacle.velocity
            self.radii[env, j] = obstacle.radius
            self.safety_distances[env, j] = obstacle.safety_distance
            self.valid[env, j] = True
            if obstacle.waypoints:
                self._patrols.setdefault(obstacle, []).append((env, j))

    def states(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centres and velocities ``(B, K, 3)`` at the environments' times ``t`` ``(B,)``."""
        pos = self.start + self.velocity * np.asarray(t)[:, None, None]
        vel = self.velocity.copy()
        for obstacle, slots in self._patrols.items():
            if not slots:
                continue
            envs, js = np.array(slots).T
            p, v = obstacle.state_at(np.asarray(t)[envs])
            pos[envs, js], vel[envs, js] = p, v
        return pos, vel

    def sensed(
        self, centers: NDArray[np.float64], gripper_positions: NDArray[np.float64],
        gripper_height: float,
    ) -> NDArray[np.bool_]:
        """``(B, K)`` obstacles within the sensing range of any gripper (placeholders never)."""
        by_gripper = self.sensed_by_gripper(centers, gripper_positions, gripper_height)
        return np.asarray(by_gripper.any(axis=1))

    def sensed_by_gripper(
        self, centers: NDArray[np.float64], gripper_positions: NDArray[np.float64],
        gripper_height: float,
    ) -> NDArray[np.bool_]:
        """``(B, N, K)`` obstacles within each gripper's own sensing range."""
        if self.max_obstacles == 0:
            return np.zeros(gripper_positions.shape[:2] + (0,), dtype=bool)
        g = np.concatenate(
            [gripper_positions, np.full(gripper_positions.shape[:-1] + (1,), gripper_height)], -1)
        dist = np.linalg.norm(centers[:, None, :, :] - g[:, :, None, :], axis=-1)  # (B, N, K)
        return self.valid[:, None, :] & (dist - self.radii[:, None, :] <= self.sensing_range)
