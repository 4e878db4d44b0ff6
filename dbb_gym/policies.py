"""Baseline policies with stable-baselines3's ``predict`` interface.

:class:`NominalPolicy` is the paper's nominal controller (eqs. 15-18), computed from the
observation alone, so ``stable_baselines3.common.evaluation.evaluate_policy`` scores it
like any learned model. Nominal + :class:`~dbb_gym.safety.CBFSafetyFilter` is
the paper's method. :class:`RandomPolicy` samples the action space;
:class:`ObstacleSeekingPolicy` is an adversary for testing shields.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.control.nominal import GAIN_PRESETS, NominalGains, pd_law
from dbb_gym.engine.layout import BoxReading
from dbb_gym.engine.task import TaskBatch
from dbb_gym.model.dbb import gripper_accelerations, rotation_2d


def task_of(env: Any) -> TaskBatch:
    """The task batch under an environment (any wrapper stack, or the shared VecEnv)."""
    for layer in (getattr(env, "unwrapped", None), env):
        task = getattr(layer, "task", None)
        if isinstance(task, TaskBatch):
            return task
    raise ValueError(f"expected a dbb_gym environment (any wrapper stack over one), got "
                     f"{type(env).__name__}")


def eq9_from_observation(layout: Any, obs: NDArray[np.float64], u: NDArray[np.float64],
                         agent: bool = False, box: BoxReading | None = None
                         ) -> NDArray[np.float64]:
    """Eq. (9) (:func:`~dbb_gym.model.dbb.gripper_accelerations`) from observations.

    The observation holds the grippers relative to c in BB axes; rotated back by the
    observed yaw they are the world-frame quantities relative to c that eq. (9) needs.
    Returns the world accelerations ``(M, 2n)`` of the n observed grippers (n = 1 for an
    agent observation). ``box``: ``layout.box(obs)`` if the caller has read it.
    """
    box = layout.box(obs) if box is None else box
    p_bb, v_bb = layout.grippers(obs, agent)
    R = rotation_2d(box.yaw)
    p = np.einsum("bij,bnj->bni", R, p_bb)
    v = np.einsum("bij,bnj->bni", R, v_bb)
    c_rate = np.einsum("bij,bj->bi", R, box.center_rate)
    acc = gripper_accelerations(p, v, np.zeros_like(c_rate), c_rate, box.yaw, box.yaw_rate, u)
    return acc.reshape(acc.shape[0], -1)


class NominalPolicy:
    """The nominal controllers as a policy for a transport env (single or vector).

    Args:
        env: the environment (any wrapper stack over ``DeformableTransportEnv`` or the
            vector env); its scales, gains, gripper count and action mode are read once.
        gains: PD gains: a :class:`~dbb_gym.control.nominal.NominalGains`, ``None`` or
            ``"paper"`` (the scenario's), ``"fast"`` (the scenario's with the fast
            translation loop, :meth:`~dbb_gym.control.nominal.NominalGains.fast`), or a
            preset name (``"static"``, ``"dynamic"``, ``"realistic"``).
    """

    def __init__(self, env: Any, gains: NominalGains | str | None = None) -> None:
        task = task_of(env)
        self.gains = resolve_gains(gains, task.template.gains)
        self.action_mode = task.action_mode
        self.layout = task.layout
        self.num_grippers = task.num_grippers
        self.unit, self.scale = task.action_unit, task.scale

    def _u(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eqs. (15)-(17) from the observed errors and rates (in BB axes: c_t''^BB)."""
        box = self.layout.box(obs)
        return pd_law(self.gains, box.center_error, box.dims_error, box.yaw_error,
                      box.center_rate, box.dims_rate, box.yaw_rate)

    def _grippers(self, obs: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. (9) from the observation: each gripper's world acceleration."""
        return eq9_from_observation(self.layout, obs, u)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: normalised action(s) for one or a batch of observations."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        u = self._u(obs)
        physical = u if self.action_mode == "dbb" else self._grippers(obs, u)
        action = np.clip(physical / self.unit, -1.0, 1.0).astype(np.float32)
        return (action[0] if single else action), state


GAIN_CHOICES = ("paper", "fast", *GAIN_PRESETS)


def resolve_gains(gains: NominalGains | str | None, scenario: NominalGains) -> NominalGains:
    """The gains a policy's ``gains`` argument names (see :class:`NominalPolicy`)."""
    if gains is None or gains == "paper":
        return scenario
    if gains == "fast":
        return scenario.fast()
    if isinstance(gains, NominalGains):
        return gains
    if isinstance(gains, str) and gains in GAIN_PRESETS:
        return NominalGains.preset(gains)
    raise ValueError(f"gains must be a NominalGains or one of {GAIN_CHOICES}, got {gains!r}")


class _RowGenerators:
    """One generator per row of a batch, drawn from as one ``(B, ...)`` generator.

    A row's draws then do not depend on which other rows share its batch.
    """

    def __init__(self, seeds: Sequence[int]) -> None:
        self.rngs = [np.random.default_rng(s) for s in seeds]

    def uniform(self, low: float = 0.0, high: float = 1.0, size: Any = None
                ) -> NDArray[np.float64]:
        size = tuple(np.atleast_1d(size))
        if size[0] != len(self.rngs):
            raise ValueError(f"a batch of {size[0]} rows, but {len(self.rngs)} seeds were given")
        return np.stack([g.uniform(low, high, size[1:]) for g in self.rngs])


def _generator(seed: int | Sequence[int] | None) -> Any:
    """``np.random.default_rng(seed)``, or one generator per row for a sequence of seeds."""
    if seed is None or isinstance(seed, (int, np.integer)):
        return np.random.default_rng(seed)
    return _RowGenerators([int(s) for s in seed])


class RandomPolicy:
    """Uniform random actions (seeded), with SB3's ``predict`` interface.

    For a PettingZoo env, one agent's action space (the agents share it). ``seed``: an
    int, or one seed per row of a batch (each row then draws from its own generator).
    """

    def __init__(self, env: Any, seed: int | Sequence[int] | None = None) -> None:
        space = env.action_space
        self.space = space(env.possible_agents[0]) if callable(space) else space
        self.rng = _generator(seed)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """A random action of the observation's batch shape."""
        obs = np.asarray(observation)
        shape = self.space.shape
        if obs.ndim == 2 and len(shape) == 1:
            shape = (obs.shape[0], *shape)
        low, high = -1.0, 1.0
        return self.rng.uniform(low, high, size=shape).astype(np.float32), state


class ObstacleSeekingPolicy(NominalPolicy):
    """An adversary of the shield: drive the box into the nearest sensed obstacle.

    The box is accelerated at the full action scale towards the nearest sensed obstacle
    (towards the target while none is sensed) and deformed and turned by uniform random
    inputs, so it presses against the safety distance while the sheet is stretched,
    compressed and swung. A policy that learns to push (as PPO does) meets the same
    states; this one meets them at once. In ``"grippers"`` mode the same u is mapped to
    the grippers by eq. (9).

    Args:
        env: the environment (as :class:`NominalPolicy`).
        seed: seed of the random deformation inputs, or one seed per row of a batch.
    """

    def __init__(self, env: Any, seed: int | Sequence[int] | None = None) -> None:
        super().__init__(env)
        self.rng = _generator(seed)

    def _u(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.layout.num_obstacles == 0:
            nearest, valid = np.zeros((obs.shape[0], 2)), np.zeros(obs.shape[0], bool)
        else:
            nearest = obs[:, self.layout.obstacle_slot(0, "position")][:, :2]  # BB axes
            valid = obs[:, self.layout.obstacle_slot(0, "valid")][:, 0] > 0.5
        heading = np.where(valid[:, None], nearest, -self.layout.box(obs).center_error)
        heading = heading / np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
        u = self.rng.uniform(-1.0, 1.0, size=(obs.shape[0], 5))
        u[:, 3:5] = heading
        return u * self.scale


class PumpingPolicy(ObstacleSeekingPolicy):
    """An adversary of the shield: swing the box by the nearest obstacle, sides squeezed.

    The box is pushed at the full action scale towards the nearest sensed obstacle (the
    target while none is sensed) and swung, at a frequency drawn per row from
    ``frequencies`` (Hz) and along a direction drawn per row (from towards the obstacle to
    across it), while both sides are driven to shrink: the sheet sags and its sag is
    pumped, towards the floor.
    This is the motion of the leak met in training (docs/safety.md, *The sheet on the
    floor*): the states it reaches lie outside the DBB model, where d_z is held only by
    the CBF-QP's limit rows. Each row's swing runs on from its first call.

    Args:
        env: the environment (as :class:`NominalPolicy`).
        seed: seed of the frequencies, phases and yaw inputs, or one seed per row.
        frequencies: ``(low, high)`` range of the swing's frequency (Hz).
    """

    def __init__(self, env: Any, seed: int | Sequence[int] | None = None,
                 frequencies: tuple[float, float] = (0.4, 1.2)) -> None:
        super().__init__(env, seed)
        low, high = (check.positive("frequencies", f) for f in frequencies)
        if low > high:
            raise ValueError(f"frequencies must be (low, high) with low <= high, got "
                             f"{frequencies!r}")
        self.frequencies = (low, high)
        self.dt = task_of(env).core.dt
        # Per row, drawn at the first call: phase step per call, phase, swing direction.
        self._rate = self._phase = self._angle = np.zeros(0)

    def _u(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        u = super()._u(obs)  # heading (full scale) and random deformation inputs
        b = obs.shape[0]
        if self._phase.shape[0] != b:
            draws = self.rng.uniform(0.0, 1.0, size=(b, 3))
            low, high = self.frequencies
            self._rate = 2 * np.pi * (low + (high - low) * draws[:, 0]) * self.dt
            self._phase = 2 * np.pi * draws[:, 1]
            self._angle = 0.5 * np.pi * draws[:, 2]  # 0: towards the obstacle, pi/2: across
        self._phase = self._phase + self._rate
        heading = u[:, 3:5] / self.scale
        c, s = np.cos(self._angle), np.sin(self._angle)
        swing = np.stack([c * heading[:, 0] - s * heading[:, 1],
                          s * heading[:, 0] + c * heading[:, 1]], axis=1)
        push = 0.4 * heading + swing * np.sin(self._phase)[:, None]
        push /= np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-9)
        u[:, 3:5] = push * self.scale
        u[:, 0:2] = -self.scale  # both sides squeezed: the sheet sags
        return u


#: The deformations :class:`GraspAttackPolicy` drives the grasp into.
GRASP_ATTACKS = ("squeeze", "spread", "shear", "twist", "swing")


class GraspAttackPolicy(NominalPolicy):
    """An adversary of the model: deform the grasp, pump the swing, then push at an obstacle.

    Attacks the DBB model rather than the route (docs/safety.md, *The certificate against
    the grasp*): each row first drives its grasp towards a deformation at
    ``deform_speed`` per side, then, after ``push_delay`` seconds, drives the box at
    ``push_speed`` towards the nearest sensed obstacle (the target while none is sensed),
    the deformation held. The kinds (:data:`GRASP_ATTACKS`, one per row, drawn from
    ``kinds``):

    * ``"squeeze"``: the grippers' spread along the box's x, y axes to ``squeeze`` of their
      rest spread (0.3 x 0.7: the paper's 2 x 3 m sheet to 0.6 x 2.1 m, a fold; its mesh
      box barely shrinks, its loose edges swing);
    * ``"spread"``: the spread to ``spread`` of rest (an overstretch);
    * ``"shear"``: the grippers of the +y side pushed along +x, those of the -y side along
      -x (``"grippers"`` mode; eq. 9's u cannot express it, so in ``"dbb"`` mode a squeeze);
    * ``"twist"``: the yaw pumped at ``swing_period`` while pushing;
    * ``"swing"``: a lateral velocity ``swing_amplitude`` at ``swing_period`` (the loose
      sheet's natural period is about 2 s) added to the push, the sides squeezed.

    Every number may be a ``(low, high)`` range instead: each row then draws its own
    (uniformly, at the first call), so that one batch holds a family of attacks. Works
    from the observation alone (the grippers' positions and velocities relative to the
    box, in its axes), in both action modes: ``"grippers"`` tracks each gripper's desired
    velocity, ``"dbb"`` the spread rate through u's stretch inputs (eq. 9 moves the
    grippers' spread by exactly u_d).

    Args:
        env: the environment (as :class:`NominalPolicy`).
        seed: seed of each row's draws, or one seed per row of a batch.
        kinds: the kinds drawn from (uniformly, per row).
        squeeze: the spread fraction of ``"squeeze"``, ``"shear"`` and ``"swing"`` along
            x and along y (each axis drawn alone from a range); ``spread``: of
            ``"spread"``.
        deform_speed: m/s per side.
        push_speed: m/s towards the obstacle.
        push_delay: seconds before the push starts.
        swing_amplitude: m/s of the lateral swing.
        swing_period: s.
    """

    def __init__(self, env: Any, seed: int | Sequence[int] | None = None,
                 kinds: Sequence[str] = GRASP_ATTACKS,
                 squeeze: Any = 0.3,
                 spread: Any = 1.5, deform_speed: Any = 0.06, push_speed: Any = 0.3,
                 push_delay: Any = 12.0, swing_amplitude: Any = 0.3,
                 swing_period: Any = 2.0) -> None:
        super().__init__(env)
        self.rng = _generator(seed)
        if not kinds:
            raise ValueError("kinds must name at least one of GRASP_ATTACKS")
        self.kinds = tuple(check.one_of("kinds", kind, GRASP_ATTACKS) for kind in kinds)
        self.ranges = {name: _range(name, value, positive) for name, value, positive in (
            ("squeeze", squeeze, True), ("spread", spread, True),
            ("deform_speed", deform_speed, True), ("push_speed", push_speed, False),
            ("push_delay", push_delay, False), ("swing_amplitude", swing_amplitude, False),
            ("swing_period", swing_period, True))}
        self.dt = task_of(env).core.dt
        self.gain = 2.0  # 1/s: velocity tracking
        self._kind = np.zeros(0, np.int64)
        self._time = self._phase = np.zeros(0)
        self.drawn: dict[str, NDArray[np.float64]] = {}

    def _rows(self, obs: NDArray[np.float64]) -> None:
        """Draw each row's kind, phase and numbers, and read its rest spread, at first call."""
        b = obs.shape[0]
        if self._kind.shape[0] == b:
            return
        draws = self.rng.uniform(0.0, 1.0, size=(b, 2 + 2 + len(self.ranges)))
        self._kind = np.minimum((draws[:, 0] * len(self.kinds)).astype(np.int64),
                                len(self.kinds) - 1)
        self._phase = 2 * np.pi * draws[:, 1]
        self._time = np.zeros(b)
        self.drawn = {}
        for i, (name, (low, high)) in enumerate(self.ranges.items()):
            self.drawn[name] = low + (high - low) * draws[:, 4 + i]
        low, high = self.ranges["squeeze"]  # y drawn on its own
        self.drawn["squeeze_y"] = low + (high - low) * draws[:, 2]
        low, high = self.ranges["spread"]
        self.drawn["spread_y"] = low + (high - low) * draws[:, 3]
        p_bb, _ = self.layout.grippers(obs)
        self._rest = p_bb.max(axis=1) - p_bb.min(axis=1)  # (b, 2)

    def kind_of(self, row: int) -> str:
        """The attack row ``row`` runs (drawn at the first call)."""
        return self.kinds[int(self._kind[row])]

    def _plan(self, obs: NDArray[np.float64]) -> tuple[Any, ...]:
        """Per row: the kind, the spread rate, the push (BB axes) and the yaw rate asked."""
        self._rows(obs)
        b, d = obs.shape[0], self.drawn
        kinds = np.array([self.kinds[k] for k in self._kind])
        fraction = np.ones((b, 2))
        squeezing = np.isin(kinds, ("squeeze", "shear", "swing"))
        fraction[squeezing] = np.stack([d["squeeze"], d["squeeze_y"]], axis=1)[squeezing]
        stretching = kinds == "spread"
        fraction[stretching] = np.stack([d["spread"], d["spread_y"]], axis=1)[stretching]
        p_bb, _ = self.layout.grippers(obs)
        spread = p_bb.max(axis=1) - p_bb.min(axis=1)
        limit = 2 * d["deform_speed"][:, None]
        rate = np.clip(fraction * self._rest - spread, -limit, limit)
        if self.layout.num_obstacles:
            nearest = obs[:, self.layout.obstacle_slot(0, "position")][:, :2]
            valid = obs[:, self.layout.obstacle_slot(0, "valid")][:, 0] > 0.5
        else:
            nearest, valid = np.zeros((b, 2)), np.zeros(b, bool)
        heading = np.where(valid[:, None], nearest, -self.layout.box(obs).center_error)
        heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
        pushing = (self._time >= d["push_delay"])[:, None]
        push = heading * d["push_speed"][:, None] * pushing
        wave = np.sin(2 * np.pi * self._time / d["swing_period"] + self._phase)
        across = np.stack([-heading[:, 1], heading[:, 0]], axis=1)
        swing = (kinds == "swing")[:, None]
        push = push + np.where(swing, across * (d["swing_amplitude"] * wave)[:, None], 0.0)
        yaw_rate = np.where(kinds == "twist", 0.3 * wave, 0.0)
        return kinds, rate, push, yaw_rate

    def _u(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        _, rate, push, yaw_rate = self._plan(obs)
        box = self.layout.box(obs)
        u = np.zeros((obs.shape[0], 5))
        u[:, 0:2] = self.gain * (rate - box.dims_rate[:, :2])
        u[:, 2] = self.gain * (yaw_rate - box.yaw_rate)
        u[:, 3:5] = self.gain * (push - box.center_rate)
        return np.clip(u, -self.scale, self.scale)

    def _grippers(self, obs: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each gripper's world acceleration: track its own desired velocity (shear too)."""
        kinds, rate, push, yaw_rate = self._plan(obs)
        box = self.layout.box(obs)
        p_bb, v_bb = self.layout.grippers(obs)
        centre = 0.5 * (p_bb.max(axis=1) + p_bb.min(axis=1))
        side = np.sign(p_bb - centre[:, None])  # (b, n, 2): which side of the grasp
        v_des = push[:, None] + 0.5 * side * rate[:, None]
        shear = (kinds == "shear")[:, None]
        v_des[..., 0] += np.where(shear, side[..., 1] * self.drawn["deform_speed"][:, None],
                                  0.0)
        v_des += yaw_rate[:, None, None] * np.stack([-p_bb[..., 1], p_bb[..., 0]], axis=-1)
        a_bb = self.gain * (v_des - v_bb)
        R = rotation_2d(box.yaw)
        return np.einsum("bij,bnj->bni", R, a_bb).reshape(obs.shape[0], -1)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict`` (as :class:`NominalPolicy`'s); each row's clock advances."""
        action, state = super().predict(observation, state, episode_start, deterministic)
        self._time = self._time + self.dt
        return action, state


def _range(name: str, value: Any, positive: bool) -> tuple[float, float]:
    """A number or a ``(low, high)`` range as ``(low, high)``, checked."""
    low, high = (value, value) if np.ndim(value) == 0 else tuple(value)
    checker = check.positive if positive else check.non_negative
    low, high = checker(name, low), checker(name, high)
    if low > high:
        raise ValueError(f"{name} must be a number or (low, high) with low <= high, got "
                         f"{value!r}")
    return float(low), float(high)


#: The shield's adversaries by name (``dbb-gym falsify --policy``, the soaks' ``policy``).
ADVERSARIES: dict[str, type[ObstacleSeekingPolicy] | type[GraspAttackPolicy]] = {
    "seeking": ObstacleSeekingPolicy, "pumping": PumpingPolicy, "grasp": GraspAttackPolicy}


class DecentralisedNominalPolicy:
    """Each agent applies its own share of the nominal eq. (9), from its own observation.

    For PettingZoo agent observations and :class:`~dbb_gym.envs.shared_vec_env.
    SharedParameterVecEnv` slots: u (eqs. 15-18) from the broadcast box part (indices
    0-18), the agent's own row of eq. (9) from its own position and velocity (19-22);
    nothing else (not even the agent's index) is needed. Reproduces the centralised
    controller exactly.

    Args:
        env: the ParallelEnv (possibly shielded) or the SharedParameterVecEnv.
        gains: PD gains, as for :class:`NominalPolicy` (``"fast"``, a preset name, ...).
    """

    def __init__(self, env: Any, gains: NominalGains | str | None = None) -> None:
        task = task_of(env)
        self.gains = resolve_gains(gains, task.template.gains)
        self.layout, self.unit = task.layout, task.gripper_scale
        self.box_unit = task.scale  # the unit of u in the centralised "dbb" action mode

    def act(self, obs: NDArray[np.float64], correction: NDArray[np.float64] | None = None
            ) -> NDArray[np.float32]:
        """Normalised accelerations ``(M, 2)`` for M agent observations.

        ``correction``: ``(M, 5)``, added to u (eq. 18, m/s^2 and rad/s^2) before the
        agent's row of eq. (9), each agent its own.
        """
        box = self.layout.box(obs)
        u = pd_law(self.gains, box.center_error, box.dims_error, box.yaw_error,
                   box.center_rate, box.dims_rate, box.yaw_rate)
        if correction is not None:
            u = u + correction
        a = eq9_from_observation(self.layout, obs, u, agent=True, box=box)
        return np.clip(a / self.unit, -1.0, 1.0).astype(np.float32)

    def row_jacobian(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(M, 2, 5)``: d(normalised acceleration) / du of each agent's row of eq. (9).

        Eq. (9) is affine in u, so each column is the row's response to a unit input
        (before the clip to [-1, 1]).
        """
        m = obs.shape[0]
        inputs = np.concatenate([np.zeros((1, 5)), np.eye(5)])  # u = 0, then e_1 .. e_5
        rows = eq9_from_observation(self.layout, np.repeat(obs, 6, axis=0),
                                    np.tile(inputs, (m, 1)), agent=True).reshape(m, 6, 2)
        return np.transpose(rows[:, 1:] - rows[:, :1], (0, 2, 1)) / self.unit

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict`` for one agent observation or a batch of slots."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        action = self.act(np.atleast_2d(obs))
        return (action[0] if single else action), state


class ExportedPolicy:
    """A gripper's actor exported by :func:`dbb_gym.benchmarl.export_policy`; SB3's ``predict``.

    Needs torch alone. ``predict(obs)`` takes one gripper's observation ``(dim,)`` or rows
    of them ``(M, dim)``: the actor shares its parameters over the grippers and reads each
    one's own observation (its one-hot says which gripper it is).
    """

    def __init__(self, path: str | Path) -> None:
        import torch

        self.path = Path(path)
        self.actor = torch.export.load(str(self.path)).module()

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """The deterministic actions (the exported actor has no other mode) and ``state``."""
        import torch

        obs = np.asarray(observation, dtype=np.float32)
        with torch.no_grad():
            actions = self.actor(torch.as_tensor(np.atleast_2d(obs))).numpy()
        return (actions if obs.ndim == 2 else actions[0]), state


# ---------------------------------------------------------------- residual policies
#: What an agent's action corrects: its own action, or (agent observations) the box input.
RESIDUAL_SPACES = ("action", "box")


class _Residual:
    """The nominal part, the authority and the sum, shared by the wrappers and the policy."""

    def _setup(self, env: Any, gains: NominalGains | str, scale: float, fade: float,
               nominal: Any = None, space: str = "action") -> None:
        self.scale = check.in_range("scale", scale, 0.0, 2.0)
        self.fade = check.non_negative("fade", fade)
        self.space = check.one_of("space", space, RESIDUAL_SPACES)
        self.nominal: Any = NominalPolicy(env, gains=gains) if nominal is None else nominal
        if space == "box" and not isinstance(self.nominal, DecentralisedNominalPolicy):
            raise ValueError("space='box' needs agent observations (a SharedParameterVecEnv "
                             "or DecentralisedNominalPolicy): the centralised 'dbb' action "
                             "mode already corrects the box input")
        self._obs: Any = None

    @property
    def action_dim(self) -> int | None:
        """The agent's action length when it differs from the env's (5 in box space)."""
        return 5 if self.space == "box" else None

    def authority(self, obs: Any) -> NDArray[np.float64]:
        """``w`` of the module docstring for observations ``(M, dim)``, ``(M,)``."""
        o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if self.fade == 0.0:
            return np.ones(len(o))
        distance = np.linalg.norm(self.nominal.layout.box(o).center_error, axis=1)
        return np.clip(distance / self.fade - 1.0, 0.0, 1.0)

    def _applied(self, action: Any) -> NDArray[np.float32]:
        if self._obs is None:
            raise RuntimeError("reset the environment before stepping it")
        a = np.asarray(action, dtype=np.float64)
        if self.space == "box":
            return self._applied_box(np.atleast_2d(a)).reshape(
                a.shape[:-1] + (2,)).astype(np.float32)
        self._base = self.nominal.predict(self._obs)[0].astype(np.float64)
        w = self.authority(self._obs).reshape(-1, 1) if a.ndim == 2 else \
            self.authority(self._obs)[0]
        self._gain = self.scale * w
        return np.clip(self._base + self._gain * a, -1.0, 1.0).astype(np.float32)

    def _applied_box(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each agent's row of eq. (9) for its corrected box input (``(M, 5)`` -> ``(M, 2)``)."""
        nominal: DecentralisedNominalPolicy = self.nominal  # checked in _setup
        obs = np.atleast_2d(np.asarray(self._obs, dtype=np.float64))
        gain = self.scale * self.authority(obs)[:, None] * nominal.box_unit  # (M, 1)
        self._proposed = a
        self._accel = nominal.act(obs, correction=gain * a).astype(np.float64)
        self._pinv = np.linalg.pinv(nominal.row_jacobian(obs) * gain[:, :, None])
        return self._accel

    def _agent_space(self, info: dict[str, Any]) -> None:
        """``info["applied_action"]`` (also in a vector info's ``final_info``), agent's space."""
        for record in (info, info.get("final_info")):
            if isinstance(record, dict) and "applied_action" in record:
                record["applied_action"] = self._undo(record["applied_action"])

    def _undo(self, applied: Any, rows: Any = Ellipsis) -> NDArray[np.float64]:
        """The agent's action (of the last step's ``rows``) that gives ``applied``, in [-1, 1]."""
        applied = np.asarray(applied, dtype=np.float64)
        if self.space == "box":  # the proposed action plus the least-norm change
            change = applied.reshape(-1, 2) - self._accel[rows].reshape(-1, 2)
            agent = self._proposed[rows].reshape(-1, 5) + np.einsum(
                "mij,mj->mi", self._pinv[rows].reshape(-1, 5, 2), change)
            return np.clip(agent.reshape(applied.shape[:-1] + (5,)), -1.0, 1.0)
        base, gain = self._base[rows], np.broadcast_to(self._gain[rows], applied.shape)
        change = np.divide(applied - base, gain, out=np.zeros_like(applied),
                           where=gain > 0.0)  # no authority: any action would do
        return np.clip(change, -1.0, 1.0)


class ResidualPolicy(_Residual):
    """A trained correction and the nominal controller it corrects, as one policy.

    ``predict(obs)`` returns what the residual wrappers apply for the model's action on
    ``obs``: for evaluating a residual model where no wrapper sits, e.g. one agent of the
    PettingZoo env with :class:`~dbb_gym.policies.DecentralisedNominalPolicy`.

    Args:
        model: anything with SB3's ``predict``.
        nominal: the nominal policy (``predict`` on the same observations).
        scale: as for :class:`ResidualAction`.
        fade: as for :class:`ResidualAction`.
        space: as for :class:`~dbb_gym.envs.sb3.ResidualVecEnv` (``"box"`` with a
            :class:`~dbb_gym.policies.DecentralisedNominalPolicy`).
    """

    def __init__(self, model: Any, nominal: Any, scale: float = 0.3, fade: float = 0.0,
                 space: str = "action") -> None:
        self.model = model
        self._setup(None, "fast", scale, fade, nominal, space)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: the nominal action plus the model's scaled correction."""
        action, state = self.model.predict(observation, state, episode_start, deterministic)
        self._obs = np.asarray(observation)
        return self._applied(action), state


class NormalisedPolicy:
    """A model trained under VecNormalize: observations normalised by its saved statistics.

    Args:
        model: anything with SB3's ``predict``.
        stats: the ``vecnormalize.pkl`` saved beside it (``VecNormalize.save``).
    """

    def __init__(self, model: Any, stats: str | Path) -> None:
        import pickle

        self.model = model
        with Path(stats).open("rb") as f:
            self.normaliser = pickle.load(f)  # VecNormalize without its env
        self.normaliser.training = False

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> Any:
        """SB3's ``predict`` on the normalised observation."""
        obs = self.normaliser.normalize_obs(np.asarray(observation, dtype=np.float32))
        return self.model.predict(obs, state, episode_start, deterministic)


def load_policy(path: str | Path, env: Any = None) -> Any:
    """A trained policy of ``agents/train*.py``, ready to act: SB3's ``predict``.

    Reads the run's ``summary.json`` (beside the model) for what the model was trained
    with and rebuilds it around the model: the observation normalisation
    (``vecnormalize.pkl``) and, for a residual model, the nominal controller it corrects
    (:class:`ResidualPolicy`), so that ``predict(obs)`` returns the action to apply, as the
    evaluation applies it. A bare ``model.zip`` loaded by hand lacks both and acts wrongly
    without a word; this refuses a model whose run files are missing.

    Args:
        path: the model (``model.zip``, a BenchMARL ``actor.pt2``) or its run folder.
        env: the environment the policy will act on, under any wrappers (its
            ``unwrapped`` a transport env): a residual model's nominal controller then
            reads that task's scales and gains, as the evaluation's does; without it, those
            of the env the run was trained on (its summary's task options: for the
            shipped models the random tasks on the paper's sheet). A per-gripper model
            takes the PettingZoo env and acts for one agent's observation (or rows of
            them).

    Raises:
        FileNotFoundError: no model at ``path``, or a file its training left beside it
            (``summary.json``, ``vecnormalize.pkl``) is missing.
        ValueError: an ``env`` of another team size, action mode or observation than the
            model's, or, without ``env``, a residual run whose training env cannot be
            rebuilt.
    """
    import json

    model_path = Path(path)
    if model_path.is_dir():
        found = [p for p in (model_path / "model.zip", model_path / "actor.pt2") if p.exists()]
        if not found:
            raise FileNotFoundError(f"load_policy: no model.zip or actor.pt2 in {model_path}")
        model_path = found[0]
    if not model_path.is_file():
        raise FileNotFoundError(f"load_policy: no such model file: {model_path}")
    summary = model_path.with_name("summary.json")
    if not summary.is_file():
        raise FileNotFoundError(
            f"load_policy: {model_path} has no summary.json beside it, so its wrappers "
            "(residual, VecNormalize) and options are unknown; keep the run folder whole, "
            "or load a plain model with stable_baselines3's PPO.load")
    args = json.loads(summary.read_text())["args"]
    multi_agent = model_path.suffix == ".pt2" or bool(args.get("multi_agent")) or \
        "parallel" in model_path.parent.name
    if model_path.suffix == ".pt2":
        policy: Any = ExportedPolicy(model_path)
    else:
        from dbb_gym._extras import require

        require("stable_baselines3", "train", "load_policy")
        from stable_baselines3 import PPO, SAC

        algo: Any = {"ppo": PPO, "sac": SAC}[args.get("algo", "ppo")]
        if args.get("lagrangian"):
            from dbb_gym.lagrangian import PPOLagrangian

            algo = PPOLagrangian
        policy = algo.load(str(model_path), device="cpu")
        stats = model_path.with_name("vecnormalize.pkl")
        if args.get("vec_normalize") and not stats.is_file():
            raise FileNotFoundError(f"load_policy: the model was trained under VecNormalize "
                                    f"and its statistics are missing: {stats}")
        if stats.is_file():
            policy = NormalisedPolicy(policy, stats)
    if env is not None:
        _check_env_matches(env, args, multi_agent)
    gains = args.get("residual", "none")
    if gains == "none":
        return policy
    if env is None:
        env = _training_env(args, multi_agent, model_path)
    nominal = DecentralisedNominalPolicy(env, gains=gains) if multi_agent else \
        NominalPolicy(env, gains=gains)
    return ResidualPolicy(policy, nominal, scale=float(args.get("residual_scale", 0.3)),
                          fade=float(args.get("residual_fade", 0.0)),
                          space=str(args.get("residual_space", "action")))


def _training_env(args: dict[str, Any], multi_agent: bool, model_path: Path) -> Any:
    """The env a run was trained on, from its summary's task options (for its nominal)."""
    import gymnasium as gym

    import dbb_gym

    options = {"scenario": args.get("scenario", "random"),
               "time_feature": args.get("time_feature", "scenario"),
               "observe_correction": bool(args.get("observe_correction", False))}
    if args.get("control_dt") is not None:
        options["control_dt"] = float(args["control_dt"])
    try:
        if multi_agent:
            return dbb_gym.parallel_env(agent_id=bool(args.get("agent_id", True)),
                                        flat_info=False, **options)
        return gym.make(dbb_gym.ENV_ID, action_mode=args.get("action_mode", "dbb"), **options)
    except (ValueError, OSError) as err:
        raise ValueError(f"load_policy: {model_path} is a residual model and the env it was "
                         f"trained on cannot be rebuilt ({err}); pass env=, the env it acts "
                         "on") from None


def _check_env_matches(env: Any, args: dict[str, Any], multi_agent: bool) -> None:
    """Raise unless ``env`` has the action mode, team and observation the model had."""
    task = task_of(env)
    mode = "grippers" if multi_agent else args.get("action_mode", "dbb")
    if task.action_mode != mode:
        raise ValueError(f"load_policy: the model acts in {mode!r} mode, the env in "
                         f"{task.action_mode!r} mode")
    if "num_grippers" in args and int(args["num_grippers"]) != task.num_grippers:
        raise ValueError(f"load_policy: the model acts for {args['num_grippers']} grippers, "
                         f"the env has {task.num_grippers}")
    if multi_agent:
        trained, given = bool(args.get("agent_id", True)), getattr(env.unwrapped, "agent_id",
                                                                  None)
        if given is not None and trained != given:
            raise ValueError(f"load_policy: the model was trained with agent_id={trained}, the "
                             f"env has agent_id={given}: make the env with "
                             f"agent_id={trained}")
    for option, old in (("time_feature", "scenario"), ("observe_correction", False)):
        trained, given = args.get(option, old), getattr(task.config, option)
        if trained != given:
            raise ValueError(f"load_policy: the model was trained with {option}="
                             f"{trained!r}, the env has {option}={given!r}: make the env "
                             f"with {option}={trained!r}")
