"""Deadlocks of the CBF-QP: detecting a stalled box and steering it around the obstacle.

A CBF-QP keeps the box safe by removing from the proposed input what would take it into
an obstacle; when the obstacle sits across the way to the target, what is left can be
nothing, and the box stops short for good (a local minimum of the QP; the paper does not
discuss it). :class:`StallRule` says when the box is stalled, both after a run
(:meth:`StallRule.flags`, ``metrics.json["longest_stall"]``) and online;
:class:`DeadlockResolver` perturbs, while the box is stalled near sensed obstacles, the
proposed translation input in the spirit of the deadlock resolution of Wang, Ames and
Egerstedt ("Safety barrier certificates for collisions-free multirobot systems", IEEE
T-RO 2017): it turns it onto the edge of the obstacles' blocked sector of headings (the
tangent, for a single obstacle), and the CBF-QP keeps the result safe (docs/design.md §13). It is
an option of the shields and of ``dbb-gym reproduce`` (off by default, as in the paper).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model.dbb import rotation_2d


@dataclass(frozen=True)
class StallRule:
    """When a box is stalled: no progress towards the target while still far from it.

    A step is stalled when, over the preceding ``window`` seconds, the centre's distance to
    the target shrank by less than ``max(min_progress x side, min_ratio x distance)``
    while the distance is still more than ``far x side`` (side: the sheet's shorter side).
    Progress, not motion: a box that slides along an obstacle without getting closer is
    stalled. With the defaults, for the 2 x 3 m sheet: less than 2.5 cm or 1 % of the
    distance in 10 s, more than 0.5 m away; 1 % per 10 s is an approach slower than a
    time constant of 1000 s, ten times slower than the slowest preset controller (V-D's
    slowest pole is 100 s).

    Attributes:
        window: seconds over which progress is measured (> 0).
        min_progress: least progress, fraction of the shorter side (>= 0).
        min_ratio: least progress, fraction of the distance at the window's start (>= 0).
        far: no stall within this fraction of the shorter side from the target (>= 0).
    """

    window: float = 10.0
    min_progress: float = 0.0125
    min_ratio: float = 0.01
    far: float = 0.25

    def __post_init__(self) -> None:
        check.positive("window", self.window)
        check.non_negative("min_progress", self.min_progress)
        check.non_negative("min_ratio", self.min_ratio)
        check.non_negative("far", self.far)

    def lag(self, dt: float) -> int:
        """Control steps in the window."""
        return max(1, int(round(self.window / dt)))

    def stalled(self, earlier: Any, now: Any, side: Any) -> NDArray[np.bool_]:
        """Stalled flags from the distances to the target a window apart (broadcast)."""
        earlier, now = np.asarray(earlier, float), np.asarray(now, float)
        side = np.asarray(side, float)
        need = np.maximum(self.min_progress * side, self.min_ratio * earlier)
        return (now > self.far * side) & (earlier - now < need)

    def flags(self, distance: Any, dt: float, side: float) -> NDArray[np.bool_]:
        """``(T,)`` stalled flag of each step of a run's distance-to-target series."""
        d = np.asarray(distance, float)
        lag = self.lag(dt)
        out = np.zeros(d.shape, bool)
        if d.shape[0] > lag:
            out[lag:] = self.stalled(d[:-lag], d[lag:], side)
        return out

    def measure(self, distance: Any, dt: float, side: float) -> StallReport:
        """A run's stalls: the flags, the longest stall and whether the run ends stalled."""
        flags = self.flags(distance, dt, side)
        best = run = 0
        for flag in flags:
            run = run + 1 if flag else 0
            best = max(best, run)
        return StallReport(flags, float(best * dt + (self.window if best else 0.0)),
                           bool(flags.size and flags[-1]))

    def longest(self, distance: Any, dt: float, side: float) -> float:
        """Longest stall of a run (s): the longest run of flagged steps plus the window."""
        return self.measure(distance, dt, side).longest

    def stalled_at_end(self, distance: Any, dt: float, side: float) -> bool:
        """Whether the run ends stalled (the box stuck short of the target)."""
        return self.measure(distance, dt, side).at_end


@dataclass(frozen=True)
class StallReport:
    """:meth:`StallRule.measure`: ``flags`` ``(T,)``, ``longest`` (s), ``at_end``."""

    flags: NDArray[np.bool_]
    longest: float
    at_end: bool


@dataclass(frozen=True)
class DeadlockConfig:
    """Options of :class:`DeadlockResolver`.

    Attributes:
        rule: when the box counts as stalled.
        gain: size of the push, a multiple of the proposed translation acceleration's
            size (> 0).
        min_acceleration: least size of the push, fraction of the shorter side per s^2
            (0.005: 0.01 m/s^2 for the 2 x 3 m sheet; >= 0).
        hold: seconds the push stays on once a stall is detected (> 0); a stall still
            present when it ends starts another.
    """

    rule: StallRule = field(default_factory=StallRule)
    gain: float = 1.0
    min_acceleration: float = 0.005
    hold: float = 10.0

    def __post_init__(self) -> None:
        if not isinstance(self.rule, StallRule):
            raise ValueError(f"rule must be a StallRule, got {type(self.rule).__name__}")
        check.positive("gain", self.gain)
        check.non_negative("min_acceleration", self.min_acceleration)
        check.positive("hold", self.hold)

    @classmethod
    def of(cls, value: Any) -> DeadlockConfig | None:
        """``None``/``False`` (off), ``True`` (defaults) or a config."""
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if isinstance(value, cls):
            return value
        raise ValueError(f"deadlock must be a bool, None or a DeadlockConfig, got {value!r}")


class DeadlockResolver:
    """Online stall detection and a push towards the nearest free heading, batched.

    Args:
        num_envs: batch size B.
        dt: control period (s).
        side: the sheets' shorter sides, ``(B,)`` or one number (m).
        config: the options.

    Call it each control step, before the CBF-QP, with the state, the targets, the
    obstacles and the proposed u ``(B, 5)`` (``[G_x'', G_y'', phi'', c_x''^BB, c_y''^BB]``);
    it returns u with its translation part replaced by the push where a stall is being
    resolved (the other inputs unchanged). :attr:`stalled`
    and :attr:`active` hold the last step's flags.

    The push: each sensed obstacle j blocks, seen from the box centre, the headings within
    ``asin((D_j + w_j) / |q_j - c|)`` of its direction (w_j: the box's extent from its
    centre towards the obstacle, the support function of its footprint); overlapping
    sectors merge, so that obstacles closer together than the box is wide block as one.
    When the target's direction is blocked, the push (the proposed translation
    acceleration's size, turned) points along the nearer edge of its sector, its side kept
    until the box has gained a sheet side on the distance at which the stall began (no
    back and forth); else it points towards the target. The tangential perturbation,
    generalised to obstacle groups.
    """

    #: Headings beyond a blocked sector's edge by this much (rad).
    EDGE_MARGIN = 0.15

    def __init__(self, num_envs: int, dt: float, side: Any,
                 config: DeadlockConfig | None = None) -> None:
        self.num_envs = check.integer_at_least("num_envs", num_envs, 1)
        self.dt = check.positive("dt", dt)
        self.config = config or DeadlockConfig()
        self.side = np.broadcast_to(np.asarray(side, float), (num_envs,)).copy()
        self.lag = self.config.rule.lag(dt)
        self._history = np.zeros((num_envs, self.lag + 1))
        self._filled = np.zeros(num_envs, int)
        self._remaining = np.zeros(num_envs)  # seconds of push left
        self._turn = np.zeros(num_envs)  # +1: pass the blocked sector on the left, -1: right
        self._since = np.zeros(num_envs)  # distance to the target when the stall began
        self.stalled = np.zeros(num_envs, bool)
        self.active = np.zeros(num_envs, bool)

    def reset(self, env_indices: Any = None) -> None:
        """Forget the history of some (default: all) environments (new episodes)."""
        idx = slice(None) if env_indices is None else env_indices
        self._filled[idx] = 0
        self._remaining[idx] = 0.0
        self._turn[idx] = 0.0
        self.stalled[idx] = False
        self.active[idx] = False

    def set_side(self, side: Any, env_indices: Any = None) -> None:
        """Set the shorter sides of some environments (random sheets)."""
        self.side[slice(None) if env_indices is None else env_indices] = side

    def __call__(self, center: NDArray[np.float64], yaw: NDArray[np.float64],
                 dims: NDArray[np.float64], target: NDArray[np.float64],
                 obstacles: NDArray[np.float64], distances: NDArray[np.float64],
                 sensed: NDArray[np.bool_], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The proposed input, its translation turned into the push where a stall is resolved.

        Args:
            center: ``(B, >= 2)`` box centres (m). yaw: ``(B,)`` (rad).
            dims: ``(B, >= 2)`` box dimensions (m).
            target: ``(B, 2)`` target positions (m).
            obstacles: ``(B, K, >= 2)`` obstacle centres (m).
            distances: ``(B, K)`` the safety distances D_j the shield keeps (m).
            sensed: ``(B, K)``.
            u: ``(B, 5)`` proposed input.
        """
        c = np.asarray(center, float)[:, :2]
        to_target = np.asarray(target, float) - c
        distance = np.linalg.norm(to_target, axis=1)
        self._history = np.roll(self._history, -1, axis=1)
        self._history[:, -1] = distance
        self._filled = np.minimum(self._filled + 1, self.lag + 1)
        full = self._filled > self.lag
        self.stalled = full & self.config.rule.stalled(self._history[:, 0], distance, self.side)
        self._turn[distance < self._since - self.side] = 0.0  # progress made: side free again
        sensed = np.asarray(sensed, bool)
        self._remaining = np.maximum(self._remaining - self.dt, 0.0)
        start = self.stalled & (self._remaining <= 0.0) & sensed.any(axis=1)
        self._remaining[start] = self.config.hold
        self._since[start & (self._turn == 0.0)] = distance[start & (self._turn == 0.0)]
        self.active = self._remaining > 0.0
        out = np.array(u, dtype=float, copy=True)
        if not self.active.any():
            return out
        half = 0.5 * np.asarray(dims, float)[:, :2]
        obstacles = np.asarray(obstacles, float)[:, :, :2]
        rel = obstacles - c[:, None]
        local = np.arctan2(rel[..., 1], rel[..., 0]) - np.asarray(yaw, float)[:, None]
        extent = (half[:, None, 0] * np.abs(np.cos(local))
                  + half[:, None, 1] * np.abs(np.sin(local)))  # (B, K) support function
        reach = np.asarray(distances, float) + extent
        for b in np.flatnonzero(self.active):
            heading = self._heading(int(b), c[b], to_target[b], obstacles[b], reach[b],
                                    sensed[b])
            size = max(self.config.gain * float(np.linalg.norm(out[b, 3:5])),
                       self.config.min_acceleration * self.side[b])
            out[b, 3:5] = rotation_2d(float(yaw[b])).T @ (size * heading)  # world -> BB
        return out

    def _heading(self, b: int, c: NDArray[np.float64], to_target: NDArray[np.float64],
                 obstacles: NDArray[np.float64], reach: NDArray[np.float64],
                 sensed: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Unit push direction (world) of environment b (class docstring)."""
        base = float(np.arctan2(to_target[1], to_target[0]))
        rel = obstacles[sensed] - c
        rho = np.linalg.norm(rel, axis=1)
        angle = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - base)))
        half = np.arcsin(np.clip(reach[sensed] / np.maximum(rho, 1e-9), 0.0, 1.0))
        sector = blocked_sector(angle - half, angle + half)
        if sector is None:
            return to_target / max(float(np.linalg.norm(to_target)), 1e-9)
        lo, hi = sector
        if self._turn[b] == 0.0:
            self._turn[b] = 1.0 if hi <= -lo else -1.0
        turn = hi + self.EDGE_MARGIN if self._turn[b] > 0 else lo - self.EDGE_MARGIN
        return np.array([np.cos(base + turn), np.sin(base + turn)])


def blocked_sector(lo: NDArray[np.float64], hi: NDArray[np.float64]
                   ) -> tuple[float, float] | None:
    """The union of overlapping sectors ``[lo_j, hi_j]`` (rad) that contains heading 0.

    Returns its ``(lo, hi)``, or ``None`` when heading 0 is free.
    """
    order = np.argsort(lo)
    merged: list[list[float]] = []
    for j in order:
        if merged and lo[j] <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], float(hi[j]))
        else:
            merged.append([float(lo[j]), float(hi[j])])
    for a, z in merged:
        if a <= 0.0 <= z:
            return a, z
    return None
