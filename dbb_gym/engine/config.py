"""The arguments every face of the task shares, validated once.

The Gymnasium env, the vector env, the PettingZoo env and the shared-parameter VecEnv take
the same task arguments; each passes them to :class:`TaskConfig`, which checks every one
(the message names the argument and its allowed range) and is the only place they are
declared. Face-specific arguments (``render_mode``, ``observation_mode``, ``agent_id``, the
number of environments) stay with the faces.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from dbb_gym import _validation as check
from dbb_gym.scenarios import control_period

ACTION_MODES = ("dbb", "grippers")
#: What the observation's time feature divides the elapsed time by (:class:`TaskConfig`).
TIME_FEATURES = ("scenario", "episode", "none")
#: Whose detections a gripper uses: its own, or every gripper's (broadcast in the team).
#: ``TaskConfig.agent_sensing`` and ``DecentralisedShield(sensing=...)``.
SENSING = ("own", "shared")


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the environment's docstring).

    ``precision`` (default 0, off) pays, per step, the fraction of the three error terms
    (centre, dims, yaw) inside the success tolerance; ``correction`` (default 0, off)
    charges the mean squared change the shield made to the action (normalised units).
    """

    progress: float = 10.0
    collision: float = 1.0
    action: float = 0.01
    success: float = 10.0
    precision: float = 0.0
    correction: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = check.number(f"reward_weights.{f.name}", getattr(self, f.name))
            if value != value or abs(value) == float("inf"):
                raise ValueError(f"reward_weights.{f.name} must be finite, got {value!r}")
            object.__setattr__(self, f.name, value)

    @classmethod
    def of(cls, value: RewardWeights | dict[str, float] | None) -> RewardWeights:
        """A :class:`RewardWeights`, its dict form (missing terms keep their default) or None."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise ValueError(f"reward_weights: unknown term(s) {unknown}; the terms are "
                                 f"{sorted(names)}")
            return cls(**value)
        raise ValueError("reward_weights must be a RewardWeights, a dict of term weights or "
                         f"None, got {type(value).__name__}")


#: The robots' formation keeping (1/s^2) of the environments and of ``dbb-gym reproduce``
#: (:meth:`~dbb_gym.engine.plant.TransportCore.formation_correction`; docs/design.md §11).
FORMATION_GAIN = 1.0


@dataclass(frozen=True)
class TaskConfig:
    """The task arguments shared by every face (each checked on construction).

    Attributes:
        scenario: preset name (``"static"``, ``"dynamic"``, ``"realistic"``), ``"random"``,
            a :class:`~dbb_gym.scenarios.Scenario`, a
            :class:`~dbb_gym.engine.generator.RandomScenarioGenerator`, a dict form or a
            ``.json`` / ``.yaml`` path.
        action_mode: ``"dbb"`` (u of eq. 18) or ``"grippers"`` (one planar acceleration
            per gripper).
        control_dt: control period (s, within
            :data:`~dbb_gym.scenarios.CONTROL_DT_RANGE`, 0.001-0.2); ``None``: the
            scenario's.
        num_obstacles: obstacle slots in the observation (the K nearest sensed), >= 0.
        max_obstacles: obstacle slots in the simulation per environment, >= 0 (raised to
            the scenario's own count).
        action_scale: physical value (m/s^2, rad/s^2, > 0) of a normalised ``"dbb"`` action
            of 1; ``None``: ``min(alpha, 1)`` of the scenario's filter.
        success_tolerance: ``(centre m, dims m, yaw rad)``, each > 0; ``None``:
            ``(0.1 L/3, 0.05 L/3, 2 deg)``, L the sheet's longer side.
        hold_time: seconds (>= 0) the errors must stay within tolerance to succeed.
        terminate_on_collision: end the episode on a step with cost 1.
        reward_weights: :class:`RewardWeights` or its dict form.
        formation_gain: the robots' formation keeping (1/s^2, >= 0; 0 = off as in the
            paper; :meth:`~dbb_gym.engine.plant.TransportCore.formation_correction`).
        max_episode_steps: truncate episodes after this many steps (>= 1) when that comes
            before the scenario's duration; ``None``: the duration. The one truncation of
            the engine (``max_cycles`` of the PettingZoo env is this argument).
        time_feature: the observation's elapsed-time feature divided by the scenario's
            duration (``"scenario"``), by the episode's own limit (``"episode"``: the
            duration or ``max_episode_steps``, whichever ends it, so the feature spans
            [0, 1] whatever the horizon, the default), or left at 0 (``"none"``).
        observe_correction: append the shield's last correction (safe minus proposed
            action, normalised units, 0 when unshielded or after a reset) to the
            observation (:class:`~dbb_gym.engine.layout.ObservationLayout`), so that a
            policy can see what the shield did to its previous action.
        agent_sensing: the obstacle slots of a PettingZoo agent's observation: the K
            nearest among the obstacles within its own gripper's sensing range
            (``"own"``), or among those within any gripper's range (``"shared"``: the
            grippers broadcast their detections as they broadcast the box state, so every
            agent sees the flat observation's slots). :data:`SENSING`.
    """

    scenario: Any = "static"
    action_mode: str = "dbb"
    control_dt: float | None = None
    num_obstacles: int = 4
    max_obstacles: int = 6
    action_scale: float | None = None
    success_tolerance: tuple[float, float, float] | None = None
    hold_time: float = 1.0
    terminate_on_collision: bool = False
    reward_weights: RewardWeights = field(default_factory=RewardWeights)
    formation_gain: float = FORMATION_GAIN
    max_episode_steps: int | None = None
    time_feature: str = "episode"
    observe_correction: bool = False
    agent_sensing: str = "own"

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        check.one_of("action_mode", self.action_mode, ACTION_MODES)
        if self.control_dt is not None:
            put("control_dt", control_period("control_dt", self.control_dt))
        put("num_obstacles", check.integer_at_least("num_obstacles", self.num_obstacles, 0))
        put("max_obstacles", check.integer_at_least("max_obstacles", self.max_obstacles, 0))
        if self.action_scale is not None:
            put("action_scale", check.positive("action_scale", self.action_scale))
        if self.success_tolerance is not None:
            tol = self.success_tolerance
            if isinstance(tol, (str, bytes)) or not hasattr(tol, "__len__") or len(tol) != 3:
                raise ValueError("success_tolerance must be (centre m, dims m, yaw rad), three "
                                 f"numbers > 0, got {tol!r}")
            put("success_tolerance", tuple(check.positive(f"success_tolerance[{i}]", v)
                                           for i, v in enumerate(tol)))
        put("hold_time", check.non_negative("hold_time", self.hold_time))
        check.boolean("terminate_on_collision", self.terminate_on_collision)
        put("reward_weights", RewardWeights.of(self.reward_weights))
        put("formation_gain", check.non_negative("formation_gain", self.formation_gain))
        if self.max_episode_steps is not None:
            put("max_episode_steps",
                check.integer_at_least("max_episode_steps", self.max_episode_steps, 1))
        check.one_of("time_feature", self.time_feature, TIME_FEATURES)
        check.boolean("observe_correction", self.observe_correction)
        check.one_of("agent_sensing", self.agent_sensing, SENSING)

    @classmethod
    def of(cls, **kwargs: Any) -> TaskConfig:
        """Build from keyword arguments, naming any that is not a task argument."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(kwargs) - set(names))
        if unknown:  # Python's own wording, which wrappers (TorchRL's GymEnv) look for
            said = "; ".join(f"unexpected keyword argument {name!r}" for name in unknown)
            raise TypeError(f"{said} (unknown task argument(s); the task arguments are "
                            f"{names})")
        return cls(**kwargs)

    def replace(self, **changes: Any) -> TaskConfig:
        """A copy with some arguments changed (and checked)."""
        return dataclasses.replace(self, **changes)
