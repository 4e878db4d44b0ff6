"""A certificate over the whole obstacle set and a horizon: the gatekeeper (issue 26).

The CBF-QP (:mod:`dbb_gym.cbf.filter`) certifies each obstacle separately and one
control period ahead; where two obstacles' rows ask for opposite pushes (a closing gap, a
blocker ahead and a chaser behind), every stage is infeasible and the relaxed QP gives up
the CBF rows. The gatekeeper (after Agrawal, Chen and Panagou, "gatekeeper: Online safety
verification and control for nonlinear systems in dynamic environments", a form of the
backup-set safety filters) adds what the QP cannot see: **a way out, from the next state,
against every sensed obstacle at once.** docs/design.md §15 and docs/safety.md give the
reasons and the guarantee; in short, each control period and each environment:

1. *Plan.* For a candidate input u (the CBF-QP's answer), predict the box model one
   control period under u, then under a backup manoeuvre for the horizon T: the centre's
   velocity driven (at the input bound) to a *terminal velocity* v_m, the yaw rate and
   the sides' growth braked to zero through J (eq. 4; a shrinking side is left to shrink,
   a side at d^max needs no braking). The candidates are
   v_0 = 0 (brake to rest) and ``directions`` escapes at ``escape_speed`` times the speed
   limit c'^max; each obstacle moves on at its measured velocity.
2. *Check.* The plan is **valid** when the box's footprint (the rectangle c, d_x, d_y,
   theta, which holds every mesh node's horizontal position; its sides the model's
   clipped to [today's, d^max]) keeps every sensed obstacle's centre at least D_j (plus
   what the distance can dip between samples) away over [0, T], and ends, at T, with
   v = v_m, theta' = 0, each side shrinking or at d^max and every distance
   non-decreasing. From there the footprint translates at v_m and only shrinks, and each
   obstacle moves at its velocity: the distance from a point moving on a line to a fixed
   convex set is convex in time, so a distance that does not decrease at T never
   decreases after, and the plan is safe for all time.
3. *Gatekeep.* If some candidate's plan from u is valid, u is applied and certified.
   Else the backup of the last valid plan is applied (its tail is still valid: the plan
   carries over from step to step, the recursive feasibility of the gatekeeper), also
   certified. The input's plans are checked against ``D_j - input_depth``, the backup's
   against ``D_j - backup_depth`` (deeper), so the plan in force starts with the
   difference for the box's model error to eat. Only when no plan is valid (an
   assumption broke: an obstacle newly sensed too close, one that turned, model error
   beyond the margin) is the step *uncertified*; then the backup whose plan keeps the
   most clearance is applied.

*A sagging sheet.* The plan's model has no d_z and no floor. Where the sheet sags near
d_z^max the shield marks the CBF-QP's answer inadmissible (``admissible``) if it is a
relaxed one (one that gave up rows, the limit rows on d_z among the first), and asks the
backup to brake the sides' shrinking too (``hold_sides``: shorter sides sag deeper).
While an obstacle is sensed an inadmissible candidate is never applied: the backup is
(step 3 without its first branch).

Everything runs compiled (numba) for a whole batch in one call; a candidate that passes
ends the search, the last valid candidate is tried first, and an environment with no
sensed obstacle costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model.bbox import DBBState
from dbb_gym.sim.kernels import batched, njit, prange

_SETTLED = 1e-6  # |v - v_m|, |d'|, |theta'| (m/s, rad/s) counted as reached at T
_RESOLUTION = 1e-4  # m: the check's resolution, the most a valid plan may go deeper per step
_NEAREST = 0.05  # m: least distance in the curvature bound (closer counts as this close)


@dataclass(frozen=True)
class BackupConfig:
    """The gatekeeper's horizon and backup manoeuvres.

    Attributes:
        horizon: T (s), how far the backup is checked before its terminal condition.
        directions: number of escape directions (evenly spaced, world frame), besides
            braking to rest.
        escape_speed: the escapes' terminal speed as a fraction of c'^max, in (0, 1].
        input_depth: how far inside D_j (m) the plans of the CBF-QP's input may take the
            footprint: the QP keeps its virtual points outside D_j, and the footprint's
            rectangle (2D, continuous) can come a few centimetres closer.
        backup_depth: the same for the backup's plans, > ``input_depth``: the backup in
            force starts with the difference for the box's model error to eat as it is
            followed.
    """

    horizon: float = 6.0
    directions: int = 16
    escape_speed: float = 0.9
    input_depth: float = 0.05
    backup_depth: float = 0.1

    def __post_init__(self) -> None:
        check.positive("horizon", self.horizon)
        check.non_negative("input_depth", self.input_depth)
        if not self.backup_depth > self.input_depth:
            raise ValueError(f"backup_depth must exceed input_depth = {self.input_depth}, "
                             f"got {self.backup_depth}")
        check.integer_at_least("directions", self.directions, 0)
        check.in_range("escape_speed", self.escape_speed, 1e-3, 1.0)

    def terminal_velocities(self, speed_max: float) -> NDArray[np.float64]:
        """``(1 + directions, 2)`` the candidates' v_m (world, m/s): rest, then escapes."""
        angles = 2.0 * np.pi * np.arange(self.directions) / max(self.directions, 1)
        speed = self.escape_speed * speed_max
        escapes = speed * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        return np.vstack([np.zeros((1, 2)), escapes])


@dataclass(frozen=True)
class Certificate:
    """The gatekeeper's answer for a batch.

    Attributes:
        u: ``(B, 5)`` the input to apply.
        certified: ``(B,)`` the applied input's plan is valid (module docstring).
        backup: ``(B,)`` the backup replaced the candidate input.
        margin: ``(B,)`` least clearance beyond D of the applied input's plan (m; +inf
            with no sensed obstacle).
    """

    u: NDArray[np.float64]
    certified: NDArray[np.bool_]
    backup: NDArray[np.bool_]
    margin: NDArray[np.float64]


class Gatekeeper:
    """The certificate of a batch of B boxes (module docstring).

    Args:
        num_envs: B.
        config: horizon and candidates.
        input_bound: ``(5,)`` the bound on |u_i| the backup respects.
        speed_max: c'^max (m/s), which sets the escapes' speed.
        dims_max: ``(2,)`` d^max of d_x, d_y (m), past which the plans' footprint does not
            grow (the CBF-QP's deformation rows keep the sheet within it; default: no cap).
    """

    #: The last J ``(B, 4, 3)`` seen and its :func:`brake_matrices` (computed when J changes).
    _brakes: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    def __init__(self, num_envs: int, config: BackupConfig, input_bound: Any,
                 speed_max: float, dims_max: Any = (np.inf, np.inf)) -> None:
        self.config = config
        self.bound = check.finite_array("input_bound", input_bound, (5,))
        self.dims_cap = np.asarray(dims_max, dtype=np.float64)
        if self.dims_cap.shape != (2,) or np.isnan(self.dims_cap).any() \
                or not (self.dims_cap > 0).all():
            raise ValueError(f"dims_max must be two positive lengths (m), got {dims_max!r}")
        self.velocities = config.terminal_velocities(check.positive("speed_max", speed_max))
        self.committed = np.zeros(check.integer_at_least("num_envs", num_envs, 1), np.int64)

    def reset(self, env_indices: Any = None) -> None:
        """Forget the committed backups of some (default: all) environments."""
        self.committed[slice(None) if env_indices is None else env_indices] = 0

    def __call__(self, state: DBBState, obstacle_positions: NDArray[np.float64],
                 obstacle_velocities: NDArray[np.float64],
                 safety_distances: NDArray[np.float64], sensed: NDArray[np.bool_],
                 u: NDArray[np.float64], dt: float,
                 interaction_matrices: NDArray[np.float64],
                 admissible: NDArray[np.bool_] | None = None,
                 hold_sides: NDArray[np.bool_] | None = None,
                 safest: NDArray[np.bool_] | None = None) -> Certificate:
        """Certify the candidate inputs ``u`` ``(B, 5)`` or replace them by the backup.

        Args:
            state: the boxes now. obstacle_positions, obstacle_velocities: ``(B, K, 3)``.
            safety_distances: ``(B, K)`` D_j (m). sensed: ``(B, K)``.
            u: ``(B, 5)`` candidate inputs (eq. 18). dt: control period (s).
            interaction_matrices: ``(B, 4, 3)`` each box's J.
            admissible: ``(B,)`` which candidates may be applied at all (default: every
                one); where False and an obstacle is sensed, the backup is applied
                (module docstring, *A sagging sheet*).
            hold_sides: ``(B,)`` where True, the backup brakes a shrinking side too (the
                sheet sags near d_z^max; default: nowhere).
            safest: ``(B,)`` where True (a promise of the last step broke), the backup
                whose plan keeps the most clearance is applied, uncertified, whatever the
                candidates' plans say (default: nowhere).
        """
        b = u.shape[0]
        if admissible is None:
            admissible = np.ones(b, np.bool_)
        if hold_sides is None:
            hold_sides = np.zeros(b, np.bool_)
        if safest is None:
            safest = np.zeros(b, np.bool_)
        steps = max(1, int(np.ceil(self.config.horizon / dt)))
        out = np.empty((b, 5))
        certified = np.empty(b, np.bool_)
        backup = np.empty(b, np.bool_)
        margin = np.empty(b)
        J = np.ascontiguousarray(interaction_matrices, dtype=np.float64)
        if self._brakes is None or not np.array_equal(J, self._brakes[0]):
            self._brakes = (J.copy(), brake_matrices(J))
        gatekeep(np.ascontiguousarray(state.center), np.ascontiguousarray(state.center_rate),
                 np.ascontiguousarray(state.dims), np.ascontiguousarray(state.dims_rate),
                 np.ascontiguousarray(state.yaw, dtype=np.float64),
                 np.ascontiguousarray(state.yaw_rate, dtype=np.float64),
                 np.ascontiguousarray(obstacle_positions, dtype=np.float64),
                 np.ascontiguousarray(obstacle_velocities, dtype=np.float64),
                 np.ascontiguousarray(safety_distances, dtype=np.float64),
                 np.ascontiguousarray(sensed, dtype=np.bool_),
                 np.ascontiguousarray(u, dtype=np.float64),
                 np.ascontiguousarray(admissible, dtype=np.bool_),
                 np.ascontiguousarray(hold_sides, dtype=np.bool_),
                 np.ascontiguousarray(safest, dtype=np.bool_), J, self._brakes[1],
                 self.bound, self.velocities, float(dt), steps,
                 float(self.config.input_depth), float(self.config.backup_depth),
                 self.dims_cap, self.committed, out, certified, backup,
                 margin)
        return Certificate(out, certified, backup, margin)


def brake_matrices(J: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(B, 3, 3)``: the (pseudo-)inverses of the rows d_x, d_y, theta of each J ``(B, 4, 3)``.

    Each maps a wanted ``[d_x'', d_y'', theta'']`` to the input's first three components
    (:func:`backup_input`).
    """
    return np.asarray(np.linalg.pinv(J[:, [0, 1, 3], :]), dtype=np.float64)


@njit(cache=True, error_model="numpy")
def footprint_distance(cx: float, cy: float, dx: float, dy: float, cos_t: float,
                       sin_t: float, qx: float, qy: float) -> tuple[float, float, float]:
    """Distance from (qx, qy) to the rectangle (centre, d_x, d_y, yaw); its direction.

    Returns ``(distance, nx, ny)``: ``n`` the unit vector from the rectangle's nearest
    point to q in the box's axes (zero inside).
    """
    lx = cos_t * (qx - cx) + sin_t * (qy - cy)  # R^T (q - c)
    ly = -sin_t * (qx - cx) + cos_t * (qy - cy)
    ex = max(abs(lx) - 0.5 * dx, 0.0)
    ey = max(abs(ly) - 0.5 * dy, 0.0)
    dist = np.sqrt(ex * ex + ey * ey)
    if dist == 0.0:
        return 0.0, 0.0, 0.0
    return dist, np.copysign(ex, lx) / dist, np.copysign(ey, ly) / dist


@njit(cache=True, error_model="numpy")
def backup_input(vx: float, vy: float, ddx: float, ddy: float, w: float, cos_t: float,
                 sin_t: float, target_x: float, target_y: float, brake: Any, bound: Any,
                 h: float, out: Any, hold_sides: bool = False) -> None:
    """The backup's u (eq. 18) for one step h: deadbeat towards v_m, theta' = 0, d'_+ = 0.

    Only a side's growth ``ddx``, ``ddy`` > 0 is braked; a shrinking side is left to shrink,
    unless ``hold_sides`` (the sheet sags near d_z^max): then both sides are braked to rest.
    ``brake`` ``(3, 3)`` maps the wanted ``[d_x'', d_y'', theta'']`` to ``[G_x'', G_y'',
    phi'']`` (the inverse of J's rows d_x, d_y, theta); ``cos_t, sin_t`` of the yaw. Each
    part is scaled down as one vector to the input bound, so its direction is kept.
    """
    c, s = cos_t, sin_t
    ax, ay = (target_x - vx) / h, (target_y - vy) / h
    u4, u5 = c * ax + s * ay, -s * ax + c * ay  # R^T c''
    k = 1.0
    if abs(u4) > bound[3]:
        k = bound[3] / abs(u4)
    if abs(u5) * k > bound[4]:
        k = bound[4] / abs(u5)
    out[3], out[4] = k * u4, k * u5
    if hold_sides:
        want0, want1 = -ddx / h, -ddy / h
    else:
        want0, want1 = -max(ddx, 0.0) / h, -max(ddy, 0.0) / h
    want2 = -w / h
    k = 1.0
    for i in range(3):
        out[i] = brake[i, 0] * want0 + brake[i, 1] * want1 + brake[i, 2] * want2
    for i in range(3):
        if abs(out[i]) * k > bound[i]:
            k = bound[i] / abs(out[i])
    for i in range(3):
        out[i] *= k


@njit(cache=True, error_model="numpy")
def plan_margin(x0: Any, first: Any, use_first: bool, target_x: float, target_y: float,
                J: Any, brake: Any, bound: Any, q: Any, qv: Any, D: Any, sensed: Any,
                dt: float, steps: int, depth: float = 0.0, cap_x: float = np.inf,
                cap_y: float = np.inf, hold_sides: bool = False) -> tuple[float, bool]:
    """``(margin, settled)`` of one plan: ``first`` for dt (if ``use_first``), then the backup.

    ``x0`` = ``[c_x, c_y, c'_x, c'_y, d_x, d_y, d'_x, d'_y, theta, theta']``. Each sensed
    obstacle's footprint distance f(t) is sampled every dt; between two samples it stays
    above the lower one less ``A dt^2 / 8``, A a bound on |f''| over the step (the box's
    acceleration, rotation and deformation, and the relative speed squared over the
    distance, the curvature of a distance to a convex set). The margin is the least
    ``f - min(D_j - depth, f(0)) - A dt^2 / 8`` over the steps and obstacles (a box that
    model error has carried inside must not go deeper; the step that starts now is counted
    from its end, the present being what it is); ``settled``: the plan ends at v_m,
    theta' = 0, each side shrinking or at its cap, with every distance non-decreasing
    (module docstring). The footprint's sides are the model's clipped to [today's,
    ``cap``]: the sheet's sides neither run through zero nor past d^max as the model's
    would; a step is checked with each side at its largest over the step, so that the
    clipping's kinks cannot hide a dip between samples.
    """
    cx, cy, vx, vy, dx, dy, ddx, ddy, th, w = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5], \
        x0[6], x0[7], x0[8], x0[9]
    K = q.shape[0]
    u = np.empty(5)
    margin = np.inf
    floor_x, floor_y = dx, dy  # the footprint never shrinks below today's sides
    cap_x, cap_y = max(cap_x, dx), max(cap_y, dy)
    keep = np.empty(K)  # min(D_j - depth, f_j(0)): never deeper than model error put it
    last = np.empty(K)  # f_j at the step's start, with the step's sides
    c, s = np.cos(th), np.sin(th)
    for j in range(K):
        if sensed[j]:
            last[j], _, _ = footprint_distance(cx, cy, dx, dy, c, s, q[j, 0], q[j, 1])
            keep[j] = min(D[j] - depth, last[j])
    half = 0.5 * dt * dt
    for i in range(steps):
        if i == 0 and use_first:
            for m in range(5):
                u[m] = first[m]
        else:  # a side at its cap has stopped growing: no input spent on it
            backup_input(vx, vy, ddx if dx < cap_x else 0.0, ddy if dy < cap_y else 0.0, w,
                         c, s, target_x, target_y, brake, bound, dt, u, hold_sides)
        # The box model (eqs. 4, 18): c''_xy = R [u4, u5], [d'', theta''] = J u[:3].
        ax, ay = c * u[3] - s * u[4], s * u[3] + c * u[4]
        adx = J[0, 0] * u[0] + J[0, 1] * u[1] + J[0, 2] * u[2]
        ady = J[1, 0] * u[0] + J[1, 1] * u[1] + J[1, 2] * u[2]
        aw = J[3, 0] * u[0] + J[3, 1] * u[1] + J[3, 2] * u[2]
        # Largest speed and acceleration of a footprint point over the step (at its ends,
        # under constant accelerations): r the half diagonal.
        r = 0.5 * np.sqrt(dx * dx + dy * dy) + 0.5 * dt * np.sqrt(ddx * ddx + ddy * ddy)
        w_max = max(abs(w), abs(w + aw * dt))
        dd_max = max(np.sqrt(ddx * ddx + ddy * ddy),
                      np.sqrt((ddx + adx * dt) ** 2 + (ddy + ady * dt) ** 2))
        speed = max(np.sqrt(vx * vx + vy * vy),
                    np.sqrt((vx + ax * dt) ** 2 + (vy + ay * dt) ** 2)) + w_max * r + dd_max
        accel = np.sqrt(ax * ax + ay * ay) + abs(aw) * r + w_max * w_max * r \
            + 2.0 * w_max * dd_max + np.sqrt(adx * adx + ady * ady)
        # Each side's largest value over the step (a quadratic: its ends plus |d''| dt^2/8),
        # clipped: the footprint the step is checked with, at both of its ends.
        hi_x = min(max(max(dx, dx + ddx * dt + adx * half) + abs(adx) * dt * dt / 8.0,
                       floor_x), cap_x)
        hi_y = min(max(max(dy, dy + ddy * dt + ady * half) + abs(ady) * dt * dt / 8.0,
                       floor_y), cap_y)
        if i > 0:  # (the step that starts now is counted from its end)
            for j in range(K):
                if sensed[j]:
                    qx, qy = q[j, 0] + qv[j, 0] * i * dt, q[j, 1] + qv[j, 1] * i * dt
                    last[j], _, _ = footprint_distance(cx, cy, hi_x, hi_y, c, s, qx, qy)
        cx += vx * dt + ax * half
        cy += vy * dt + ay * half
        dx += ddx * dt + adx * half
        dy += ddy * dt + ady * half
        th += w * dt + aw * half
        vx += ax * dt
        vy += ay * dt
        ddx += adx * dt
        ddy += ady * dt
        w += aw * dt
        c, s = np.cos(th), np.sin(th)
        t = (i + 1) * dt
        for j in range(K):
            if not sensed[j]:
                continue
            qx, qy = q[j, 0] + qv[j, 0] * t, q[j, 1] + qv[j, 1] * t
            dist, _, _ = footprint_distance(cx, cy, hi_x, hi_y, c, s, qx, qy)
            low = dist if i == 0 else min(dist, last[j])
            rel = speed + np.sqrt(qv[j, 0] ** 2 + qv[j, 1] ** 2)
            A = accel + rel * rel / max(min(dist, last[j]), _NEAREST)
            margin = min(margin, low - keep[j] - A * dt * dt / 8.0 + _RESOLUTION)
    # A side shrinking, or grown to its cap, is settled: the clipped footprint only
    # shrinks after T.
    settled = (abs(vx - target_x) < _SETTLED and abs(vy - target_y) < _SETTLED
               and (ddx < _SETTLED or dx >= cap_x) and (ddy < _SETTLED or dy >= cap_y)
               and abs(w) < _SETTLED)
    if settled:
        t = steps * dt
        c, s = np.cos(th), np.sin(th)
        fx, fy = min(max(dx, floor_x), cap_x), min(max(dy, floor_y), cap_y)
        for j in range(K):
            if not sensed[j]:
                continue
            qx, qy = q[j, 0] + qv[j, 0] * t, q[j, 1] + qv[j, 1] * t
            _, nx, ny = footprint_distance(cx, cy, fx, fy, c, s, qx, qy)
            rx, ry = qv[j, 0] - vx, qv[j, 1] - vy  # the obstacle's velocity seen by the box
            if nx * (c * rx + s * ry) + ny * (-s * rx + c * ry) < 0.0:
                settled = False
    return margin, settled


@batched
def gatekeep(center: Any, center_rate: Any, dims: Any, dims_rate: Any, yaw: Any,
             yaw_rate: Any, q: Any, qv: Any, D: Any, sensed: Any, u: Any, admissible: Any,
             hold_sides: Any, safest: Any, J: Any, brakes: Any, bound: Any, velocities: Any,
             dt: float,
             steps: int, input_depth: float, backup_depth: float, dims_cap: Any,
             committed: Any, out: Any, certified: Any, backup: Any, margin: Any) -> None:
    """The gatekeeper for B boxes (module docstring); ``committed`` is updated in place.

    ``brakes`` ``(B, 3, 3)``: each box's :func:`brake_matrices`.

    The boxes run in parallel (:mod:`dbb_gym.sim.kernels`, *Every core*).
    """
    B, M = u.shape[0], velocities.shape[0]
    for b in prange(B):  # independent boxes: any thread count, same result
        x0 = np.empty(10)
        for m in range(5):
            out[b, m] = u[b, m]
        certified[b], backup[b], margin[b] = True, False, np.inf
        if not sensed[b].any():
            continue
        x0[0], x0[1], x0[2], x0[3] = center[b, 0], center[b, 1], center_rate[b, 0], \
            center_rate[b, 1]
        x0[4], x0[5], x0[6], x0[7] = dims[b, 0], dims[b, 1], dims_rate[b, 0], dims_rate[b, 1]
        x0[8], x0[9] = yaw[b], yaw_rate[b]
        brake = brakes[b]
        best, best_m, best_first = -np.inf, 0, False
        found = False
        for use_first in (True, False):  # u then the backup; else the backup from now
            if use_first and (not admissible[b] or safest[b]):
                continue
            # u's plans may use input_depth of D (the CBF-QP's own rows ride D on virtual
            # points, which the footprint's rectangle can undercut by a few centimetres);
            # the backup's backup_depth > input_depth, so that the plan in force starts
            # with the difference for model error to eat as it is followed.
            depth = input_depth if use_first else backup_depth
            for k in range(M):
                m = (committed[b] + k) % M  # the last valid candidate first
                value, settled = plan_margin(x0, u[b], use_first, velocities[m, 0],
                                             velocities[m, 1], J[b], brake, bound, q[b],
                                             qv[b], D[b], sensed[b], dt, steps, depth,
                                             dims_cap[0], dims_cap[1], hold_sides[b])
                if value >= 0.0 and settled and not safest[b]:
                    committed[b], best, best_m, best_first, found = m, value, m, use_first, True
                    break
                if not use_first and value > best:  # uncertified: the safest backup
                    best, best_m = value, m
            if found:
                break
        certified[b], margin[b] = found, best
        if not best_first:
            backup[b] = True
            backup_input(x0[2], x0[3], x0[6] if x0[4] < dims_cap[0] else 0.0,
                         x0[7] if x0[5] < dims_cap[1] else 0.0, x0[9], np.cos(x0[8]),
                         np.sin(x0[8]),
                         velocities[best_m, 0], velocities[best_m, 1], brake, bound, dt,
                         out[b], hold_sides[b])
