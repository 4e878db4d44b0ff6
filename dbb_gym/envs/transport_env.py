"""``dbb_gym/DeformableTransport-v0``: carry a deformable sheet to a target configuration."""

from __future__ import annotations

import sys
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dbb_gym.engine.config import TaskConfig
from dbb_gym.engine.layout import OBS_LIMIT
from dbb_gym.engine.task import TaskBatch
from dbb_gym.envs.rendering import RenderingMixin


class DeformableTransportEnv(RenderingMixin, gym.Env):
    """Multirobot transport of a deformable sheet with obstacle avoidance.

    ## Description

    N robots hold a mass-spring-damper sheet (the paper's 2 x 3 m, 77-node sheet in the
    ``static``, ``dynamic`` and ``random`` scenarios; a 0.40 x 0.55 m cloth on unicycles in
    ``realistic``) and must bring its ground-parallel bounding box to a target position,
    dimensions and yaw without any mesh node entering an obstacle. The paper's method is
    ``NominalPolicy`` + ``CBFSafetyFilter``.

    ## Action Space

    ``Box(-1, 1, float32)``; values outside are clipped, NaN/inf, a wrong shape or a
    non-floating dtype raise ``ValueError``. One unit is ``action_scale`` (default
    ``min(alpha, 1)``: 1 m/s^2 for the 2 x 3 m sheet, 0.05 for the cloth).

    * ``action_mode="dbb"``, shape (5,): u = [G_x'', G_y'', phi'', c_tx''^BB, c_ty''^BB] of
      eq. (18) (m/s^2, rad/s^2), turned into gripper accelerations by eq. (9).
    * ``action_mode="grippers"``, shape (2N,): planar acceleration of each gripper in the
      world frame, ``[a_0x, a_0y, a_1x, ...]``, one unit being ``action_scale (1.5 + r)``
      m/s^2 (r: largest gripper distance from the grasp centroid; 3.3 m/s^2 for the sheet)
      so that the shield's safe gripper actions always fit.

    ## Observation Space

    ``Box(-100, 100, (19 + 4N + 9K,), float32)`` (K = ``num_obstacles``, default 4);
    L = the sheet's longer side, V = the speed limit c'^max, W = theta'^max, R = sensing
    range; "BB axes" are the bounding box's (rotated by -theta). ``observation_mode="dict"``
    gives the same numbers as ``{"box", "grippers", "obstacles"}`` (and ``"correction"``).

    | index | quantity | scaling |
    |---|---|---|
    | 0-1 | e_c = c - c_t in BB axes | / L |
    | 2-4 | e_d = d - d_t | / L |
    | 5-6 | sin e_theta, cos e_theta | |
    | 7-9 | d | / L |
    | 10-11 | sin theta, cos theta | |
    | 12-13 | c' in BB axes | / V |
    | 14-16 | d' | / V |
    | 17 | theta' | / W |
    | 18 | elapsed time / the episode's limit (``time_feature``) | |
    | 19 + 4i .. | gripper i: position rel. to c, BB axes (2) | / L |
    | 21 + 4i .. | gripper i: velocity, BB axes (2) | / V |
    | 19 + 4N + 9k .. | k-th nearest sensed obstacle: q - c (x, y in BB axes; z) | / R |
    | 22 + 4N + 9k .. | its q' - c' (BB axes; z) | / V |
    | 25 + 4N + 9k .. | its radius, safety distance | / L |
    | 27 + 4N + 9k | valid (1; an empty slot is all 0) | |
    | 19 + 4N + 9K .. | ``observe_correction``: the shield's last a_safe - a | action units |

    The rates are those the controller uses (``Scenario.rate_source``).

    ## Rewards

    ``reward = reward_progress + reward_collision + reward_action + reward_success
    + reward_precision + reward_correction``, each also in ``info``: progress
    ``10 (Phi_prev - Phi)`` with ``Phi = (|e_c| + |e_d,xy|) / L + |e_theta| / pi``;
    collision ``-1`` on a step with ``cost = 1``; action ``-0.01 mean(a^2)``; success
    ``+10`` on the step that succeeds; precision ``w_p`` times the fraction of the three
    error terms within ``success_tolerance`` (off: ``w_p = 0``); correction
    ``-w_c mean((a_safe - a)^2)``, the shield's change to the action (off: ``w_c = 0``; 0
    unshielded). Weights: ``reward_weights``.

    ## Starting State

    The sheet hangs at rest (settled) at the scenario's start pose; ``random`` draws start
    yaw, target, obstacles (static and constant-velocity) from the environment's seeded
    generator (``difficulty``).

    ## Episode End

    Terminated on success (``|e_c|``, ``max |e_d,xy|``, ``|e_theta|`` within
    ``success_tolerance`` for ``hold_time`` s) and, if ``terminate_on_collision``, on a
    step with cost 1. Truncated at the scenario's duration (or after ``max_episode_steps``,
    if sooner), or when the simulation diverges (``info["sim_diverged"] = True``).
    ``gym.make(ID, max_episode_steps=n)`` is that limit too: Gymnasium's ``TimeLimit`` and
    the env truncate at the same step, and the time feature spans the n steps as in the
    vector env.

    A target farther than the speed limit times the duration is allowed: a long transport
    cut short is how evaluation horizons (``--max-seconds``), curricula and smoke tests
    shorten a task. The episode then truncates; the observation's distances are clipped at
    ``OBS_LIMIT`` (it stays inside its space) and the rewards stay finite.

    ## Info

    ``cost`` (1.0 if any mesh node is inside an obstacle, the safe-RL convention),
    ``min_clearance`` (m, min over nodes and obstacles of ``|node - q_j| - rho_j``),
    ``min_safety_margin`` (m, the same from the safety distances D_j: negative while the
    mesh is inside some D_j, which the shield avoids but does not promise), ``is_success``,
    ``errors = {"center", "dims", "yaw"}``, ``reward_<term>``, ``sim_diverged``, ``time``
    (s), ``applied_action`` (the normalised action the task applied: the shield's safe
    action when shielded; ``ResidualAction`` maps it back to its own action space);
    ``cbf`` when shielded. ``costs``: the separate cost terms a constrained-RL (CMDP) user
    sums or bounds, each 0.0 or 1.0 per step: ``collision`` (= ``cost``), ``inside_d``
    (a node inside some D_j), ``overstretch`` and ``fold`` (the grasp's spread along the
    box's x or y axis, in the sheet's units, more than ``LIMIT_TOLERANCE`` (1 mm) above or
    below the limits the shield holds it within: the scenario's d^max, d^min within the
    deformation envelope, ``TaskBatch.dims_limits``).

    ## Arguments

    ``render_mode`` (``"rgb_array"``, ``"human"``), ``observation_mode`` (``"flat"``,
    ``"dict"``), and the task arguments every face shares, each validated by
    :class:`~dbb_gym.engine.config.TaskConfig` (which documents them): ``scenario``
    (``"static"``, ``"dynamic"``, ``"realistic"``, ``"random"``, a
    :class:`~dbb_gym.scenarios.Scenario`, a
    :class:`~dbb_gym.engine.generator.RandomScenarioGenerator` or a dict form),
    ``action_mode``, ``control_dt`` (s), ``num_obstacles``, ``max_obstacles``,
    ``action_scale``, ``success_tolerance``, ``hold_time``, ``terminate_on_collision``,
    ``reward_weights``, ``formation_gain`` (the robots' formation keeping, 1/s^2, 0 = off
    as in the paper), ``max_episode_steps``, ``time_feature`` (``"episode"``: elapsed
    time over the episode's own limit, the default; ``"scenario"``: over the scenario's
    duration; ``"none"``), ``observe_correction``.

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(self, scenario: Any = "static", action_mode: str = "dbb",
                 render_mode: str | None = None, observation_mode: str = "flat",
                 **task_args: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        if observation_mode not in ("flat", "dict"):
            raise ValueError(f"observation_mode must be 'flat' or 'dict', got {observation_mode!r}")
        if "max_episode_steps" not in task_args:
            task_args["max_episode_steps"] = gym_make_time_limit()
        self.task = TaskBatch(TaskConfig.of(scenario=scenario, action_mode=action_mode,
                                            **task_args))
        self.render_mode = render_mode
        self.observation_mode = observation_mode
        self.action_space = spaces.Box(-1.0, 1.0, (self.task.action_dim,), np.float32)
        self.observation_space = observation_space(self.task, observation_mode)
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.task.core.dt))}
        self._renderer: Any = None

    # ---------------------------------------------------------------- API
    @property
    def scenario(self) -> Any:
        """The current episode's scenario."""
        return self.task.core.scenarios[0]

    @property
    def model(self) -> Any:
        """The identified DBB model (J) of this sheet."""
        return self.task.model

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        """Draw a new task (``options["scenario"]``: run that one instead); obs and info."""
        super().reset(seed=seed)
        self.task.reset(np.ones(1, bool), [self.np_random])
        if self.render_mode == "human":
            self.render()
        return self._observation(), self.task.info(0, after_step=False)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Apply one normalised action for a control period (the env docstring's tables)."""
        actions = self.task.check_actions(action)
        reward, terminated, truncated = self.task.step(actions, np.asarray(action).dtype)
        if self.render_mode == "human":
            self.render()
        return (self._observation(), float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                self.task.info(0))

    def _observation(self) -> Any:
        if self.observation_mode == "dict":
            parts = self.task.observation_parts()
            return {k: np.clip(v[0], -OBS_LIMIT, OBS_LIMIT) for k, v in parts.items()}
        return self.task.observation()[0]


def gym_make_time_limit() -> int | None:
    """The ``max_episode_steps`` that ``gym.make`` is wrapping this env's ``TimeLimit`` with.

    Gymnasium keeps ``gym.make(ID, max_episode_steps=n)`` for its ``TimeLimit`` and does not
    pass it to the env, so the observation's ``time_feature="episode"`` would divide by the
    scenario's duration while the vector env (which takes the argument) divides by ``n``.
    The env reads it from the ``gym.make`` call that is constructing it (the frames above
    this constructor: a subclass's or ``make_vec``'s, up to ``gymnasium.make``), so that a
    ``gym.make`` env and the vector env give the same observations. The registered spec's
    ``max_episode_steps`` counts when the call gives none; ``None`` when not made by
    ``gym.make`` or without a limit (``-1``: no ``TimeLimit``).
    """
    from gymnasium.envs.registration import make

    frame = sys._getframe(1)
    for _ in range(8):  # this constructor, a subclass's, gym.make
        frame = frame.f_back  # type: ignore[assignment]
        if frame is None:
            return None
        if frame.f_code is make.__code__:
            limit = frame.f_locals.get("max_episode_steps")
            if limit is None:  # the registered spec's limit (an id registered with one)
                limit = getattr(frame.f_locals.get("env_spec"), "max_episode_steps", None)
            return limit if isinstance(limit, int) and limit > 0 else None
    return None


def observation_space(task: TaskBatch, mode: str) -> spaces.Space[Any]:
    """The single-environment observation space of a task."""
    if mode == "dict":
        layout = task.layout
        sizes = {name: part.stop - part.start for name, part in (
            ("box", layout.box_part), ("grippers", layout.grippers_part),
            ("obstacles", layout.obstacles), ("correction", layout.correction))
            if part.stop > part.start}
        return spaces.Dict({k: spaces.Box(-OBS_LIMIT, OBS_LIMIT, (n,), np.float32)
                            for k, n in sizes.items()})
    return spaces.Box(-OBS_LIMIT, OBS_LIMIT, (task.observation_dim,), np.float32)
