"""The task batch: B transport tasks with their observations, rewards and episodes.

:class:`TaskBatch` is what every face is a thin adapter of: the Gymnasium env (B = 1), the
native vector env (B = n), the PettingZoo env and the shared-parameter VecEnv. It owns one
:class:`~dbb_gym.engine.plant.TransportCore`, draws each environment's task from that
environment's own generator, applies normalised actions (filtered by its
:class:`~dbb_gym.engine.shield.Shield`, if one is attached), and computes observations
(written by the :class:`~dbb_gym.engine.layout.ObservationLayout`), rewards, episode ends
and ``info`` (the tables are in the Gymnasium env's docstring) from one
:class:`~dbb_gym.engine.snapshot.StepSnapshot` per state.
"""

from __future__ import annotations

import functools
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.engine.config import ACTION_MODES, RewardWeights, TaskConfig
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.engine.layout import ObservationLayout
from dbb_gym.engine.plant import TransportCore
from dbb_gym.engine.shield import deformation_limits
from dbb_gym.engine.snapshot import StepSnapshot
from dbb_gym.model.dbb import DBBModel
from dbb_gym.model.identification import identify_model
from dbb_gym.scenarios import PRESET_NAMES, Scenario, preset, scenario_from_dict
from dbb_gym.sim.kernels import announce_first_compile
from dbb_gym.sim.sheet import GraspLayout, SheetConfig, grasp_reach


class TaskShield(Protocol):
    """What the task needs of its shield (:class:`dbb_gym.engine.shield.Shield`)."""

    def certify(self, actions: NDArray[np.float64], dtype: Any) -> NDArray[np.float64]:
        """The safe actions for the proposed ``actions`` (normalised), rounded to ``dtype``."""
        ...

    def reset(self, env_indices: Any = None) -> None:
        """Start the given environments' (default: all) episodes afresh."""
        ...


SCENARIO_NAMES = (*PRESET_NAMES, "random")
#: m: how far past a deformation limit the ``overstretch`` / ``fold`` costs start: the
#: shield's exponential barrier holds a limit to within the discretisation of one control
#: period (a few micrometres; measured in tests/test_certificate.py), well inside this.
LIMIT_TOLERANCE = 1e-3
#: The cost terms of ``info["costs"]`` (each 0 or 1 per step; the env docstring).
COST_TERMS = ("collision", "inside_d", "overstretch", "fold")
#: The reward's terms, each in ``info`` as ``reward_<term>`` (the env docstring).
REWARD_TERMS = ("reward_progress", "reward_collision", "reward_action", "reward_success",
                "reward_precision", "reward_correction")

__all__ = ["ACTION_MODES", "COST_TERMS", "REWARD_TERMS", "SCENARIO_NAMES", "RewardWeights",
           "TaskBatch", "identified_model", "resolve_scenario", "select"]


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
        if scenario not in SCENARIO_NAMES:
            raise ValueError(f"scenario must be one of {SCENARIO_NAMES} or a .json / .yaml "
                             f"scenario file, got {scenario!r}")
        return preset(scenario), None
    if isinstance(scenario, Scenario):
        return scenario, None
    if isinstance(scenario, dict):
        return scenario_from_dict(scenario), None
    raise ValueError(f"scenario must be one of {SCENARIO_NAMES}, a Scenario, a "
                     f"RandomScenarioGenerator or a dict, got {type(scenario).__name__}")


class TaskBatch:
    """B environments of one kind (see the module docstring).

    Args:
        config: the task arguments (:class:`~dbb_gym.engine.config.TaskConfig`); or give
            them as keyword arguments.
        num_envs: B.

    A normalised ``"dbb"`` action of 1 is ``action_scale``; a normalised ``"grippers"``
    action of 1 is ``action_scale (1.5 + r)`` m/s^2, r the largest distance of a gripper
    from the grasp centroid, so that eq. (9) of any u within the bound fits.
    """

    def __init__(self, config: TaskConfig | None = None, num_envs: int = 1,
                 **kwargs: Any) -> None:
        if config is None:
            config = TaskConfig.of(**kwargs)
        elif kwargs:
            config = config.replace(**kwargs)
        num_envs = check.integer_at_least("num_envs", num_envs, 1)
        announce_first_compile()  # one line on stderr if the kernels are not compiled yet
        self.config = config
        template, self.generator = resolve_scenario(config.scenario)
        sizes = None if self.generator is None else self.generator.team_sizes
        if sizes is not None and len(sizes) > 1:
            raise ValueError(
                f"scenario: the generator draws teams of {list(sizes)} grippers, but an "
                "environment's spaces fix its team: give each environment one size (e.g. "
                "RandomScenarioGenerator(team_sizes=(3,))); evaluation sets of several sizes "
                "come from dbb_gym.evaluation.evaluation_scenarios(team_sizes=...)")
        if config.control_dt is not None:
            template = template.replace(control_dt=config.control_dt)
        # Random material or grasp: each reset may give an environment a new sheet.
        self.varies_sheet = self.generator is not None and (self.generator.random_material
                                                            or self.generator.random_grasp)
        self.template = template
        self.num_envs = num_envs
        self.action_mode = config.action_mode
        self.num_obstacles = config.num_obstacles
        self.max_obstacles = max(config.max_obstacles, len(template.obstacles))
        self.hold_time = config.hold_time
        self.terminate_on_collision = config.terminate_on_collision
        self.weights = config.reward_weights
        self.formation_gain = config.formation_gain
        self.core = TransportCore(template, num_envs, seed=0, max_obstacles=self.max_obstacles,
                                  formation_gain=self.formation_gain)
        self.num_grippers = self.core.grasp.num_grippers
        self.length = float(max(template.sheet.size))
        self.speed = float(template.filter.limits.center_speed_max)
        self.yaw_rate_scale = float(template.filter.limits.yaw_rate_max)
        self.scale = float(min(template.filter.alpha, 1.0) if config.action_scale is None
                           else config.action_scale)
        self.reach = grasp_reach(template.sheet, self.core.grasp)
        if self.generator is not None and self.generator.random_grasp:
            self.reach = max(self.reach, self.generator.largest_reach())
        # A gripper action of 1 must hold what eq. (9) gives for any |u_i| <= scale, so
        # that safe (shielded) gripper actions are never clipped: |a| <= s (1.5 + reach).
        self.gripper_scale = self.scale * (1.5 + self.reach)
        self.action_unit = self.scale if self.action_mode == "dbb" else self.gripper_scale
        tolerance = config.success_tolerance
        if tolerance is None:
            tolerance = (0.1 * self.length / 3, 0.05 * self.length / 3, np.radians(2))
        self.tolerance = tuple(float(v) for v in tolerance)
        self.action_dim = 5 if self.action_mode == "dbb" else 2 * self.num_grippers
        self.layout = ObservationLayout(
            self.num_grippers, self.num_obstacles, self.length, self.speed,
            self.yaw_rate_scale, float(template.sensing_range),
            self.action_dim if config.observe_correction else 0, config.agent_sensing)
        self.observation_dim = self.layout.size
        self.dims_limits = deformation_limits(template)  # d^min, d^max of info["costs"]
        self.shield: TaskShield | None = None  # filters what step() applies (attach_shield)
        self._models: list[DBBModel | None] = [None] * num_envs  # identified on first use
        self._snapshot: StepSnapshot | None = None
        self._potential = np.zeros(num_envs)
        self._held = np.zeros(num_envs)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._horizon = np.zeros(num_envs, dtype=np.int64)
        self._duration = np.ones(num_envs)  # each task's duration (s), set at reset
        # The last applied (normalised) action and the shield's change to it (safe - proposed)
        self.applied = np.zeros((num_envs, self.action_dim))
        self.correction = np.zeros((num_envs, self.action_dim))
        self.last: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_snapshot"] = None  # derived; rebuilt on demand
        return state

    # ---------------------------------------------------------------- model and shield
    @property
    def model(self) -> DBBModel:
        """The identified DBB model of environment 0's sheet (O1, S = 7, cached)."""
        return self.models[0]

    @property
    def models(self) -> list[DBBModel]:
        """Each environment's identified DBB model (O1, S = 7, cached per sheet and grasp)."""
        models = self._models
        for i, model in enumerate(models):
            if model is None:
                sc = self.core.scenarios[i]
                models[i] = identified_model(sc.sheet, sc.grasp_layout(),
                                             sc.identification_samples)
        return models  # type: ignore[return-value]

    def attach_shield(self, shield: TaskShield) -> None:
        """Filter every action this task applies through ``shield`` from now on.

        A task takes one shield: a second is refused. The task resets the shield's
        environments with its own (:meth:`reset`).
        """
        if self.shield is not None and self.shield is not shield:
            raise ValueError(f"this task is already shielded by a {type(self.shield).__name__}:"
                             " a task takes one shield (wrap the environment once)")
        self.shield = shield

    @property
    def snapshot(self) -> StepSnapshot:
        """What the current state implies (obstacles, sensing, errors, eq. 9), cached."""
        if self._snapshot is None:
            self._snapshot = StepSnapshot(self.core)
        return self._snapshot

    # ---------------------------------------------------------------- reset
    def _check_given(self, given: Any, count: int) -> list[Scenario]:
        """``options["scenarios"]`` checked: ``count`` scenarios the template's model fits."""
        if isinstance(given, Scenario) or not isinstance(given, (list, tuple)):
            raise ValueError("options['scenarios'] must be a list of Scenario, one per "
                             f"environment reset, got {type(given).__name__}")
        if len(given) != count:
            raise ValueError(f"options['scenarios']: need {count} (one per environment "
                             f"reset), got {len(given)}")
        t = self.template
        for n, sc in enumerate(given):
            if not isinstance(sc, Scenario):
                raise ValueError(f"options['scenarios'][{n}] must be a Scenario, got "
                                 f"{type(sc).__name__}")
            if (sc.sheet, sc.grasp) != (t.sheet, t.grasp) and not self.varies_sheet:
                raise ValueError(f"options['scenarios'][{n}]: its sheet and grasp must be "
                                 "the environment's scenario's (the identified model is "
                                 "that sheet's)")
            if sc.sensing_range != t.sensing_range:
                raise ValueError(f"options['scenarios'][{n}]: sensing_range must be the "
                                 f"environment's ({t.sensing_range} m), got "
                                 f"{sc.sensing_range}")
            if len(sc.obstacles) > self.core.obstacles.max_obstacles:
                raise ValueError(f"options['scenarios'][{n}] has {len(sc.obstacles)} "
                                 f"obstacles, at most {self.core.obstacles.max_obstacles} "
                                 "fit (max_obstacles)")
        return [sc.replace(control_dt=t.control_dt) for sc in given]

    def reset(self, mask: NDArray[np.bool_], rngs: list[np.random.Generator],
              given: list[Scenario] | None = None) -> None:
        """Draw new tasks for the selected environments from their generators.

        ``given``: the selected environments' tasks instead, one each, in order (each with
        the template's sheet, grasp and control period: the identified model is the
        template's; its control period is the environment's).
        """
        chosen = np.flatnonzero(mask)
        if given is not None:
            given = self._check_given(given, len(chosen))
        scenarios = []
        for n, i in enumerate(chosen):
            rng = rngs[i]
            if given is not None:
                sc = given[n]
            else:
                sc = self.generator(rng) if self.generator is not None else self.template
            if self.template.control_dt != sc.control_dt:
                sc = sc.replace(control_dt=self.template.control_dt)
            scenarios.append(sc)
            self.core.rngs[i] = np.random.default_rng(int(rng.integers(2**63 - 1)))
        self.core.reset(mask, scenarios)
        if self.varies_sheet:
            for i in chosen:
                self._models[i] = None
        self._snapshot = None
        self._potential[mask] = self._potentials()[mask]
        self._held[mask] = 0.0
        self._steps[mask] = 0
        # new arrays: earlier infos hold views of the old ones
        self.applied = np.where(mask[:, None], 0.0, self.applied)
        self.correction = np.where(mask[:, None], 0.0, self.correction)
        horizon = np.array([int(round(self.core.scenarios[i].duration / self.core.dt))
                            for i in chosen], dtype=np.int64)
        if self.config.max_episode_steps is not None:
            horizon = np.minimum(horizon, self.config.max_episode_steps)
        self._horizon[chosen] = horizon
        self._duration[chosen] = [self.core.scenarios[i].duration for i in chosen]
        if self.shield is not None:  # after the sheets and models: the new episodes'
            self.shield.reset(chosen)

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
        return self.snapshot.gripper_map

    # ---------------------------------------------------------------- step
    def step(self, actions: NDArray[np.float64], dtype: Any = np.float64,
             env_mask: NDArray[np.bool_] | None = None
             ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Apply validated normalised actions; returns reward, terminated, truncated.

        With a shield attached (:meth:`attach_shield`) the actions are filtered here, where
        they are applied; ``dtype`` is that of the action as the face received it (the
        safe action is rounded to it). ``env_mask``: ``(B,)`` the environments that step
        (default all); the others keep their state and episode (reward 0, not ended, an
        applied action of 0), as a next-step autoreset needs.
        """
        moving = np.ones(self.num_envs, bool) if env_mask is None else \
            np.asarray(env_mask, bool)
        proposed = actions
        if self.shield is not None:
            actions = self.shield.certify(actions, dtype)
            if env_mask is not None:  # what it saw of a step that did not happen
                self.shield.reset(np.flatnonzero(~moving))
        if env_mask is not None:
            actions = np.where(moving[:, None], actions, 0.0)
            proposed = np.where(moving[:, None], proposed, 0.0)
        self.applied = actions
        self.correction = actions - proposed
        a = actions * self.action_unit
        if self.action_mode == "dbb":
            self.core.step(a, env_mask)
        else:
            self.core.step_grippers(a.reshape(self.num_envs, self.num_grippers, 2), env_mask)
        self._snapshot = None
        self._steps += moving
        snap = self.snapshot
        costs = self._costs()
        cost = costs["collision"]
        potential = self._potentials()
        progress = self.weights.progress * (self._potential - potential)
        self._potential = potential
        e_c, e_d, e_theta = snap.error_norms
        inside = (e_c < self.tolerance[0]) & (e_d < self.tolerance[1]) & \
            (np.abs(e_theta) < self.tolerance[2])
        self._held = np.where(moving, np.where(inside, self._held + self.core.dt, 0.0),
                              self._held)
        success = (self._held >= self.hold_time - 1e-9) & moving
        diverged = self.core.sim.diverged.copy()
        collided = self.terminate_on_collision & (cost > 0) & moving
        terminated = (success | collided) & ~diverged
        truncated = ((self._steps >= self._horizon) | diverged) & ~terminated & moving
        within = np.zeros(self.num_envs)  # share of the error terms within tolerance
        if self.weights.precision != 0.0:
            within = ((e_c < self.tolerance[0]).astype(np.float64) + (e_d < self.tolerance[1])
                      + (np.abs(e_theta) < self.tolerance[2])) / 3.0
        self.last = {
            "reward_progress": progress,
            "reward_collision": -self.weights.collision * cost,
            "reward_action": -self.weights.action * np.mean(actions**2, axis=1),
            "reward_success": self.weights.success * success,
            "reward_precision": self.weights.precision * within,
            "reward_correction": -self.weights.correction * np.mean(self.correction**2, axis=1),
            "cost": cost,
            "costs": costs,
            "is_success": success,
            "diverged": diverged,
        }
        if env_mask is not None:  # no reward for a step not taken
            for key in REWARD_TERMS:
                self.last[key] = np.where(moving, self.last[key], 0.0)
        reward: NDArray[np.float64] = np.sum([self.last[k] for k in REWARD_TERMS], axis=0)
        if not np.isfinite(reward).all():
            reward = np.nan_to_num(reward)
        return reward, terminated, truncated

    def _costs(self) -> dict[str, NDArray[np.float64]]:
        """``info["costs"]``: each :data:`COST_TERMS` term, 1.0 where it holds, ``(B,)``.

        ``collision``: a mesh node inside an obstacle (``cost``); ``inside_d``: a mesh node
        inside some safety distance D_j (``min_safety_margin < 0``); ``overstretch`` /
        ``fold``: the grasp's spread (in the sheet's units, what the shield's d_x, d_y rows
        hold: :attr:`~dbb_gym.engine.snapshot.StepSnapshot.grasp_envelope`) beyond
        :attr:`dims_limits` by more than :data:`LIMIT_TOLERANCE`, so that a sheet the
        shield holds at a limit costs nothing.
        """
        clearance, margin = self.snapshot.clearances
        dims = self.snapshot.grasp_envelope.dims
        low, high = self.dims_limits
        return {"collision": (clearance < 0.0).astype(np.float64),
                "inside_d": (margin < 0.0).astype(np.float64),
                "overstretch": np.any(dims > high[:2] + LIMIT_TOLERANCE,
                                      axis=1).astype(np.float64),
                "fold": np.any(dims < low[:2] - LIMIT_TOLERANCE, axis=1).astype(np.float64)}

    def errors(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``|e_c|`` (m), ``max |e_d|`` over x, y (m) and e_theta (rad), each ``(B,)``."""
        return self.snapshot.error_norms

    def _potentials(self) -> NDArray[np.float64]:
        e_c, e_d, e_theta = self.snapshot.errors
        return (np.linalg.norm(e_c, axis=1) + np.linalg.norm(e_d[:, :2], axis=1)) / self.length \
            + np.abs(e_theta) / np.pi

    def infos(self, after_step: bool = True) -> dict[str, Any]:
        """Every environment's ``info`` as a dict of ``(B,)`` arrays (keys in the env docs)."""
        snap = self.snapshot
        e_c, e_d, e_theta = snap.error_norms
        clearance, margin = snap.clearances
        out: dict[str, Any] = {
            "min_clearance": clearance,
            "min_safety_margin": margin,
            "errors": {"center": e_c, "dims": e_d, "yaw": np.abs(e_theta)},
            "time": self.core.time.copy(),
        }
        if after_step:
            last = self.last
            out.update({k: last[k] for k in (*REWARD_TERMS, "cost", "costs")})
            out["applied_action"] = self.applied
            out["is_success"] = last["is_success"]
            out["sim_diverged"] = last["diverged"]
        else:
            b = self.num_envs
            costs = self._costs()
            out.update({"cost": costs["collision"], "costs": costs,
                        "is_success": np.zeros(b, bool), "sim_diverged": np.zeros(b, bool)})
        return out

    def info(self, i: int, after_step: bool = True) -> dict[str, Any]:
        """Environment i's ``info`` dict (numpy scalars and arrays)."""
        return select(self.infos(after_step), i)

    # ---------------------------------------------------------------- observation
    def elapsed_fraction(self) -> NDArray[np.float64]:
        """The observation's time feature (``TaskConfig.time_feature``), ``(B,)``."""
        kind = self.config.time_feature
        if kind == "none":
            return np.zeros(self.num_envs)
        limit = self._duration if kind == "scenario" else self._horizon * self.core.dt
        return self._steps * self.core.dt / limit

    def observation(self) -> NDArray[np.float32]:
        """Flat observation ``(B, observation_dim)`` (:meth:`ObservationLayout.flat`)."""
        return self.layout.flat(self.snapshot, self.elapsed_fraction(), self.correction)

    def observation_parts(self) -> dict[str, NDArray[np.float32]]:
        """The observation's parts (:meth:`ObservationLayout.parts`)."""
        return self.layout.parts(self.snapshot, self.elapsed_fraction(), self.correction)

    def agent_observations(self, agent_id: bool = False) -> NDArray[np.float32]:
        """PettingZoo agent observations ``(B, N, dim)`` (:meth:`ObservationLayout.agents`)."""
        return self.layout.agents(self.snapshot, self.elapsed_fraction(), self.correction,
                                  agent_id)


def select(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Entry i of a dict of arrays (nested dicts too), as numpy scalars and arrays.

    Numpy scalars carry a dtype, which array readers (TorchRL's info readers) need;
    ``np.float64`` is a Python ``float`` too, ``bool(...)`` / ``int(...)`` give the others.
    """
    out: dict[str, Any] = {}
    for key, value in infos.items():
        out[key] = select(value, i) if isinstance(value, dict) else np.asarray(value)[i]
    return out
