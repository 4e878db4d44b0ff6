"""The shield: the CBF-QP in a task batch's action units, certifying what the task applies.

:class:`Shield` owns everything between a policy's normalised action and the CBF-QP
(:class:`~dbb_gym.cbf.filter.CBFQPFilter`): the filter's configuration for the task
(:func:`filter_config`), the action conversion of both action modes, the residual policy of
``"grippers"`` mode, the per-episode warm starts and the ``info["cbf"]`` record. The
Gymnasium, vector, PettingZoo and shared-parameter shields are thin wrappers over it.

**It filters the action that reaches the task.** A shield is attached to its task once
(:meth:`ShieldConfig.build`, :meth:`~dbb_gym.engine.task.TaskBatch.attach_shield`; a
second is refused); the task batch then filters, at the point where it applies it,
whatever action arrives there, after every wrapper in between (``RescaleAction``,
``TransformAction``, ``ClipAction``, ...) has changed it, and resets the shield's
environments with its own. The certificate is therefore always computed for the input the
robots execute, whatever the order of the wrappers, and whichever layer of the stack is
stepped.

``info["cbf"]``:

| key | meaning |
|---|---|
| ``status`` | ``"optimal"``, ``"relaxed"`` or ``"fallback"`` |
| ``slack`` | largest slack of the relaxed QP (0 when optimal) |
| ``cbf_slack`` | the CBF rows' slack alone |
| ``correction`` | ``|u_safe - u_nominal|_2`` (physical units) |
| ``active`` | CBF and limit rows active at the solution |
| ``solve_time`` | seconds with ``timing=True`` (default 0.0: deterministic infos) |
| ``reason`` | why a ``"fallback"`` was applied (``""`` otherwise) |
| ``resolving`` | the deadlock resolution's push is on (always False without ``deadlock``) |
| ``certified`` | the input carries the certificate (below); the last step's promises held |
| ``backup`` | the gatekeeper's backup manoeuvre replaced the CBF-QP's input |
| ``promise_broken`` | the last step's promises that failed (:data:`PROMISES`; ``""``: none) |
| ``model_error`` | the box's one-step prediction error of its footprint this step (m) |
| ``tube`` | the margin added to every D_j for the measured error (m) |
| ``broken_promises`` | steps this episode whose certified predecessor's promise failed |

**The deformation limits hold on the grasp** (:class:`~dbb_gym.cbf.filter.GraspEnvelope`):
the d_x, d_y rows bound the grippers' spread along the box's axes, which eq. (9) moves by
exactly u's stretch inputs, within ``DEFORMATION_ENVELOPE`` of its rest; a sagging sheet's
grasp may not shrink (past d_z^max the rows spread it). Each step, :class:`PromiseKeeper`
checks what the last certified step promised and widens D_j by the measured model error
(docs/safety.md, *The certificate against the grasp*).

**The certificate over the obstacle set and a horizon** (:mod:`dbb_gym.cbf.backup`,
docs/design.md §15): the CBF-QP's input is applied only if, from the state it leads to,
a backup manoeuvre (braking, or an escape chosen against all sensed obstacles at once)
keeps the box model clear of every D for all time; else the backup of the last valid plan
is applied; where the sheet sags within ``SAG_MARGIN`` of d_z^max, a relaxed CBF-QP answer
is not applied while an obstacle is sensed and the backup holds the sides. On by default.

With ``model="online"`` the CBF-QP keeps, in each environment, the rows of J re-estimated
every step by recursive least squares (:class:`~dbb_gym.model.online.ClosedLoopEstimator`:
d_x'', d_y'', theta'' within ``TRUST_RADIUS`` of the offline J) from the input it certified
last and the box's measured accelerations since, *and* the rows of the task's offline J
(``also_models``): the input is safe for every J between the two, never less certified than
with the offline model alone. Each episode starts from the offline model. Off by default
(docs/design.md §14).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.cbf.backup import BackupConfig, Gatekeeper
from dbb_gym.cbf.decentralised import SHARE_RULES, filter_team
from dbb_gym.cbf.filter import (
    QP_BACKENDS,
    CBFQPFilter,
    FilterConfig,
    FilterResult,
    GraspEnvelope,
)
from dbb_gym.cbf.rows import CBF_FORMS
from dbb_gym.control.deadlock import DeadlockConfig, DeadlockResolver
from dbb_gym.engine.config import SENSING
from dbb_gym.model.bbox import DBBState
from dbb_gym.model.online import ClosedLoopEstimator
from dbb_gym.sim.sheet import held_dims

if TYPE_CHECKING:
    from dbb_gym.engine.task import TaskBatch
    from dbb_gym.scenarios import Scenario

RESIDUAL_MODES = ("drop", "keep")
#: The boolean keys the shield adds to the filter's report in ``info["cbf"]``.
SHIELD_FLAGS = ("resolving", "certified", "backup")
#: The numeric keys the shield adds to ``info["cbf"]`` besides its flags: the step's
#: one-step prediction error of the footprint (m), the tube margin added to every D_j
#: (m) and the episode's count of broken promises so far.
SHIELD_NUMBERS = ("model_error", "tube", "broken_promises")
#: One CBF-QP for the box (:class:`Shield`) or one QP per gripper (:class:`DecentralisedShield`).
SHIELD_MODES = ("centralised", "decentralised")
#: ``Shield(model=...)``: the task's identified J, or J re-estimated online.
MODELS = ("offline", "online")
#: omega (1/s) of the environments' recovery rows (FilterConfig.recovery_rate).
RECOVERY_RATE = 2.0
#: m: a sheet whose sag d_z is within this of d_z^max is *sagging* (docs/design.md §15).
SAG_MARGIN = 0.05
#: How far (m of spread per m of sag past d_z^max) the rows of a sunk sheet's grasp ask
#: it to spread (Shield._envelope).
SAG_LIFT = 2.0
#: omega_d (1/s) of the environments' deformation barrier (FilterConfig.dims_barrier_rate).
DIMS_BARRIER_RATE = 0.5
#: The environments' shield keeps the grasp's spread along the box's x and y axes within
#: these fractions of its rest spread (GraspEnvelope; the rest sheet's sides for the named
#: grasps). 0.35: what the scripted controllers use on the held-out tasks (down to 0.37 of
#: rest); the model's error over the range is measured and covered by the tube margin
#: (docs/safety.md, The certificate against the grasp).
DEFORMATION_ENVELOPE = (0.35, 1.3)
#: The promises a certified step makes about the next one (``info["cbf"]["promise_broken"]``
#: names those that did not hold, comma-separated): ``"footprint"``, the measured box's
#: footprint outside every sensed obstacle's ``D_j - backup_depth`` (the plan in force
#: allows no deeper); ``"sag"``, the sag within d_z^max (the plans have no d_z);
#: ``"error_bound"``, the box's one-step prediction error within :data:`ERROR_BOUND`.
PROMISES = ("footprint", "sag", "error_bound")
#: m: the largest one-step prediction error of the box's footprint the tube margin is
#: stated for (docs/safety.md, *The certificate against the grasp*).
ERROR_BOUND = 0.1
#: s: the sheet's swing period the tube margin assumes: a footprint deviating at speed v
#: (one step's prediction error over the period dt) from the box model swings
#: ``v T / pi`` (twice the amplitude) about it, at most, at this period.
SWING_PERIOD = 2.0
#: s: how long a prediction error keeps the margin widened (two swing periods).
ERROR_MEMORY = 4.0
#: Least margin D_j - rho_j the environments' shield keeps, as a fraction of the sheet's
#: longer side: the mesh's swing relative to the box model reached 0.046 of it (0.14 m
#: for the 3 m sheet; 0.052 on an earlier build) under the obstacle-seeking adversary
#: (docs/safety.md).
MODEL_ERROR_MARGIN = 0.07


def deformation_limits(scenario: Scenario) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``d^min``, ``d^max`` ``(3,)`` (m) the environments keep within (eq. 34).

    The scenario's filter limits, with d_x, d_y also within :data:`DEFORMATION_ENVELOPE`
    of the rest sheet. The environments' shield holds the d_x, d_y limits on the grasp
    (its spread in the sheet's units, :class:`~dbb_gym.cbf.filter.GraspEnvelope`) and the
    d_z limit on the sag; ``info["costs"]`` counts the grasp beyond them as overstretched
    or folded.
    """
    limits, rest = scenario.filter.limits, np.asarray(scenario.sheet.size)
    low, high = DEFORMATION_ENVELOPE
    dims_min, dims_max = np.array(limits.dims_min), np.array(limits.dims_max)
    dims_min[:2] = np.maximum(dims_min[:2], low * rest)
    dims_max[:2] = np.minimum(dims_max[:2], high * rest)
    return dims_min, dims_max


def filter_config(task: TaskBatch, **overrides: Any) -> FilterConfig:
    """The scenario's CBF-QP for a task batch, with the box bound set to the action scale.

    The CBF's braking deceleration is at most the bound, so that what the barrier assumes
    the robots can do is within what the actions allow; the deformation rate |d'_x|,
    |d'_y| is bounded by the speed limit c'^max (an addition to the paper's limits, see
    :class:`~dbb_gym.cbf.filter.SafetyLimits`); recovery rows (``recovery_rate =
    RECOVERY_RATE`` unless the scenario sets one) push a box that model error carried
    inside D back out, where the paper's rows are flat; d_x, d_y stay within
    ``DEFORMATION_ENVELOPE`` of the rest sheet through exponential-CBF rows
    (``dims_barrier_rate = DIMS_BARRIER_RATE``), out of the folded states where the box
    model fails; and the relaxation is staged, so that the limit rows give way before the
    CBF rows (docs/safety.md).
    """
    cfg = task.template.filter
    braking = min(cfg.braking or cfg.alpha, task.scale)
    limits = cfg.limits
    if limits.dims_rate_max is None:
        limits = replace(limits, dims_rate_max=limits.center_speed_max)
    # Rotation no faster than what moves the farthest gripper at the speed limit.
    limits = replace(limits, yaw_rate_max=min(limits.yaw_rate_max,
                                              limits.center_speed_max / task.reach))
    dims_min, dims_max = deformation_limits(task.template)
    limits = replace(limits, dims_min=tuple(dims_min), dims_max=tuple(dims_max))
    recovery = cfg.recovery_rate if cfg.recovery_rate is not None else RECOVERY_RATE
    dims_rate = cfg.dims_barrier_rate if cfg.dims_barrier_rate is not None \
        else DIMS_BARRIER_RATE
    return replace(cfg, input_bound=(task.scale,) * 5, braking=braking, limits=limits,
                   recovery_rate=recovery, dims_barrier_rate=dims_rate,
                   staged_relaxation=True, **overrides)


@dataclass(frozen=True)
class ShieldConfig:
    """Every option of a shield, validated once (a bad field is named with its range).

    One home for the options the wrappers, :class:`~dbb_gym.envs.shared_vec_env.
    SharedParameterVecEnv`, :func:`dbb_gym.marl.parallel_env` and
    :class:`~dbb_gym.evaluation.PolicySpec` take; :meth:`build` makes the shield.

    Attributes:
        shield_mode: ``"centralised"`` (one CBF-QP for the box, :class:`Shield`) or
            ``"decentralised"`` (one QP per gripper, :class:`DecentralisedShield`).
        form, working_set, residual, timing, backend, deadlock, model, certificate: as
            :class:`Shield` (``timing`` and ``backend`` also for the decentralised mode).
        shares, sensing, margin: the decentralised mode's, as
            :class:`DecentralisedShield`.
    """

    shield_mode: str = "centralised"
    form: str | None = None
    working_set: int | None = None
    residual: str = "drop"
    timing: bool = False
    backend: str | None = None
    deadlock: bool | DeadlockConfig | None = None
    model: str = "offline"
    certificate: bool | BackupConfig | None = None
    shares: str = "agreed"
    sensing: str = "own"
    margin: float = 0.0

    def __post_init__(self) -> None:
        check.one_of("shield_mode", self.shield_mode, SHIELD_MODES)
        if self.form is not None:
            check.one_of("form", self.form, CBF_FORMS)
        if self.working_set is not None:
            check.integer_at_least("working_set", self.working_set, 1)
        check.one_of("residual", self.residual, RESIDUAL_MODES)
        check.boolean("timing", self.timing)
        if self.backend is not None:
            check.one_of("backend", self.backend, QP_BACKENDS)
        # deadlock: None, False, True or a DeadlockConfig; stored as None or a config
        object.__setattr__(self, "deadlock", DeadlockConfig.of(self.deadlock))
        check.one_of("model", self.model, MODELS)
        if not isinstance(self.certificate, BackupConfig) and self.certificate is not None:
            check.boolean("certificate", self.certificate)
        check.one_of("shares", self.shares, SHARE_RULES)
        check.one_of("sensing", self.sensing, SENSING)
        check.non_negative("margin", self.margin)
        only = (CENTRALISED_OPTIONS if self.shield_mode == "decentralised"
                else DECENTRALISED_OPTIONS) & self.given()
        if only:
            other = "centralised" if self.shield_mode == "decentralised" else "decentralised"
            raise ValueError(f"{', '.join(sorted(only))}: an option of the {other} shield, "
                             f"not of shield_mode={self.shield_mode!r}")

    def given(self) -> set[str]:
        """The fields set away from their defaults."""
        return {f.name for f in fields(self) if getattr(self, f.name) != f.default}

    @classmethod
    def of(cls, config: ShieldConfig | None = None, **options: Any) -> ShieldConfig:
        """``config`` (default: the defaults) with ``options`` replaced; unknown names refused."""
        if config is not None and not isinstance(config, ShieldConfig):
            raise TypeError(f"config must be a ShieldConfig, got {type(config).__name__} "
                            "(pass the shield's options by name)")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(f"unknown shield option(s) {unknown}; the options are "
                            f"{sorted(known)} (ShieldConfig)")
        return replace(config or cls(), **options)

    def build(self, task: TaskBatch) -> Shield:
        """This shield for ``task``, attached to it (a task takes one shield)."""
        shield: Shield
        if self.shield_mode == "decentralised":
            shield = DecentralisedShield(task, self.margin, self.timing, self.backend,
                                         self.shares, self.sensing)
        else:
            shield = Shield(task, self.form, self.working_set, self.residual, self.timing,
                            self.backend, self.deadlock, self.model, self.certificate)
        task.attach_shield(shield)
        return shield


#: The options only one mode has (``ShieldConfig`` refuses them in the other).
CENTRALISED_OPTIONS = frozenset({"form", "working_set", "residual", "deadlock", "model",
                                 "certificate"})
DECENTRALISED_OPTIONS = frozenset({"shares", "sensing", "margin"})


def shield_option(shield: bool, **options: Any) -> ShieldConfig | None:
    """The shield ``options`` describe if ``shield``; without it, options given are refused.

    For the faces that take a ``shield`` flag beside the options (``marl.parallel_env``,
    ``SharedParameterVecEnv``, ``PolicySpec``).
    """
    config = ShieldConfig.of(**options)
    if not check.boolean("shield", shield):
        given = sorted(config.given() - {"timing"})
        if given:
            raise ValueError(f"{', '.join(given)}: the shield's option(s), which need "
                             "shield=True")
        return None
    return config


def shield_distances(task: TaskBatch) -> NDArray[np.float64]:
    """``(B, K)`` safety distances the shield keeps: ``max(D_j, rho_j + m L)``.

    m = ``MODEL_ERROR_MARGIN`` and L the sheet's longer side: where a scenario leaves less
    than m L between an obstacle's radius and its D, the shield keeps m L, the measured
    swing of the mesh about the box model plus a reserve.
    """
    core = task.core
    return np.maximum(core.safety_distances, core.radii + MODEL_ERROR_MARGIN * task.length)


class PromiseKeeper:
    """What a certified step promised about the next, checked when the next arrives.

    A step's plan (:mod:`dbb_gym.cbf.backup`) holds on the DBB model; the real sheet
    departs from it (its loose edges swing, its sag bounces). Each step this keeper

    1. measures the model's one-step prediction error of the box's footprint: the
       distance the measured box's rectangle moved from where the model put it, given the
       input applied, ``|c - c^| + (|d_x - d_x^| + |d_y - d_y^|) / 2 + r |theta - theta^|``
       (r its half diagonal), :attr:`model_error`;
    2. widens every D_j by the *tube* :attr:`tube`: the largest error of the last
       :data:`ERROR_MEMORY` seconds as a deviation speed (error over dt), swung at the
       sheet's :data:`SWING_PERIOD` (``v T / pi``, twice the swing's amplitude), so that
       the plans and the CBF rows keep the swing's room;
    3. checks the promises (:data:`PROMISES`): the measured footprint outside every
       sensed obstacle's ``D_j - backup_depth`` (D_j the shield's distance without the
       tube: the deepest any plan in force allows, fixed, so that model error cannot carry
       it inwards step by step), the sag within d_z^max, the error within
       :data:`ERROR_BOUND`.

    Where one fails, :attr:`broken` holds for the step (uncertified) and
    :attr:`promise_broken` names it; where the footprint or the error bound failed
    (:attr:`unsafe`) the shield applies the backup whose plan keeps the most clearance; a
    sag past d_z^max alone gets only a CBF-QP answer that met every row (its d_z rows,
    which spread the grasp to lift the sheet, among them), else the backup.
    ``broken_promises`` counts, per episode, the steps whose certified predecessor's
    promise failed.

    Args:
        num_envs: B.
        dt: the control period (s).
        depth: the backup's depth (m, ``BackupConfig.backup_depth``); ``None``: no
            certificate, nothing promised.
    """

    def __init__(self, num_envs: int, dt: float, depth: float | None) -> None:
        self.dt, self.depth = float(dt), depth
        window = max(1, int(round(ERROR_MEMORY / self.dt)))
        self._errors = np.zeros((num_envs, window))
        self._cursor = 0
        self._predicted = np.full((num_envs, 5), np.nan)  # c_x, c_y, d_x, d_y, theta
        self._floor: NDArray[np.float64] | None = None  # (B, K) the last D_j - depth
        self._sensed: NDArray[np.bool_] | None = None
        self._promised = np.zeros(num_envs, bool)  # the last step was certified
        self.model_error = np.zeros(num_envs)
        self.tube = np.zeros(num_envs)
        self.broken = np.zeros(num_envs, bool)
        self.unsafe = np.zeros(num_envs, bool)
        self.promise_broken = np.full(num_envs, "", dtype=object)
        self.broken_promises = np.zeros(num_envs, np.int64)

    def reset(self, env_indices: Any = None) -> None:
        """A new episode in some (default: all) environments: nothing promised yet."""
        idx = slice(None) if env_indices is None else env_indices
        self._errors[idx] = 0.0
        self._predicted[idx] = np.nan
        self._promised[idx] = False
        self.model_error[idx] = 0.0
        self.tube[idx] = 0.0
        self.broken[idx] = False
        self.unsafe[idx] = False
        self.promise_broken[idx] = ""
        self.broken_promises[idx] = 0

    def check(self, state: DBBState, obstacles: NDArray[np.float64],
              sensed: NDArray[np.bool_], dz_max: float) -> None:
        """Measure the last step's error, widen the tube, check its promises (class doc)."""
        predicted = self._predicted
        valid = np.isfinite(predicted[:, 0])
        half_diagonal = 0.5 * np.hypot(state.dims[:, 0], state.dims[:, 1])
        yaw_error = np.angle(np.exp(1j * (state.yaw - np.nan_to_num(predicted[:, 4]))))
        error = (np.hypot(*(state.center[:, :2] - np.nan_to_num(predicted[:, :2])).T)
                 + 0.5 * np.abs(state.dims[:, :2] - np.nan_to_num(predicted[:, 2:4])).sum(1)
                 + half_diagonal * np.abs(yaw_error))
        self.model_error = np.where(valid, error, 0.0)
        self._errors[:, self._cursor] = self.model_error
        self._cursor = (self._cursor + 1) % self._errors.shape[1]
        speed = self._errors.max(axis=1) / self.dt
        self.tube = speed * SWING_PERIOD / np.pi
        if self.depth is None or self._floor is None or self._sensed is None:
            footprint = np.zeros(len(valid), bool)
        else:
            distance = footprint_distances(state, obstacles)
            both = sensed & self._sensed
            footprint = np.any(both & (distance < self._floor - _PROMISE_RESOLUTION), axis=1)
        failed = [footprint & valid,
                  sensed.any(axis=1) & (state.dims[:, 2] > dz_max + _PROMISE_RESOLUTION),
                  valid & (self.model_error > ERROR_BOUND)]
        broken = np.stack(failed, axis=1)
        self.broken = np.asarray(broken.any(axis=1), dtype=np.bool_)
        # The footprint or the error: only the backup that keeps the most room will do.
        self.unsafe = np.asarray(broken[:, 0] | broken[:, 2], dtype=np.bool_)
        self.promise_broken = np.full(len(valid), "", dtype=object)
        for i in np.flatnonzero(self.broken):  # rare: named only where one broke
            self.promise_broken[i] = ",".join(p for p, f in zip(PROMISES, broken[i],
                                                                strict=True) if f)
        self.broken_promises += self.broken & self._promised

    def remember(self, state: DBBState, u: NDArray[np.float64], J: NDArray[np.float64],
                 D: NDArray[np.float64], sensed: NDArray[np.bool_],
                 certified: NDArray[np.bool_]) -> None:
        """The applied input's one-step prediction (eqs. 4, 18) and the promise it makes."""
        dt = self.dt
        c, s = np.cos(state.yaw), np.sin(state.yaw)
        accel = np.stack([c * u[:, 3] - s * u[:, 4], s * u[:, 3] + c * u[:, 4]], axis=1)
        second = np.einsum("bij,bj->bi", J, u[:, :3])  # d_x'', d_y'', d_z'', theta''
        self._predicted[:, :2] = (state.center[:, :2] + state.center_rate[:, :2] * dt
                                  + 0.5 * accel * dt * dt)
        self._predicted[:, 2:4] = (state.dims[:, :2] + state.dims_rate[:, :2] * dt
                                   + 0.5 * second[:, :2] * dt * dt)
        self._predicted[:, 4] = state.yaw + state.yaw_rate * dt + 0.5 * second[:, 3] * dt * dt
        if self.depth is not None:
            self._sensed = sensed.copy()
        self._promised = certified.copy()

    def promise(self, D: NDArray[np.float64]) -> None:
        """The floor the footprint must stay outside next step: ``D_j - backup_depth``.

        ``D`` ``(B, K)``: the shield's distances without the tube (the tube is the
        margins' room for the swing; the promise is on the distances themselves, so that
        model error cannot ratchet it inwards step by step).
        """
        if self.depth is not None:
            self._floor = D - self.depth

    def record(self, n: int) -> dict[str, NDArray[Any]]:
        """The first n environments' ``info["cbf"]`` entries of the keeper."""
        return {"promise_broken": self.promise_broken[:n].astype(str),
                "model_error": self.model_error[:n].copy(), "tube": self.tube[:n].copy(),
                "broken_promises": self.broken_promises[:n].copy()}


_PROMISE_RESOLUTION = 1e-4  # m: the gatekeeper's check resolution


def footprint_distances(state: DBBState, obstacles: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(B, K)`` horizontal distance from each obstacle's centre to the box's footprint.

    The footprint is the measured box's rectangle (c, d_x, d_y, theta), which holds every
    mesh node's horizontal position (:func:`~dbb_gym.cbf.backup.footprint_distance`).
    """
    c, s = np.cos(state.yaw)[:, None], np.sin(state.yaw)[:, None]
    rel = obstacles[..., :2] - state.center[:, None, :2]
    lx, ly = c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]
    ex = np.maximum(np.abs(lx) - 0.5 * state.dims[:, None, 0], 0.0)
    ey = np.maximum(np.abs(ly) - 0.5 * state.dims[:, None, 1], 0.0)
    return np.asarray(np.hypot(ex, ey), dtype=np.float64)


class Shield:
    """The CBF-QP filter of one task batch, in its action units (module docstring).

    Args:
        task: the task batch whose actions are filtered.
        form: CBF form, ``"exact"`` or ``"paper"``; ``None``: the scenario's.
        working_set: QP working-set size; ``None``: the scenario's.
        residual: ``"grippers"`` mode only: ``"drop"`` returns ``G u_safe + f`` (only
            motion the DBB model describes, which the certificate covers); ``"keep"``
            returns ``a + G (u_safe - u)`` (the part of a that u cannot express passes
            through unfiltered).
        timing: report the wall-clock ``solve_time`` in ``info["cbf"]`` (default False: 0.0,
            so that infos are deterministic, as Gymnasium's and PettingZoo's checkers ask).
        backend: the QP backend (:class:`~dbb_gym.cbf.filter.FilterConfig`);
            ``None``: the scenario's (``"auto"``).
        model: ``"offline"`` (the task's identified J) or ``"online"`` (module docstring).
        deadlock: resolve stalls behind obstacles (:mod:`dbb_gym.control.deadlock`):
            ``True`` or a :class:`~dbb_gym.control.deadlock.DeadlockConfig`; off by default,
            as in the paper. The resolver turns the proposed translation input before the
            CBF-QP, which certifies the result.
        certificate: the gatekeeper over the obstacle set and a horizon (module
            docstring): ``True``, ``False`` (the CBF-QP alone, as before issue 26), a
            :class:`~dbb_gym.cbf.backup.BackupConfig`, or ``None`` (default): on, with
            the default :class:`~dbb_gym.cbf.backup.BackupConfig`.
    """

    def __init__(self, task: TaskBatch, form: str | None = None,
                 working_set: int | None = None, residual: str = "drop",
                 timing: bool = False, backend: str | None = None,
                 deadlock: bool | DeadlockConfig | None = None,
                 model: str = "offline",
                 certificate: bool | BackupConfig | None = None) -> None:
        self.task = task
        self.online: ClosedLoopEstimator | None = None
        if check.one_of("model", model, MODELS) == "online":
            self.online = ClosedLoopEstimator(self._offline_priors(), task.num_envs,
                                              task.scale)
        config = DeadlockConfig.of(deadlock)
        self.resolver = None if config is None else DeadlockResolver(
            task.num_envs, task.core.dt, self._shorter_sides(), config)
        self.residual = check.one_of("residual", residual, RESIDUAL_MODES)
        self.timing = check.boolean("timing", timing)
        self.overrides: dict[str, Any] = {}
        if form is not None:
            self.overrides["form"] = form
        if working_set is not None:
            self.overrides["working_set"] = working_set
        if backend is not None:
            self.overrides["backend"] = backend
        self._filter = self._build()
        self.last_results: list[FilterResult] | None = None
        self.gatekeeper: Gatekeeper | None = None
        if certificate is None:
            certificate = True
        backup = certificate if isinstance(certificate, BackupConfig) else \
            BackupConfig() if check.boolean("certificate", certificate) else None
        if backup is not None:
            limits = self._filter.config.limits
            self.gatekeeper = Gatekeeper(task.num_envs, backup, self._filter.bound,
                                         limits.center_speed_max, limits.dims_max[:2])
        # The last step's certificate (info["cbf"]) and its plan's least margin (m).
        self.certified = np.zeros(task.num_envs, bool)
        self.backup = np.zeros(task.num_envs, bool)
        self.plan_margin = np.full(task.num_envs, np.inf)
        self.promises = PromiseKeeper(task.num_envs, task.core.dt,
                                      None if backup is None else backup.backup_depth)
        if task.generator is None:
            self._refuse_unreachable_target()

    def _refuse_unreachable_target(self) -> None:
        """Refuse a fixed scenario whose target the shield's limits exclude.

        It could not succeed under the shield: its target d_x, d_y lie outside the limits
        (which include the deformation envelope, on the grasp: the box of the sheet held by
        the most squeezed grasp along an axis is the least it can be, less the success
        tolerance), or the sheet held at them by its grasp hangs deeper than d_z^max
        (:func:`~dbb_gym.sim.sheet.held_dims`), so the box cannot be at the target dims and
        within the limits at once.
        """
        limits, template = self._filter.config.limits, self.task.template
        dims = np.asarray(template.target.dims)[:2]
        low, high = np.asarray(limits.dims_min)[:2], np.asarray(limits.dims_max)[:2]
        # The limits hold on the grasp; the box of the sheet hanging from the most squeezed
        # grasp along an axis is the least the box can be along it (a squeezed sheet
        # bulges past its grippers).
        rest = np.asarray(template.sheet.size, dtype=np.float64)
        grasp = self.task.core.grasp
        low = np.maximum(low, [held_dims(template.sheet, grasp, (float(low[0] - rest[0]), 0.0))[0],
                               held_dims(template.sheet, grasp, (0.0, float(low[1] - rest[1])))[1]]
                         ) - self.task.tolerance[1]
        if np.any(dims < low) or np.any(dims > high):
            raise ValueError(
                f"scenario target.dims {dims.tolist()} (x, y) lie outside what the shield "
                f"allows, d_x in [{low[0]:.3g}, {high[0]:.3g}] m and d_y in "
                f"[{low[1]:.3g}, {high[1]:.3g}] m (the filter's limits within "
                f"DEFORMATION_ENVELOPE {DEFORMATION_ENVELOPE} of the rest sheet): the task "
                "could not succeed shielded")
        dx, dy = dims - np.asarray(template.sheet.size)
        sag = float(held_dims(template.sheet, self.task.core.grasp, (float(dx), float(dy)))[2])
        if sag > limits.dims_max[2]:
            raise ValueError(
                f"scenario: held by its grasp ({template.grasp!r}, "
                f"{self.task.num_grippers} grippers) at the target d_x, d_y "
                f"{dims.round(3).tolist()} m, the sheet hangs d_z = {sag:.3f} m, deeper than "
                f"the shield's d_z^max {limits.dims_max[2]:.3g} m (which keeps it off the "
                "floor): the task could not succeed shielded; another grasp (e.g. "
                "'three-short' for three grippers) or a stiffer sheet can")

    def _build(self) -> CBFQPFilter:
        return CBFQPFilter(self.task.model, filter_config(self.task, **self.overrides))

    @property
    def filter(self) -> CBFQPFilter:
        """The task's CBF-QP (with random sheets, each environment's model is given per call)."""
        return self._filter

    def _filter_batch(self, u_n: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                                list[FilterResult]]:
        task = self.task
        snap, core = task.snapshot, task.core
        pos, vel = snap.obstacles
        models = task.models if task.varies_sheet else None
        offline = None
        if self.online is not None:  # kept safe for the online and the offline J
            offline = self._offline_models()
            models = self.online.learn(core.state, core.dt)
        D = self._distances()
        u, results = self.filter.filter_checked(core.state, pos, vel, D, snap.sensed, u_n,
                                                core.dt, models, offline, self._envelope())
        u, results = self._gatekeep(u, u_n, results, D, models)
        if self.online is not None:
            self.online.applied(u, core.state)
        return u, results

    def _envelope(self) -> GraspEnvelope:
        """The grasp the d_x, d_y rows hold; a sagging sheet's may not shrink.

        Where the sag is within ``SAG_MARGIN`` of d_z^max, the rows' lower limit moves up to
        today's spread (the grasp may not shrink: a shorter side sags deeper), and past
        d_z^max above it by :data:`SAG_LIFT` times the excess, so that the rows spread the
        grasp and lift the sheet (the plans have no d_z: docs/safety.md).
        """
        envelope = self.task.snapshot.grasp_envelope
        limits = self.filter.config.limits
        dz, dz_max = self.task.core.state.dims[:, 2], limits.dims_max[2]
        sagging = dz >= dz_max - SAG_MARGIN
        if not sagging.any():
            return envelope
        floor = np.asarray(limits.dims_min[:2]) - SAG_LIFT * np.maximum(dz - dz_max, 0.0)[:, None]
        # the row's d - d^min becomes floor - d^min <= 0: shrinking braked (or spreading)
        dims = np.where(sagging[:, None], np.minimum(envelope.dims, floor), envelope.dims)
        return GraspEnvelope(dims, envelope.dims_rate, envelope.gain)

    def _distances(self) -> NDArray[np.float64]:
        """``(B, K)`` the step's D_j: :func:`shield_distances` plus the tube margin.

        First checks the last step's promises against the measured state
        (:class:`PromiseKeeper`), which also widens the tube by the prediction error seen.
        """
        task = self.task
        D = shield_distances(task)
        if self.gatekeeper is None:
            return D
        dz_max = self.filter.config.limits.dims_max[2]
        self.promises.check(task.core.state, task.snapshot.obstacles[0],
                            task.snapshot.sensed, dz_max)
        self.promises.promise(D)
        return D + self.promises.tube[:, None]

    def _gatekeep(self, u: NDArray[np.float64], u_n: NDArray[np.float64],
                  results: list[FilterResult], D: NDArray[np.float64], models: Any = None
                  ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """The CBF-QP's inputs ``u`` certified, or replaced by the backup (module docstring).

        ``D``: the step's :func:`shield_distances`; ``models``: the J each environment's
        plan is predicted with (default: the task's).
        """
        if self.gatekeeper is None:
            self.certified[:] = False
            self.backup[:] = False
            return u, results
        task, snap = self.task, self.task.snapshot
        if models is None:
            models = self._offline_models()
        J = np.stack([m.interaction_matrix for m in models])
        pos, vel = snap.obstacles
        # The plan's model has no d_z: near d_z^max a relaxed answer (its d_z rows among
        # the first given up) is not applied and the backup holds the sides
        # (docs/design.md section 15, A sagging sheet).
        dz_max = self.filter.config.limits.dims_max[2]
        sagging = task.core.state.dims[:, 2] >= dz_max - SAG_MARGIN
        relaxed = np.array([r.status != "optimal" for r in results], np.bool_)
        # Past d_z^max the backup must not hold a side that spreads to lift the sheet.
        sunk = task.core.state.dims[:, 2] > dz_max
        cert = self.gatekeeper(task.core.state, pos, vel, D, snap.sensed, u, task.core.dt, J,
                               admissible=~((sagging | self.promises.broken) & relaxed),
                               hold_sides=sagging & ~sunk, safest=self.promises.unsafe)
        self.certified, self.backup, self.plan_margin = cert.certified, cert.backup, cert.margin
        self.certified &= ~self.promises.broken
        self.promises.remember(task.core.state, cert.u, J, D, snap.sensed, self.certified)
        results = [replace(r, correction=float(np.linalg.norm(cert.u[i] - u_n[i])))
                   if cert.backup[i] else r for i, r in enumerate(results)]
        return cert.u, results

    def _shorter_sides(self) -> NDArray[np.float64]:
        """``(B,)`` each environment's sheet's shorter side (m)."""
        return np.array([min(sc.sheet.size) for sc in self.task.core.scenarios])

    def _offline_models(self) -> list[Any]:
        """Each environment's offline (identified) DBB model."""
        task = self.task
        return list(task.models) if task.varies_sheet else [task.model] * task.num_envs

    def _offline_priors(self) -> NDArray[np.float64]:
        """``(B, 4, 3)`` each environment's offline J."""
        return np.stack([m.interaction_matrix for m in self._offline_models()])

    def reset(self, env_indices: Any = None) -> None:
        """Forget the warm starts (and stall histories) of some (default: all) environments."""
        self.filter.reset(env_indices)
        self.promises.reset(env_indices)
        if self.gatekeeper is not None:
            self.gatekeeper.reset(env_indices)
        if self.resolver is not None:  # a new episode (and sheet): its history and side
            idx = slice(None) if env_indices is None else env_indices
            self.resolver.reset(idx)
            self.resolver.set_side(self._shorter_sides()[idx], idx)
        if self.online is not None:  # a new episode (and sheet): back to its offline J
            idx = slice(None) if env_indices is None else env_indices
            self.online.set_prior(self._offline_priors()[idx], idx)
            self.online.reset(idx)

    def _resolve(self, u_n: NDArray[np.float64]) -> NDArray[np.float64]:
        """The proposed input after the deadlock resolution (unchanged without it)."""
        if self.resolver is None:
            return u_n
        core, snap = self.task.core, self.task.snapshot
        state = core.state
        pushed = self.resolver(state.center, state.yaw, state.dims, core.targets.position,
                               snap.obstacles[0], shield_distances(self.task), snap.sensed, u_n)
        return np.clip(pushed, -self.task.scale, self.task.scale)

    # ---------------------------------------------------------------- filtering
    def filter_actions(self, actions: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """Safe normalised actions ``(B, dim)`` for validated normalised ones.

        In ``"grippers"`` mode the joint gripper action a is projected on u by least
        squares through eq. (9) (``u = G^+ (a - f)``), filtered, and mapped back according
        to ``residual``.
        """
        task = self.task
        if task.action_mode == "dbb":
            u, results = self._filter_batch(self._resolve(actions * task.scale))
            return np.clip(u / task.scale, -1.0, 1.0), results
        G, f = task.snapshot.gripper_map
        a = actions * task.gripper_scale
        u_n = np.einsum("bij,bj->bi", task.snapshot.gripper_map_inverse, a - f)
        u_n = np.clip(u_n, -task.scale, task.scale)
        u, results = self._filter_batch(self._resolve(u_n))
        if self.residual == "drop":
            safe = np.einsum("bij,bj->bi", G, u) + f
        else:
            safe = a + np.einsum("bij,bj->bi", G, u - u_n)
        return np.clip(safe / task.gripper_scale, -1.0, 1.0), results

    def certify(self, actions: NDArray[np.float64], dtype: Any = np.float64
                ) -> NDArray[np.float64]:
        """Filter the actions the task is about to apply (called by the task).

        The safe action is rounded to ``dtype``, the dtype of the action it replaces (the
        action space's float32 for a policy's action), as a safe action handed through the
        wrapper stack would be; :attr:`last_results` keeps the filter's report.
        """
        safe, self.last_results = self.filter_actions(actions)
        return safe.astype(dtype).astype(np.float64)

    # ---------------------------------------------------------------- info["cbf"]
    def clear_record(self) -> None:
        """Forget the last step's report (a wrapper does before stepping what it wraps)."""
        self.last_results = None

    def record(self, results: list[FilterResult] | None = None) -> dict[str, NDArray[Any]]:
        """The ``info["cbf"]`` record of a step as ``(B,)`` arrays (default: the last step)."""
        results = self._results(results)
        out = {key: np.array([getattr(r, key) for r in results])
               for key in FilterResult.__dataclass_fields__}
        if not self.timing:
            out["solve_time"] = np.zeros(len(results))
        n = len(results)
        out["resolving"] = self._resolving(n)
        out["certified"] = self.certified[:n].copy()
        out["backup"] = self.backup[:n].copy()
        out.update(self.promises.record(n))
        return out

    def record_of(self, i: int, results: list[FilterResult] | None = None) -> dict[str, Any]:
        """Environment i's ``info["cbf"]`` (plain Python values)."""
        out = self._results(results)[i].to_dict()
        if not self.timing:
            out["solve_time"] = 0.0
        out["resolving"] = bool(self._resolving(i + 1)[i])
        out["certified"] = bool(self.certified[i])
        out["backup"] = bool(self.backup[i])
        out.update({key: value[i].item() for key, value in self.promises.record(i + 1).items()})
        return out

    def _resolving(self, n: int) -> NDArray[np.bool_]:
        """``(n,)`` whether the deadlock push was on in the last step."""
        if self.resolver is None:
            return np.zeros(n, bool)
        return self.resolver.active[:n].copy()

    def _results(self, results: list[FilterResult] | None) -> list[FilterResult]:
        """The given results, else the last step's."""
        results = self.last_results if results is None else results
        if results is None:
            raise RuntimeError("no action has reached the task since the shield's record "
                               "was cleared (clear_record)")
        return results


class DecentralisedShield(Shield):
    """The shield split per gripper (:mod:`dbb_gym.cbf.decentralised`), grippers mode.

    Each gripper keeps its share of the CBF rows of the obstacles it builds rows for
    (``sensing``) and of the limit rows, in a 2-variable QP: with ``shares="agreed"`` the
    shares are centred on the box's CBF-QP answer the gripper computes from the broadcast
    proposals, and its QP starts from its part of that answer; with ``"fixed"`` they are
    fixed by the grippers' contributions and its QP starts from its own proposal.
    ``info["cbf"]``: ``status`` is ``"relaxed"`` when any gripper's QP (or, agreed, the
    box's QP it solved) had to relax and ``"fallback"`` when a box's QP braked, ``slack``
    the share of grippers that relaxed, ``correction`` ``|a_safe - a|`` (physical units,
    joint), ``active`` the rows active over all grippers.

    Args:
        task: a ``"grippers"``-mode task batch.
        margin: each joint row kept with ``margin |W_r|`` to spare (>= 0, m/s^2).
        timing: as :class:`Shield`.
        backend: as :class:`Shield`.
        shares: the rule of :data:`~dbb_gym.cbf.decentralised.SHARE_RULES`.
        sensing: ``"own"`` (each gripper builds the rows of the obstacles in its own range)
            or ``"shared"`` (the grippers also broadcast what they sense: every gripper
            builds the rows of every obstacle any of them senses),
            :data:`~dbb_gym.engine.config.SENSING`.
    """

    def __init__(self, task: TaskBatch, margin: float = 0.0, timing: bool = False,
                 backend: str | None = None, shares: str = "agreed",
                 sensing: str = "own") -> None:
        if task.action_mode != "grippers":
            raise ValueError("the decentralised shield filters the grippers' own "
                             f"accelerations: action_mode must be 'grippers', got "
                             f"{task.action_mode!r}")
        super().__init__(task, timing=timing, backend=backend)
        self.margin = check.non_negative("margin", margin)
        self.shares = check.one_of("shares", shares, SHARE_RULES)
        self.sensing = check.one_of("sensing", sensing, SENSING)

    def filter_actions(self, actions: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """Safe normalised joint actions ``(B, 2N)``, each gripper's part from its own QP."""
        task = self.task
        snap, state = task.snapshot, task.core.state
        G, f = snap.gripper_map
        G_pinv = snap.gripper_map_inverse
        a = actions * task.gripper_scale
        pos, vel = snap.obstacles
        D = self._distances()
        sees = self.gripper_senses()
        models = self._offline_models()
        grasp = self._envelope()
        safe = np.empty_like(a)
        results = []
        for b in range(task.num_envs):
            safe[b], result = filter_team(
                self.filter, state, b, (pos[b], vel[b], D[b]), sees[b], G[b], f[b], a[b],
                task.core.dt, models[b], task.gripper_scale, self.shares, self.margin,
                G_pinv[b], (grasp.dims[b], grasp.dims_rate[b], grasp.gain[b]))
            results.append(result)
        safe = self._gatekeep_joint(safe, a, results, D)
        return np.clip(safe / task.gripper_scale, -1.0, 1.0), results

    def _gatekeep_joint(self, safe: NDArray[np.float64], a: NDArray[np.float64],
                        results: list[FilterResult], D: NDArray[np.float64]
                        ) -> NDArray[np.float64]:
        """The grippers' joint answer certified, or each gripper's part of the backup.

        Every gripper computes the same gatekeeper from the box state, the broadcast
        proposals and the union of the grippers' detections: the box input the joint
        answer expresses (``u = G^+ (a - f)``) is certified, or replaced by the backup,
        of which each gripper applies its part ``G u + f``.
        """
        task = self.task
        G, f = task.snapshot.gripper_map
        u = np.clip(np.einsum("bij,bj->bi", task.snapshot.gripper_map_inverse, safe - f),
                    -task.scale, task.scale)
        out, _ = self._gatekeep(u, u, results, D)
        if self.gatekeeper is None:
            return safe
        safe = np.where(self.backup[:, None], np.einsum("bij,bj->bi", G, out) + f, safe)
        for i in np.flatnonzero(self.backup):
            results[i] = replace(results[i],
                                 correction=float(np.linalg.norm(safe[i] - a[i])))
        return safe

    def gripper_senses(self) -> NDArray[np.bool_]:
        """``(B, N, K)`` the obstacles each gripper builds rows for (``sensing``)."""
        own = self.task.snapshot.sensed_by_gripper
        if self.sensing == "own":
            return own
        return np.broadcast_to(own.any(axis=1, keepdims=True), own.shape).copy()
