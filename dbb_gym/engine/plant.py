"""The closed-loop plant of a transport task, batched: what every controller talks to.

:class:`TransportCore` wires the simulator (:mod:`dbb_gym.sim`), the measured bounding
box (:mod:`dbb_gym.model.bbox`), the obstacles and the robots' model together. Its input
is the paper's control vector u (eq. 18); it turns u into gripper accelerations with
eq. (9) and, for unicycle robots (Section V-D, docs/design.md §9), into saturated
velocities through the look-ahead-point diffeomorphism. It knows nothing of Gymnasium:
the task batch (:mod:`dbb_gym.engine.task`) and the ``reproduce`` command are layers over it.

Measurements: the robots' (grippers') measured positions carry uniform planar noise of
amplitude ``robot.position_noise`` (Section V-D: "random noise in the position of the
robots"); the sheet's points are measured exactly. The rates of the DBB state are the
backward differences of eqs. (6), (8) or the robots' own rates (``rate_source``),
optionally low-pass filtered with time constant ``rate_time_constant``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dbb_gym.control.nominal import TargetBatch
from dbb_gym.model import kernels as compiled
from dbb_gym.model.bbox import BoundingBoxTracker, DBBState, select_state
from dbb_gym.model.dbb import cross_z, gripper_accelerations, rotation_2d
from dbb_gym.scenarios import Scenario
from dbb_gym.sim.obstacles import ObstacleBatch
from dbb_gym.sim.sheet import GraspLayout, SheetConfig, SheetSim


class TransportCore:
    """B transport tasks on one kind of sheet, stepped at once.

    Every environment may have its own start pose, target, obstacles, sheet material and
    grasp nodes (the ``scenarios`` given to :meth:`reset`); the sheet's geometry, the
    number of grippers, the robots, rates and control period are those of the template
    scenario and shared by all.

    Args:
        scenario: the template task (and every environment's task until reset otherwise).
        num_envs: batch size B.
        seed: seed of the measurement noise; environment i uses ``seed + i`` (an int), so a
            batch draws the same noise as B single cores seeded ``seed + i``.
        max_obstacles: obstacle slots per environment (default: the template's count).
        formation_gain: stiffness k (1/s^2) of the robots' formation keeping, 0 = off (the
            paper). See :meth:`formation_correction`.
    """

    def __init__(self, scenario: Scenario, num_envs: int = 1, seed: int | None = None,
                 max_obstacles: int | None = None, formation_gain: float = 0.0) -> None:
        self.formation_gain = float(formation_gain)
        self.scenario = scenario
        self.num_envs = num_envs
        self.dt = scenario.control_dt
        self.grasp = scenario.grasp_layout()
        self.sim = SheetSim(scenario.sheet, self.grasp, num_envs=num_envs, control_dt=self.dt)
        k = len(scenario.obstacles) if max_obstacles is None else max_obstacles
        self.obstacles = ObstacleBatch(num_envs, k, scenario.sensing_range)
        self.scenarios = [scenario] * num_envs
        self.targets = TargetBatch.of([scenario.target] * num_envs)
        self.tracker = BoundingBoxTracker(scenario.yaw_method, nominal_dims=scenario.sheet.size,
                                          reference_yaw=np.full(num_envs, scenario.start_yaw))
        self.rngs = [np.random.default_rng(None if seed is None else seed + i)
                     for i in range(num_envs)]
        n = self.grasp.num_grippers
        self._shape_projector = np.tile(_grasp_shape_projector(scenario.sheet, self.grasp),
                                        (num_envs, 1, 1))  # (B, 2N, 2N)
        self._envelope_gain = np.tile(envelope_gain(scenario.sheet, self.grasp),
                                      (num_envs, 1))  # (B, 2)
        self.heading = np.zeros((num_envs, n))  # unicycle headings psi (rad)
        self._grippers_measured = np.zeros((num_envs, n, 2))
        self._state: DBBState | None = None
        self.reset()

    @property
    def radii(self) -> NDArray[np.float64]:
        """``(B, K)`` obstacle radii (m)."""
        return self.obstacles.radii

    @property
    def safety_distances(self) -> NDArray[np.float64]:
        """``(B, K)`` safety distances D_j (m)."""
        return self.obstacles.safety_distances

    # ---------------------------------------------------------------- measurements
    def _noisy(self, x: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        amp = self.scenario.robot.position_noise
        x = np.array(x)
        if amp > 0.0:
            for i in np.flatnonzero(mask):
                x[i] += self.rngs[i].uniform(-amp, amp, size=x[i].shape)
        return x

    @property
    def state(self) -> DBBState:
        """The measured DBB state the controllers use."""
        assert self._state is not None
        return self._state

    @property
    def time(self) -> NDArray[np.float64]:
        """``(B,)`` time since reset (s)."""
        return self.sim.time

    @property
    def shape_projectors(self) -> NDArray[np.float64]:
        """``(B, 2N, 2N)`` each environment's :func:`shape_projector` (formation keeping)."""
        return self._shape_projector

    @property
    def envelope_gains(self) -> NDArray[np.float64]:
        """``(B, 2)`` each environment's :func:`envelope_gain`."""
        return self._envelope_gain

    def grasp_spread(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The grippers' spread along the box's axes ``(B, 2)`` (m) and its rate (m/s).

        The largest BB coordinate of a measured gripper minus the smallest, and the
        velocity of the extreme grippers relative to the rotating box frame
        (:func:`grasp_rates`): what eq. (9)'s stretch inputs move (by exactly u_d).
        """
        st, grippers = self.state, self._grippers_measured
        R = rotation_2d(st.yaw)
        p_bb = np.einsum("bji,bnj->bni", R, grippers - st.center[:, None, :2])
        spread = p_bb.max(axis=1) - p_bb.min(axis=1)
        _, rate, _ = grasp_rates(grippers, self.sim.gripper_velocities, st.center, st.yaw)
        return spread, rate

    @property
    def grippers_measured(self) -> NDArray[np.float64]:
        """``(B, N, 2)`` the grippers' measured positions (m; with the robots' noise)."""
        return self._grippers_measured

    def obstacle_states(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """Obstacle centres, velocities ``(B, K, 3)`` and the sensed mask ``(B, K)``."""
        pos, vel = self.obstacles.states(self.sim.time)
        sensed = self.obstacles.sensed(pos, self.sim.gripper_positions,
                                       self.scenario.sheet.gripper_height)
        return pos, vel, sensed

    def clearance(self) -> NDArray[np.float64]:
        """``(B,)`` min over nodes and obstacles of ``|node - q| - rho`` (m; true positions)."""
        return self.clearances()[0]

    def clearances(self, positions: NDArray[np.float64] | None = None
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(B,)`` clearances of the mesh from the obstacles' radii and safety distances.

        Returns ``(min |node - q_j| - rho_j, min |node - q_j| - D_j)`` over nodes and
        obstacles (m; true positions, +inf without obstacles): the first negative is a
        collision, the second the mesh inside a safety distance D. ``positions``: the
        obstacles' centres ``(B, K, 3)`` now, if already known.
        """
        pos = self.obstacles.states(self.sim.time)[0] if positions is None else positions
        valid = self.obstacles.valid
        if not valid.any():
            inf = np.full(self.num_envs, np.inf)
            return inf, inf.copy()
        if compiled.ENABLED:
            out = compiled.clearances(self.sim.nodes, np.ascontiguousarray(pos), valid,
                                      self.radii, self.safety_distances)
            return out[0], out[1]
        rows = valid.any(axis=1)
        nodes = self.sim.nodes[rows]
        diff = nodes[:, :, None, :] - pos[rows][:, None, :, :]
        nearest = np.sqrt(np.einsum("bnkd,bnkd->bnk", diff, diff)).min(axis=1)  # (b, K)
        nearest[~valid[rows]] = np.inf  # unused slots
        out = np.full((2, self.num_envs), np.inf)
        out[0, rows] = np.min(nearest - self.radii[rows], axis=1)
        out[1, rows] = np.min(nearest - self.safety_distances[rows], axis=1)
        return out[0], out[1]

    # ---------------------------------------------------------------- reset / step
    def reset(self, env_mask: NDArray[np.bool_] | None = None,
              scenarios: list[Scenario] | None = None) -> DBBState:
        """Restart the selected environments at rest, optionally with new tasks.

        Args:
            env_mask: ``(B,)`` environments to reset (default all).
            scenarios: one task per selected environment (same sheet, grasp, robots and
                control period as the template); default: keep each one's task.
        """
        b = self.num_envs
        mask = np.ones(b, bool) if env_mask is None else np.asarray(env_mask, bool)
        chosen = np.flatnonzero(mask)
        if scenarios is not None:
            if len(scenarios) != chosen.size:
                raise ValueError(f"scenarios: need {chosen.size} (one per reset env), "
                                 f"got {len(scenarios)}")
            for i, sc in zip(chosen, scenarios, strict=True):
                self._check_compatible(sc)
                if sc.sheet != self.scenarios[i].sheet or sc.grasp != self.scenarios[i].grasp:
                    grasp = sc.grasp_layout()
                    self.sim.assign(int(i), sc.sheet, grasp)
                    self._shape_projector[i] = _grasp_shape_projector(sc.sheet, grasp)
                    self._envelope_gain[i] = envelope_gain(sc.sheet, grasp)
                self.scenarios[i] = sc
        for i in chosen:
            sc = self.scenarios[i]
            self.obstacles.assign(int(i), sc.obstacles)
            self.targets.position[i] = sc.target.position
            self.targets.dims[i] = sc.target.dims
            self.targets.yaw[i] = sc.target.yaw
        positions = np.array([sc.start_position for sc in self.scenarios])
        yaws = np.array([sc.start_yaw for sc in self.scenarios])
        self.sim.reset(positions, yaws, mask)
        self.heading[mask] = yaws[mask, None]  # unicycles start facing the sheet's x axis
        self.tracker.reference_yaw = yaws
        grippers = self._noisy(self.sim.gripper_positions, mask)
        self._grippers_measured[mask] = grippers[mask]
        self._state = self.tracker.reset(self.sim.nodes, self._grippers_measured, env_mask=mask)
        return self._state

    def _check_compatible(self, sc: Scenario) -> None:
        """Refuse a task that cannot share the simulator (material and grasp may differ)."""
        t = self.scenario
        for name in ("robot", "control_dt", "yaw_method", "rate_source",
                     "rate_time_constant", "sensing_range"):
            if getattr(sc, name) != getattr(t, name):
                raise ValueError(f"scenario.{name} must equal the batch's ({getattr(t, name)!r}) "
                                 f"to share one simulator, got {getattr(sc, name)!r}")

    def gripper_accelerations(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. (9): ``(B, N, 2)`` gripper accelerations for u ``(B, 5)`` at the current state.

        With ``formation_gain > 0`` the robots' formation keeping is added.
        """
        state = self.state
        if compiled.ENABLED:  # eq. (9) and the formation keeping in one pass
            return compiled.gripper_accelerations(
                self._grippers_measured, self.sim.gripper_velocities, state.center,
                state.center_rate, state.yaw, state.yaw_rate,
                np.ascontiguousarray(u, dtype=np.float64), self._shape_projector,
                self.formation_gain)
        acc = gripper_accelerations(self._grippers_measured, self.sim.gripper_velocities,
                                    state.center, state.center_rate, state.yaw,
                                    state.yaw_rate, u)
        if self.formation_gain > 0.0:
            acc = acc + self.formation_correction()
        return acc

    def formation_correction(self) -> NDArray[np.float64]:
        """Accelerations ``(B, N, 2)`` that damp the grasp polygon's shape error.

        The DBB model moves the grippers as a box that translates, turns and stretches
        along its axes; it can neither express nor observe the rest of the polygon's
        motion (shear, for four grippers), which an arbitrary policy drives freely until the
        polygon collapses. The grippers' BB coordinates are fitted by least squares with
        the box's modes (:func:`shape_projector`); what the fit leaves, e, and the same
        residual of the velocities, e', are fed back: ``R (-k e - 2 sqrt(k) e')``. The
        correction is orthogonal to translation, stretch and rotation, so it neither fights
        u nor moves the measured yaw. Not in the paper (its robots keep their formation).
        """
        st, k = self.state, self.formation_gain
        R = rotation_2d(st.yaw)
        rel = self._grippers_measured - st.center[:, None, :2]
        p_bb = np.einsum("bji,bnj->bni", R, rel)
        rel_v = self.sim.gripper_velocities - st.center_rate[:, None, :2]
        v_bb = np.einsum("bji,bnj->bni", R, rel_v)
        v_bb -= cross_z(st.yaw_rate[:, None], p_bb)
        P = self._shape_projector
        e = np.einsum("bij,bj->bi", P, p_bb.reshape(p_bb.shape[0], -1)).reshape(p_bb.shape)
        e_dot = np.einsum("bij,bj->bi", P, v_bb.reshape(v_bb.shape[0], -1)).reshape(v_bb.shape)
        corr_bb = -k * e - 2.0 * np.sqrt(k) * e_dot
        return np.einsum("bij,bnj->bni", R, corr_bb)

    def step(self, u: NDArray[np.float64], env_mask: NDArray[np.bool_] | None = None
             ) -> DBBState:
        """Apply u ``(B, 5)`` for one control period; returns the new measured state.

        ``env_mask``: as :meth:`step_grippers`.
        """
        return self.step_grippers(self.gripper_accelerations(u), env_mask)

    def step_grippers(self, accelerations: NDArray[np.float64],
                      env_mask: NDArray[np.bool_] | None = None) -> DBBState:
        """Apply planar gripper accelerations ``(B, N, 2)`` for one control period.

        ``env_mask``: ``(B,)`` the environments to advance (default all); the others keep
        their state, time and measurement noise draws.
        """
        state = self.state
        moving = np.ones(self.num_envs, bool) if env_mask is None else \
            np.asarray(env_mask, bool)
        acc = np.asarray(accelerations, dtype=np.float64)
        if self.scenario.robot.kind == "unicycle":
            heading = self.heading
            acc = self._unicycle(acc)
            self.heading = np.where(moving[:, None], self.heading, heading)
        self.sim.step(acc, None if env_mask is None else moving)
        measured = self._noisy(self.sim.gripper_positions, moving)
        self._grippers_measured = measured if env_mask is None else \
            np.where(moving[:, None, None], measured, self._grippers_measured)
        raw = self.tracker.update(self.sim.nodes, self._grippers_measured, self.dt,
                                  None if env_mask is None else moving)
        new = self._rates(raw, state, self._grippers_measured)
        self._state = new if env_mask is None else select_state(moving, new, state)
        return self._state

    def _rates(self, raw: DBBState, previous: DBBState,
               grippers: NDArray[np.float64]) -> DBBState:
        """Apply the scenario's rate source and low-pass filter to the raw differences."""
        sc = self.scenario
        center_rate, dims_rate, yaw_rate = raw.center_rate, raw.dims_rate, raw.yaw_rate
        if sc.rate_source == "grasp":
            center_rate, dims_rate = center_rate.copy(), dims_rate.copy()
            center_rate[:, :2], dims_rate[:, :2], yaw_rate = grasp_rates(
                grippers[..., :2], self.sim.gripper_velocities, raw.center, raw.yaw)
        tau = sc.rate_time_constant
        if tau == 0.0:
            return DBBState(raw.center, raw.dims, raw.yaw, center_rate, dims_rate, yaw_rate)
        k = self.dt / (tau + self.dt)
        return DBBState(
            raw.center, raw.dims, raw.yaw,
            previous.center_rate + k * (center_rate - previous.center_rate),
            previous.dims_rate + k * (dims_rate - previous.dims_rate),
            previous.yaw_rate + k * (yaw_rate - previous.yaw_rate),
        )

    def _unicycle(self, acc: NDArray[np.float64]) -> NDArray[np.float64]:
        """Realise the accelerations with unicycles (docs/design.md §9).

        The commanded velocity of each gripper is its current velocity plus ``acc dt``; the
        look-ahead point at distance l (the gripper) maps it to ``(v, omega)``:
        ``v = [cos psi, sin psi] . v_d``, ``omega = [-sin psi, cos psi] . v_d / l``; v is
        saturated at ``max_speed``. The point's resulting velocity is what the simulator
        integrates (as a constant acceleration over the period); integrating from the
        achieved velocity, not the commanded one, avoids wind-up under saturation.
        """
        robot = self.scenario.robot
        v_des = self.sim.gripper_velocities + acc * self.dt
        c, s = np.cos(self.heading), np.sin(self.heading)
        v = np.clip(c * v_des[..., 0] + s * v_des[..., 1], -robot.max_speed, robot.max_speed)
        omega = (-s * v_des[..., 0] + c * v_des[..., 1]) / robot.lookahead
        l_omega = robot.lookahead * omega
        v_point = np.stack([v * c - l_omega * s, v * s + l_omega * c], axis=-1)
        self.heading = self.heading + omega * self.dt
        return (v_point - self.sim.gripper_velocities) / self.dt


def envelope_gain(sheet: SheetConfig, grasp: GraspLayout) -> NDArray[np.float64]:
    """``(2,)`` the rest sheet's sides over the rest grasp's spread along them.

    1 for every grasp whose grippers reach both ends of each side (the corners, the
    paper's three and five, three-short): the spread is then the sheet's side at rest.
    """
    rest = sheet.rest_positions()[list(grasp.nodes), :2]
    spread = np.ptp(rest, axis=0)
    size = np.asarray(sheet.size, dtype=np.float64)
    if np.any(spread < 0.05 * size):
        raise ValueError(f"grasp {grasp.name or grasp.nodes!r}: its grippers span "
                         f"{spread.round(3).tolist()} m of the sheet's {size.tolist()} m sides; "
                         "the deformation envelope needs them to span at least 5 % of each")
    return np.asarray(size / spread, dtype=np.float64)


def _grasp_shape_projector(sheet: SheetConfig, grasp: GraspLayout) -> NDArray[np.float64]:
    """:func:`shape_projector` of a grasp layout's rest positions (centred)."""
    rest = sheet.rest_positions()[list(grasp.nodes), :2]
    return shape_projector(rest - rest.mean(axis=0))


def shape_projector(layout: NDArray[np.float64]) -> NDArray[np.float64]:
    """Projector ``(2N, 2N)`` onto the grasp-polygon motions the DBB model does not describe.

    Columns of the box's modes in BB coordinates, for the rest layout s_i ``(N, 2)``
    (centred): translation along x and y, stretch ``(s_x, 0)`` and ``(0, s_y)``, and
    rotation ``(-s_y, s_x)``, the direction in which the Procrustes (``"grasp"``) yaw
    estimate moves to first order. Returns ``I - M M^+`` (coordinates ordered x0, y0,
    x1, ...); for three grippers one shape mode remains, for four three.
    """
    s = np.asarray(layout, dtype=np.float64)
    n = s.shape[0]
    modes = np.zeros((n, 2, 5))
    modes[:, 0, 0] = modes[:, 1, 1] = 1.0
    modes[:, 0, 2], modes[:, 1, 3] = s[:, 0], s[:, 1]
    modes[:, 0, 4], modes[:, 1, 4] = -s[:, 1], s[:, 0]
    M = modes.reshape(2 * n, 5)
    return np.eye(2 * n) - M @ np.linalg.pinv(M)


def grasp_rates(
    positions: NDArray[np.float64], velocities: NDArray[np.float64], center: NDArray[np.float64],
    yaw: NDArray[np.float64], tolerance: float = 1e-3,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """c'_xy ``(B, 2)``, d'_xy ``(B, 2)`` and theta' ``(B,)`` from the robots' own motion.

    theta' is the least-squares angular velocity of the grippers about their centroid
    p_g, ``sum (r_i x v_i) / sum |r_i|^2`` (r_i, v_i relative to p_g and its velocity v_g);
    ``c' = v_g + theta' x (c - p_g)``; d'_x (d'_y) is the velocity, relative to the
    rotating BB frame, of the grippers at the largest BB x (y) coordinate minus that of
    the grippers at the smallest (those within ``tolerance`` m of the extreme averaged).
    """
    if compiled.ENABLED:
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        return compiled.grasp_rates(f64(positions), f64(velocities), f64(center), f64(yaw),
                                    float(tolerance))
    R = rotation_2d(yaw)
    p_g, v_g = positions.mean(axis=1), velocities.mean(axis=1)
    r, v = positions - p_g[:, None], velocities - v_g[:, None]
    yaw_rate = (np.sum(r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0], axis=1)
                / np.sum(r * r, axis=(1, 2)))
    arm = center[:, :2] - p_g
    center_rate = v_g + cross_z(yaw_rate, arm)
    p_bb = np.einsum("bji,bnj->bni", R, positions - center[:, None, :2])
    v_bb = np.einsum("bji,bnj->bni", R, velocities - center_rate[:, None])
    v_bb -= cross_z(yaw_rate[:, None], p_bb)
    hi = p_bb >= p_bb.max(axis=1, keepdims=True) - tolerance
    lo = p_bb <= p_bb.min(axis=1, keepdims=True) + tolerance
    dims_rate = (np.sum(v_bb * hi, axis=1) / hi.sum(axis=1)
                 - np.sum(v_bb * lo, axis=1) / lo.sum(axis=1))
    return center_rate, dims_rate, yaw_rate
