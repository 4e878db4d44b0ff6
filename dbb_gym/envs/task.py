"""The environments' shared engine: B transport tasks, observations, rewards, shield.

:class:`TaskBatch` is what :class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`
(B = 1) and :class:`~dbb_gym.envs.vector_env.DeformableTransportVectorEnv` (B = n) are
thin adapters of. It owns one :class:`~dbb_gym.transport.TransportCore`, draws each
environment's task from that environment's own generator, turns normalised actions into
the core's inputs, and computes observations, rewards and ``info`` (the tables are in the
environment's docstring).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym.control.nominal import errors
from dbb_gym.envs.generator import RandomScenarioGenerator
from dbb_gym.model.dbb import DBBModel, rotation_2d
from dbb_gym.model.identification import identify_model
from dbb_gym.safety.filter import CBFQPFilter, FilterConfig, FilterResult
from dbb_gym.scenarios import PRESET_NAMES, Scenario, preset, scenario_from_dict
from dbb_gym.sim.sheet import GraspLayout, SheetConfig
from dbb_gym.transport import TransportCore

ACTION_MODES = ("dbb", "grippers")
SCENARIO_NAMES = (*PRESET_NAMES, "random")
OBSTACLE_FEATURES = 9  # relative position (3), relative velocity (3), radius, D, valid
BOX_FEATURES = 19  # e_c (2), e_d (3), e_theta (2), d (3), theta (2), c' (2), d' (3), theta' (1), t
#: omega (1/s) of the environments' recovery rows (FilterConfig.recovery_rate).
RECOVERY_RATE = 2.0
#: omega_d (1/s) of the environments' deformation barrier (FilterConfig.dims_barrier_rate).
DIMS_BARRIER_RATE = 0.5
#: The environments' shield keeps d_x, d_y within these fractions of the rest sheet.
DEFORMATION_ENVELOPE = (0.75, 1.3)
#: Least margin D_j - rho_j the environments' shield keeps, as a fraction of the sheet's
#: longer side: the mesh's swing relative to the box model reached 0.046 of it (0.14 m
#: for the 3 m sheet; 0.052 on an earlier build) under the obstacle-seeking adversary
#: (docs/safety.md).
MODEL_ERROR_MARGIN = 0.07


@functools.lru_cache(maxsize=64)
def identified_model(sheet: SheetConfig, grasp: GraspLayout, samples: int = 7,
                     seed: int = 0) -> DBBModel:
    """The paper's identification (O1, S samples), cached per sheet and grasp layout."""
    return identify_model(sheet, grasp, samples, rng=np.random.default_rng(seed)).model


def resolve_scenario(scenario: Any) -> tuple[Scenario, RandomScenarioGenerator | None]:
    """A preset name, ``"random"``, a :class:`Scenario`, a generator or a dict form."""
    if isinstance(scenario, RandomScenarioGenerator):
        return scenario(np.random.default_rng(0)), scenario
    if isinstance(scenario, str):
        if scenario.endswith((".json", ".yaml", ".yml")):
            from dbb_gym.scenarios import load_scenario

            return load_scenario(scenario), None
        if scenario == "random":
            generator = RandomScenarioGenerator()
            return generator(np.random.default_rng(0)), generator
        return preset(scenario), None
    if isinstance(scenario, Scenario):
        return scenario, None
    if isinstance(scenario, dict):
        return scenario_from_dict(scenario), None
    raise ValueError(f"scenario must be one of {SCENARIO_NAMES}, a Scenario, a "
                     f"RandomScenarioGenerator or a dict, got {type(scenario).__name__}")


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the environment's docstring)."""

    progress: float = 10.0
    collision: float = 1.0
    action: float = 0.01
    success: float = 10.0


class TaskBatch:
    """B environments of one kind (see the module docstring).

    Args:
        scenario: preset name, ``"random"``, :class:`Scenario`, generator or dict form.
        num_envs: B.
        action_mode: ``"dbb"`` or ``"grippers"``.
        control_dt: control period (s); ``None``: the scenario's.
        num_obstacles: obstacle slots in the observation (K nearest sensed).
        max_obstacles: obstacle slots in the simulation per environment.
        action_scale: physical value of a normalised ``"dbb"`` action of 1 (m/s^2 and
            rad/s^2); ``None``: ``min(alpha, 1)`` of the scenario's filter. A normalised
            ``"grippers"`` action of 1 is ``action_scale (1.5 + r)`` m/s^2, r the largest
            distance of a gripper from the grasp centroid, so that eq. (9) of any u within
            the bound fits.
        success_tolerance: ``(centre m, dims m, yaw rad)``; ``None``: ``(0.1 L/3,
            0.05 L/3, 2 deg)`` with L the sheet's longer side.
        hold_time: seconds the errors must stay within tolerance to succeed.
        terminate_on_collision: end the episode on a step with cost 1.
        reward: reward weights (a :class:`RewardWeights` or its dict form).
        formation_gain: the robots' formation keeping in ``"dbb"`` mode and in the
            shield's output (1/s^2; :meth:`TransportCore.formation_correction`).
    """

    def __init__(
        self,
        scenario: Any = "static",
        num_envs: int = 1,
        action_mode: str = "dbb",
        control_dt: float | None = None,
        num_obstacles: int = 4,
        max_obstacles: int = 6,
        action_scale: float | None = None,
        success_tolerance: tuple[float, float, float] | None = None,
        hold_time: float = 1.0,
        terminate_on_collision: bool = False,
        reward: RewardWeights | dict[str, float] | None = None,
        formation_gain: float = 1.0,
    ) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        template, self.generator = resolve_scenario(scenario)
        if control_dt is not None:
            template = template.replace(control_dt=float(control_dt))
        varies = self.generator is not None and (self.generator.random_material
                                                 or self.generator.random_grasp)
        if varies and num_envs > 1:
            raise ValueError("random_material and random_grasp need num_envs = 1: a vector env "
                             "shares one simulated sheet")
        self.template = template
        self.num_envs = num_envs
        self.action_mode = action_mode
        self.num_obstacles = int(num_obstacles)
        self.max_obstacles = max(int(max_obstacles), len(template.obstacles))
        self.hold_time = float(hold_time)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.weights = RewardWeights(**reward) if isinstance(reward, dict) else \
            reward or RewardWeights()
        self.formation_gain = float(formation_gain)
        self.core = TransportCore(template, num_envs, seed=0, max_obstacles=self.max_obstacles,
                                  formation_gain=self.formation_gain)
        self.num_grippers = self.core.grasp.num_grippers
        self.length = float(max(template.sheet.size))
        self.speed = float(template.filter.limits.center_speed_max)
        self.yaw_rate_scale = float(template.filter.limits.yaw_rate_max)
        self.scale = float(min(template.filter.alpha, 1.0) if action_scale is None
                           else action_scale)
        rest = template.sheet.rest_positions()[list(self.core.grasp.nodes), :2]
        reach = float(np.max(np.linalg.norm(rest - rest.mean(axis=0), axis=1)))
        self.reach = reach
        # A gripper action of 1 must hold what eq. (9) gives for any |u_i| <= scale, so
        # that safe (shielded) gripper actions are never clipped: |a| <= s (1.5 + reach).
        self.gripper_scale = self.scale * (1.5 + reach)
        self.action_unit = self.scale if action_mode == "dbb" else self.gripper_scale
        if success_tolerance is None:
            success_tolerance = (0.1 * self.length / 3, 0.05 * self.length / 3, np.radians(2))
        self.tolerance = tuple(float(v) for v in success_tolerance)
        self.action_dim = 5 if action_mode == "dbb" else 2 * self.num_grippers
        self.observation_dim = BOX_FEATURES + 4 * self.num_grippers + \
            OBSTACLE_FEATURES * self.num_obstacles
        self.max_steps: int | None = None  # optional cap below the scenarios' durations
        self._potential = np.zeros(num_envs)
        self._held = np.zeros(num_envs)
        self._steps = np.zeros(num_envs, dtype=np.int64)

    # ---------------------------------------------------------------- model and shield
    @property
    def model(self) -> DBBModel:
        """The identified DBB model of the current sheet (O1, S = 7, cached)."""
        sc = self.core.scenario
        return identified_model(sc.sheet, self.core.grasp, sc.identification_samples)

    def filter_config(self, **overrides: Any) -> FilterConfig:
        """The scenario's CBF-QP with the box bound set to the action scale.

        The CBF's braking deceleration is at most the bound, so that what the barrier
        assumes the robots can do is within what the actions allow; the deformation rate
        |d'_x|, |d'_y| is bounded by the speed limit c'^max (an addition to the paper's
        limits, see :class:`~dbb_gym.safety.filter.SafetyLimits`); recovery rows
        (``recovery_rate = RECOVERY_RATE`` unless the scenario sets one) push a box that
        model error carried inside D back out, where the paper's rows are flat; d_x, d_y
        stay within ``DEFORMATION_ENVELOPE`` of the rest sheet through exponential-CBF
        rows (``dims_barrier_rate = DIMS_BARRIER_RATE``), out of the folded states where
        the box model fails; and the relaxation is staged, so that the limit rows give way
        before the CBF rows (docs/safety.md).
        """
        cfg = self.template.filter
        braking = min(cfg.braking or cfg.alpha, self.scale)
        limits = cfg.limits
        if limits.dims_rate_max is None:
            limits = replace(limits, dims_rate_max=limits.center_speed_max)
        # Rotation no faster than what moves the farthest gripper at the speed limit.
        limits = replace(limits, yaw_rate_max=min(limits.yaw_rate_max,
                                                  limits.center_speed_max / self.reach))
        rest = np.asarray(self.template.sheet.size)
        low, high = DEFORMATION_ENVELOPE
        dims_min, dims_max = np.array(limits.dims_min), np.array(limits.dims_max)
        dims_min[:2] = np.maximum(dims_min[:2], low * rest)
        dims_max[:2] = np.minimum(dims_max[:2], high * rest)
        limits = replace(limits, dims_min=tuple(dims_min), dims_max=tuple(dims_max))
        recovery = cfg.recovery_rate if cfg.recovery_rate is not None else RECOVERY_RATE
        dims_rate = cfg.dims_barrier_rate if cfg.dims_barrier_rate is not None \
            else DIMS_BARRIER_RATE
        return replace(cfg, input_bound=(self.scale,) * 5, braking=braking, limits=limits,
                       recovery_rate=recovery, dims_barrier_rate=dims_rate,
                       staged_relaxation=True, **overrides)

    # ---------------------------------------------------------------- reset
    def reset(self, mask: NDArray[np.bool_], rngs: list[np.random.Generator]) -> None:
        """Draw new tasks for the selected environments from their generators."""
        chosen = np.flatnonzero(mask)
        scenarios = []
        for i in chosen:
            rng = rngs[i]
            sc = self.generator(rng) if self.generator is not None else self.template
            if self.generator is not None and self.template.control_dt != sc.control_dt:
                sc = sc.replace(control_dt=self.template.control_dt)
            scenarios.append(sc)
            self.core.rngs[i] = np.random.default_rng(int(rng.integers(2**63 - 1)))
        if self.generator is not None and (self.generator.random_material
                                           or self.generator.random_grasp):
            sheet, grasp = scenarios[0].sheet, scenarios[0].grasp
            if sheet != self.core.scenario.sheet or grasp != self.core.scenario.grasp:
                self.template = self.template.replace(sheet=sheet, grasp=grasp)
                self.core = TransportCore(self.template, self.num_envs, seed=0,
                                          max_obstacles=self.max_obstacles,
                                          formation_gain=self.formation_gain)
        self.core.reset(mask, scenarios)
        self._potential[mask] = self._potentials()[mask]
        self._held[mask] = 0.0
        self._steps[mask] = 0

    # ---------------------------------------------------------------- actions
    def check_actions(self, actions: Any) -> NDArray[np.float64]:
        """Validate normalised actions ``(B, action_dim)``; values outside [-1, 1] clip."""
        a = np.asarray(actions)
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"action must be a floating-point array, got dtype {a.dtype}")
        want = (self.num_envs, self.action_dim)
        if a.shape != want and not (self.num_envs == 1 and a.shape == want[1:]):
            raise ValueError(f"action must have shape {want[1:] if self.num_envs == 1 else want}"
                             f", got {a.shape}")
        a = a.reshape(want).astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError("action must be finite (no NaN or inf)")
        return np.clip(a, -1.0, 1.0)

    def gripper_map(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Eq. (9) as an affine map: gripper accelerations ``= G u + f``.

        Returns ``G (B, 2N, 5)`` and ``f (B, 2N)`` at the current state.
        """
        b = self.num_envs
        f = self.core.gripper_accelerations(np.zeros((b, 5))).reshape(b, -1)
        G = np.empty((b, f.shape[1], 5))
        for k in range(5):
            e = np.zeros((b, 5))
            e[:, k] = 1.0
            G[:, :, k] = self.core.gripper_accelerations(e).reshape(b, -1) - f
        return G, f

    def shield_distances(self) -> NDArray[np.float64]:
        """``(B, K)`` safety distances the shield keeps: ``max(D_j, rho_j + m L)``.

        m = ``MODEL_ERROR_MARGIN`` and L the sheet's longer side: where a scenario leaves
        less than m L between an obstacle's radius and its D, the shield keeps m L, the
        measured swing of the mesh about the box model plus a reserve.
        """
        core = self.core
        return np.maximum(core.safety_distances, core.radii + MODEL_ERROR_MARGIN * self.length)

    def shield(
        self, actions: NDArray[np.float64], shield: CBFQPFilter, residual: str = "drop"
    ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """Filter normalised actions through the CBF-QP; returns safe normalised actions.

        In ``"grippers"`` mode the joint gripper action a is projected on u by least
        squares through eq. (9) (``u = G^+ (a - f)``), filtered, and mapped back:
        ``residual="drop"`` returns ``G u_safe + f`` (only motion the DBB model describes,
        which the certificate covers); ``"keep"`` returns ``a + G (u_safe - u)`` (the part
        of a that u cannot express passes through unfiltered).
        """
        core, dt = self.core, self.core.dt
        pos, vel, sensed = core.obstacle_states()
        D = self.shield_distances()
        if self.action_mode == "dbb":
            u_n = actions * self.scale
            u, results = shield(core.state, pos, vel, D, u_n, dt, sensed)
            return np.clip(u / self.scale, -1.0, 1.0), results
        G, f = self.gripper_map()
        a = actions * self.gripper_scale
        u_n = np.einsum("bij,bj->bi", np.linalg.pinv(G), a - f)
        u_n = np.clip(u_n, -self.scale, self.scale)
        u, results = shield(core.state, pos, vel, D, u_n, dt, sensed)
        if residual == "drop":
            safe = np.einsum("bij,bj->bi", G, u) + f
        else:
            safe = a + np.einsum("bij,bj->bi", G, u - u_n)
        return np.clip(safe / self.gripper_scale, -1.0, 1.0), results

    # ---------------------------------------------------------------- step
    def step(self, actions: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_],
                                                           NDArray[np.bool_]]:
        """Apply validated normalised actions; returns reward, terminated, truncated."""
        a = actions * self.action_unit
        if self.action_mode == "dbb":
            self.core.step(a)
        else:
            self.core.step_grippers(a.reshape(self.num_envs, self.num_grippers, 2))
        self._steps += 1
        clearance, margin = self.core.clearances()
        cost = (clearance < 0.0).astype(np.float64)
        potential = self._potentials()
        progress = self.weights.progress * (self._potential - potential)
        self._potential = potential
        e_c, e_d, e_theta = self.errors()
        inside = (e_c < self.tolerance[0]) & (e_d < self.tolerance[1]) & \
            (np.abs(e_theta) < self.tolerance[2])
        self._held = np.where(inside, self._held + self.core.dt, 0.0)
        success = self._held >= self.hold_time - 1e-9
        diverged = self.core.sim.diverged.copy()
        collided = self.terminate_on_collision & (cost > 0)
        terminated = (success | collided) & ~diverged
        horizon = np.array([int(round(sc.duration / self.core.dt)) for sc in self.core.scenarios])
        if self.max_steps is not None:
            horizon = np.minimum(horizon, self.max_steps)
        truncated = ((self._steps >= horizon) | diverged) & ~terminated
        self.last = {
            "reward_progress": progress,
            "reward_collision": -self.weights.collision * cost,
            "reward_action": -self.weights.action * np.mean(actions**2, axis=1),
            "reward_success": self.weights.success * success,
            "cost": cost,
            "is_success": success,
            "diverged": diverged,
            "clearance": clearance,
            "margin": margin,
        }
        reward = sum(self.last[k] for k in ("reward_progress", "reward_collision",
                                            "reward_action", "reward_success"))
        return np.nan_to_num(reward), terminated, truncated

    def errors(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``|e_c|`` (m), ``max |e_d|`` over x, y (m) and e_theta (rad), each ``(B,)``."""
        e_c, e_d, e_theta = errors(self.core.state, self.core.targets)
        return np.linalg.norm(e_c, axis=1), np.max(np.abs(e_d[:, :2]), axis=1), e_theta

    def _potentials(self) -> NDArray[np.float64]:
        e_c, e_d, e_theta = errors(self.core.state, self.core.targets)
        return (np.linalg.norm(e_c, axis=1) + np.linalg.norm(e_d[:, :2], axis=1)) / self.length \
            + np.abs(e_theta) / np.pi

    def infos(self, after_step: bool = True) -> dict[str, Any]:
        """Every environment's ``info`` as a dict of ``(B,)`` arrays (keys in the env docs)."""
        e_c, e_d, e_theta = self.errors()
        # After a step the state is the one the step measured: reuse its clearances.
        clearance, margin = (self.last["clearance"], self.last["margin"]) if after_step \
            else self.core.clearances()
        out: dict[str, Any] = {
            "min_clearance": clearance,
            "min_safety_margin": margin,
            "errors": {"center": e_c, "dims": e_d, "yaw": np.abs(e_theta)},
            "time": self.core.time.copy(),
        }
        if after_step:
            last = self.last
            out.update({k: last[k] for k in ("reward_progress", "reward_collision",
                                              "reward_action", "reward_success", "cost")})
            out["is_success"] = last["is_success"]
            out["sim_diverged"] = last["diverged"]
        else:
            b = self.num_envs
            out.update({"cost": (clearance < 0.0).astype(np.float64),
                        "is_success": np.zeros(b, bool), "sim_diverged": np.zeros(b, bool)})
        return out

    def info(self, i: int, after_step: bool = True) -> dict[str, Any]:
        """Environment i's ``info`` dict (plain Python numbers)."""
        return select(self.infos(after_step), i)

    # ---------------------------------------------------------------- observation
    def observation_parts(self) -> dict[str, NDArray[np.float32]]:
        """The observation's parts, scaled to O(1) (table in the environment docstring)."""
        core, L, V, W = self.core, self.length, self.speed, self.yaw_rate_scale
        st, b = core.state, self.num_envs
        R = rotation_2d(st.yaw)
        to_bb = lambda v: np.einsum("bji,b...j->b...i", R, v)  # noqa: E731  R^T v
        e_c, e_d, e_theta = errors(st, core.targets)
        box = np.concatenate([
            to_bb(e_c) / L, e_d / L, np.sin(e_theta)[:, None], np.cos(e_theta)[:, None],
            st.dims / L, np.sin(st.yaw)[:, None], np.cos(st.yaw)[:, None],
            to_bb(st.center_rate[:, :2]) / V, st.dims_rate / V, st.yaw_rate[:, None] / W,
            (self._steps * core.dt / np.array([sc.duration for sc in core.scenarios]))[:, None],
        ], axis=1)
        p_bb = to_bb(core._grippers_measured - st.center[:, None, :2]) / L
        v_bb = to_bb(core.sim.gripper_velocities) / V
        grippers = np.concatenate([p_bb, v_bb], axis=2).reshape(b, -1)
        pos, vel, sensed = core.obstacle_states()
        rel = pos - st.center[:, None, :]
        feats = self.obstacle_features(pos, vel)
        k = self.num_obstacles
        distance = np.where(sensed, np.linalg.norm(rel, axis=2), np.inf)
        if distance.shape[1] < k:  # fewer slots than observed obstacles: pad
            pad = k - distance.shape[1]
            distance = np.pad(distance, ((0, 0), (0, pad)), constant_values=np.inf)
            feats = np.pad(feats, ((0, 0), (0, pad), (0, 0)))
        order = np.argsort(distance, axis=1)[:, :k]
        obstacles = np.take_along_axis(feats, order[..., None], axis=1)
        obstacles[~np.isfinite(np.take_along_axis(distance, order, axis=1))] = 0.0
        return {"box": box.astype(np.float32), "grippers": grippers.astype(np.float32),
                "obstacles": obstacles.reshape(b, -1).astype(np.float32)}

    def obstacle_features(self, pos: NDArray[np.float64], vel: NDArray[np.float64]
                          ) -> NDArray[np.float64]:
        """The 9 observation features of every obstacle slot, ``(B, K_slots, 9)``."""
        core, L, V = self.core, self.length, self.speed
        st, b = core.state, self.num_envs
        R = rotation_2d(st.yaw)
        rel = pos - st.center[:, None, :]
        rel_v = vel - np.concatenate([st.center_rate[:, None, :2], np.zeros((b, 1, 1))], axis=2)
        rng = self.template.sensing_range
        return np.concatenate([
            np.einsum("bji,bkj->bki", R, rel[..., :2]) / rng, rel[..., 2:] / rng,
            np.einsum("bji,bkj->bki", R, rel_v[..., :2]) / V, rel_v[..., 2:] / V,
            core.radii[..., None] / L, core.safety_distances[..., None] / L,
            np.ones_like(core.radii)[..., None],
        ], axis=2)

    def observation(self) -> NDArray[np.float32]:
        """Flat observation ``(B, observation_dim)``, clipped to [-OBS_LIMIT, OBS_LIMIT]."""
        parts = self.observation_parts()
        flat = np.concatenate([parts["box"], parts["grippers"], parts["obstacles"]], axis=1)
        return np.clip(np.nan_to_num(flat), -OBS_LIMIT, OBS_LIMIT).astype(np.float32)


OBS_LIMIT = 100.0



def select(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Entry i of a dict of arrays (nested dicts too), as plain Python values."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if isinstance(value, dict):
            out[key] = select(value, i)
        else:
            item = np.asarray(value)[i]
            out[key] = item.item() if item.ndim == 0 else item
    return out
