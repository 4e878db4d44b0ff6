"""The CBF-QP safety filter, Section IV-C of the paper (eqs. 31, 34, 35).

``min sum_i k_wi (u_i - u_ni)^2`` subject to the CBF rows of every sensed obstacle and
virtual point (eq. 25, :mod:`dbb_gym.cbf.rows`), the stretch and speed limits
(eqs. 34-35) and ``|u|_inf <= alpha``; solved with OSQP.

Departures from the paper, each for a reason (docs/design.md §8):

* Eq. (34)/(35) bound the world velocity of the centroid with the BB-frame input; here
  the rows bound ``c' + dt R [u4, u5]`` (c' is a world velocity).
* Every CBF row is normalised by the norm of its gradient; rows that no input in the box
  ``|u|_inf <= alpha`` can make active are pruned (exact: ``alpha |a|_1 <= b``).
* Screening: the QP holds a fixed working set of ``working_set`` CBF rows (the most
  violated at u_n); after each solve all rows are checked and violated ones swapped in,
  until the solution satisfies every row. The result is the QP over all rows, with a
  workspace of fixed size that is set up once, updated and warm-started.
* Optional recovery rows (``FilterConfig.recovery_rate``, set by the environments): an
  exponential CBF on ``|r| - D`` per (point, obstacle) pair, so that a box inside D is
  pushed out where the rows of eq. (25) have lost their input gain
  (:mod:`dbb_gym.cbf.rows`); for a point inside D only its recovery row is kept.
* Optional exponential-CBF deformation rows (``FilterConfig.dims_barrier_rate``) in
  place of eq. (34)'s one-horizon bound on d.
* Optional deformation limits on the grasp (a :class:`GraspEnvelope` per call, as the
  environments' shield passes): the d_x, d_y rows of eq. (34) and their rate bound then
  hold on the grippers' spread along the box's axes, which eq. (9) moves by exactly u's
  stretch inputs, instead of on the mesh's box, which a folding sheet barely shrinks.
* Infeasibility is handled, never raised: if the hard QP has no solution (or a row with
  zero gradient is violated, e.g. at rest inside D), a relaxed QP adds two slacks, one
  shared by the CBF rows (in the units of the unnormalised rows, h') and one by the limit
  rows, with a squared penalty ``slack_penalty``; if that fails too, a braking input
  (decelerating c, d and theta) is returned. With ``staged_relaxation`` (the
  environments' shield) a relaxed QP with the limit rows' slack alone, the CBF rows hard,
  comes first (collision avoidance outranks the stretch and speed limits), and a
  zero-gradient row is left out of the QP and reported instead of relaxing the rest.
  No solution whose OSQP status is not "solved" is ever applied.

Each call reports, per environment, a :class:`FilterResult`: ``status`` ("optimal" |
"relaxed" | "fallback"), ``slack`` (largest slack used: h' units for the CBF rows, the
row's own units, m/s^2 or rad/s^2, for the limit rows), ``cbf_slack`` (the CBF rows'
slack alone), ``correction``
(``|u_safe - u_nominal|_2``), ``active`` (CBF and limit rows active at the solution) and
``solve_time`` (s, row assembly and solves).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.cbf import compiled_filter, compiled_rows, dense_qp
from dbb_gym.cbf.rows import CBF_FORMS, ClassK, cbf_rows
from dbb_gym.model.bbox import DBBState
from dbb_gym.model.dbb import DBBModel, rotation_2d
from dbb_gym.model.virtual_points import face_points
from dbb_gym.sim import kernels

STATUSES = ("optimal", "relaxed", "fallback")
QP_BACKENDS = ("auto", "osqp", "active-set")
_FEASIBILITY_TOL = 1e-5  # accepted row violation after a solve (normalised units)
_ACTIVE_TOL = 1e-4  # a row within this of its bound counts as active
_LIMIT_ROWS = 8  # d'' (3), theta'' (1), world c'' (2), d''_xy for the d' bound (2)
#: The limit rows that depend on J (d'', theta'', d''_xy): a second model adds these.
PAIRED_LIMIT_ROWS = np.array([0, 1, 2, 3, 6, 7])
#: ... and those that still do when a :class:`GraspEnvelope` holds d_x, d_y (d_z, theta).
PAIRED_LIMIT_ROWS_GRASP = np.array([2, 3])
_GRASP_ROWS = (0, 1, 6, 7)  # the rows of d_x, d_y and of their rate a GraspEnvelope holds


@dataclass(frozen=True)
class GraspEnvelope:
    """What the deformation limits on d_x, d_y hold, per environment: the grasp itself.

    The grippers' spread along the box's x and y axes (the largest BB coordinate of a
    gripper minus the smallest), in the sheet's units: ``dims = gain * spread`` with
    ``gain`` = the rest sheet's side over the rest grasp's spread (1 for every grasp whose
    grippers reach both ends of each side), so that the limits of d_x, d_y apply to it
    unchanged. Eq. (9) moves the spread by exactly u's stretch inputs (``spread'' = u_d``:
    the gripper at each end accelerates by ``+-u_d / 2``), so its rows are exact, with no
    model error: no input sequence folds the grasp outside the limits.

    Attributes:
        dims: ``(B, 2)`` ``gain * spread`` (m).
        dims_rate: ``(B, 2)`` its rate (m/s; the grippers' own velocities).
        gain: ``(B, 2)`` d(dims)'' / du_d.
    """

    dims: NDArray[np.float64]
    dims_rate: NDArray[np.float64]
    gain: NDArray[np.float64]

    def limit_inputs(self, dims: NDArray[np.float64], dims_rate: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The box's ``(B, 3)`` d and d' with d_x, d_y (and rates) the grasp's."""
        d, rate = np.array(dims, dtype=np.float64), np.array(dims_rate, dtype=np.float64)
        d[:, :2], rate[:, :2] = self.dims, self.dims_rate
        return d, rate

    def matrices(self, limit_matrix: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(B, 8, 5)`` limit matrices with the grasp's rows: ``gain * u_d``."""
        A = np.array(limit_matrix, dtype=np.float64)
        A[:, _GRASP_ROWS, :] = 0.0
        for row, axis in zip(_GRASP_ROWS, (0, 1, 0, 1), strict=True):
            A[:, row, axis] = self.gain[:, axis]
        return A


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of eqs. (34)-(35).

    Attributes:
        dims_max: ``(3,)`` d^max (m). dims_min: ``(3,)`` d^min (m).
        yaw_rate_max: theta'^max = -theta'^min (rad/s).
        center_speed_max: c'^max = -c'^min per horizontal world axis (m/s).
        dims_rate_max: bound on |d'_x|, |d'_y| (m/s); ``None``: none (the paper). Not in
            the paper: the environments' shield sets it so that an arbitrary (e.g. random)
            policy cannot fold or tear the sheet faster than the box model describes.
    """

    dims_max: tuple[float, float, float] = (4.0, 6.0, 1.5)
    dims_min: tuple[float, float, float] = (0.5, 1.0, 0.1)
    yaw_rate_max: float = np.pi
    center_speed_max: float = 0.5
    dims_rate_max: float | None = None

    def __post_init__(self) -> None:
        hi = check.finite_array("limits.dims_max", self.dims_max, (3,))
        lo = check.finite_array("limits.dims_min", self.dims_min, (3,))
        if np.any(lo <= 0) or np.any(hi <= lo):
            raise ValueError(f"limits need 0 < dims_min < dims_max, got dims_min = "
                             f"{lo.tolist()}, dims_max = {hi.tolist()}")
        object.__setattr__(self, "dims_max", tuple(hi.tolist()))
        object.__setattr__(self, "dims_min", tuple(lo.tolist()))
        check.positive("limits.yaw_rate_max", self.yaw_rate_max)
        check.positive("limits.center_speed_max", self.center_speed_max)
        if self.dims_rate_max is not None:
            check.positive("limits.dims_rate_max", self.dims_rate_max)


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of the CBF-QP (paper V-B values by default).

    Attributes:
        alpha: alpha_l, bound of |u|_inf (m/s^2) and, unless ``braking`` is set, the
            braking deceleration of the CBF (eq. 24).
        braking: braking deceleration of the CBF when it should differ from the input
            bound (m/s^2); ``None``: ``alpha`` (the paper uses one alpha_l for both).
        input_bound: ``(5,)`` per-component bound on |u_i| replacing ``alpha`` in the box
            constraint (the environments' action scales); ``None``: alpha for all.
        class_k: epsilon of eq. (25).
        weights: ``(5,)`` k_w of eq. (31), positive, summing to 1.
        limits: the limits of eqs. (34)-(35).
        num_points: number L of virtual points (nearest lattice count is used).
        box_dims: nominal box dimensions that set the lattice of virtual points (m).
        form: CBF derivative, ``"exact"`` or ``"paper"`` (:mod:`dbb_gym.cbf.rows`).
        limit_horizon: dt of eqs. (34)-(35) (s); ``None``: the control period.
        working_set: CBF rows held in the QP at once (screening).
        slack_penalty: weight rho of the squared slacks in the relaxed QP.
        recovery_rate: omega (1/s) of the recovery rows
            ``h_0'' >= -2 omega h_0' - omega^2 h_0`` added for every (point, obstacle)
            pair, ``h_0 = |r| - D`` (:mod:`dbb_gym.cbf.rows`); ``None``: none (the
            paper). Not in the paper: the environments' shield sets it, so that a box
            that model error has carried inside D is pushed back out.
        dims_barrier_rate: omega_d (1/s); when set, the d rows of eq. (34) become the
            exponential CBF rows ``d'' >= -2 omega_d d' - omega_d^2 (d - d^min)`` and
            ``d'' <= -2 omega_d d' + omega_d^2 (d^max - d)``, which brake the deformation
            before the limit instead of within one horizon; ``None``: eq. (34) (the
            paper). Not in the paper: the environments' shield sets it (docs/safety.md).
        backend: the QP solver: ``"osqp"`` (the paper's; set up once, updated and
            warm-started), ``"active-set"`` (:mod:`dbb_gym.cbf.dense_qp`, exact, for
            these small dense QPs; with numba the rows and the QP logic of all B
            environments run compiled in one call) or ``"auto"`` (the default:
            ``"active-set"`` when numba is installed, else ``"osqp"``). Both agree to 1e-6
            (``tests/test_filter_backends.py``).
        staged_relaxation: when the hard QP is infeasible, first relax only the limit
            rows, keeping the CBF rows hard, and relax those too only if that fails;
            ``False``: one relaxed QP with slacks on both (the presets, whose paper
            barrier cannot recover from inside D without relaxing its rows). The
            environments' shield, which has recovery rows, sets it (docs/safety.md).
    """

    alpha: float = 10.0
    braking: float | None = None
    input_bound: tuple[float, float, float, float, float] | None = None
    class_k: ClassK = field(default_factory=ClassK)
    weights: tuple[float, float, float, float, float] = (0.2, 0.2, 0.1, 0.25, 0.25)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    num_points: int = 488
    box_dims: tuple[float, float, float] = (2.0, 3.0, 1.0)
    form: str = "exact"
    limit_horizon: float | None = None
    working_set: int = 32
    slack_penalty: float = 100.0
    recovery_rate: float | None = None
    dims_barrier_rate: float | None = None
    staged_relaxation: bool = False
    backend: str = "auto"

    def __post_init__(self) -> None:
        check.one_of("backend", self.backend, QP_BACKENDS)
        check.positive("alpha", self.alpha)
        if self.braking is not None:
            check.positive("braking", self.braking)
        if self.input_bound is not None:
            bound = check.finite_array("input_bound", self.input_bound, (5,))
            if np.any(bound <= 0):
                raise ValueError(f"input_bound must be > 0, got {bound.tolist()}")
            object.__setattr__(self, "input_bound", tuple(bound.tolist()))
        w = check.finite_array("weights", self.weights, (5,))
        if np.any(w <= 0) or abs(w.sum() - 1.0) > 1e-6:
            raise ValueError(f"weights must be > 0 and sum to 1, got {w.tolist()}")
        object.__setattr__(self, "weights", tuple(w.tolist()))
        check.integer_at_least("num_points", self.num_points, 8)
        check.integer_at_least("working_set", self.working_set, 1)
        check.positive("slack_penalty", self.slack_penalty)
        if self.form not in CBF_FORMS:
            raise ValueError(f"form must be one of {CBF_FORMS}, got {self.form!r}")
        if self.limit_horizon is not None:
            check.positive("limit_horizon", self.limit_horizon)
        if self.recovery_rate is not None:
            check.positive("recovery_rate", self.recovery_rate)
        if self.dims_barrier_rate is not None:
            check.positive("dims_barrier_rate", self.dims_barrier_rate)


#: A step counts as one of the shield's interventions when its correction
#: ``|a_safe - a|`` (``info["cbf"]["correction"]``) exceeds this: above the QP's round-off.
INTERVENTION_THRESHOLD = 1e-9


@dataclass(frozen=True)
class FilterResult:
    """What the filter did on one step of one environment (see the module docstring)."""

    status: str
    slack: float
    correction: float
    active: int
    solve_time: float
    cbf_slack: float = 0.0
    reason: str = ""  # why a "fallback" was applied ("" otherwise)

    def to_dict(self) -> dict[str, Any]:
        """The ``info["cbf"]`` form."""
        return {"status": self.status, "slack": self.slack, "correction": self.correction,
                "active": self.active, "solve_time": self.solve_time,
                "cbf_slack": self.cbf_slack, "reason": self.reason}


def _reason(code: int) -> str:
    """The compiled filter's reason for a status code (a fallback's only cause there)."""
    return "no relaxed QP was solved" if STATUSES[code] == "fallback" else ""


def _limit_matrix(model: DBBModel) -> NDArray[np.float64]:
    """The model's rows of the limits' matrix (eqs. 34-35); the c'' rows are set per yaw."""
    J_ext = model.extended_matrix
    A = np.zeros((_LIMIT_ROWS, 5))
    A[:4] = J_ext[:4]  # d'' (3 rows), theta'' (1 row)
    A[6:8] = J_ext[:2]  # d''_x, d''_y (rate bound)
    return A


def _dense_csc(A: NDArray[np.float64]) -> sp.csc_matrix:
    """CSC matrix that stores every entry, zeros included (a fixed OSQP pattern)."""
    m, n = A.shape
    return sp.csc_matrix((A.ravel(order="F"), np.tile(np.arange(m), n),
                          np.arange(0, m * n + 1, m)), shape=(m, n))


class _Workspace:
    """An OSQP problem of fixed size, set up once and updated each solve."""

    error = ""  # the last exception OSQP raised, if any

    def __init__(self, p_diag: NDArray[np.float64], num_rows: int) -> None:
        n = p_diag.size
        self.A = np.zeros((num_rows, n))
        self.A[np.arange(num_rows), np.arange(num_rows) % n] = 1.0  # representative values
        self.solver = osqp.OSQP()
        self.solver.setup(
            P=sp.triu(sp.diags(p_diag), format="csc"), q=np.zeros(n), A=_dense_csc(self.A),
            l=np.full(num_rows, -np.inf), u=np.full(num_rows, np.inf), verbose=False,
            eps_abs=1e-8, eps_rel=1e-8, polishing=True, warm_starting=True, max_iter=4000,
        )

    def solve(self, q: NDArray[np.float64], A: NDArray[np.float64], lo: NDArray[np.float64],
              hi: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The solution, or None: not "solved", not finite, or OSQP raised (``error``)."""
        try:
            self.solver.update(q=q, Ax=A.ravel(order="F"), l=lo, u=hi)
            result = self.solver.solve(raise_error=False)
        except Exception as err:  # noqa: BLE001 - solver trouble must not end the episode
            self.error = f"OSQP raised {type(err).__name__}: {err}"
            return None
        if result.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            return None
        x = np.asarray(result.x, dtype=np.float64)
        return x if np.isfinite(x).all() else None


class _DenseWorkspace:
    """The same QP solved exactly by the dense active-set method (no state to keep)."""

    error = ""  # it raises nothing (numpy only)

    def __init__(self, p_diag: NDArray[np.float64], num_rows: int) -> None:
        self.p_diag = np.asarray(p_diag, dtype=np.float64)

    def solve(self, q: NDArray[np.float64], A: NDArray[np.float64], lo: NDArray[np.float64],
              hi: NDArray[np.float64]) -> NDArray[np.float64] | None:
        x = dense_qp.solve(self.p_diag, q, A, lo, hi)
        return x if x is None or np.isfinite(x).all() else None


_WORKSPACES: dict[str, type[_Workspace] | type[_DenseWorkspace]] = {
    "osqp": _Workspace, "active-set": _DenseWorkspace}


class CBFQPFilter:
    """Safety filter: the closest input to u_n that satisfies the CBF and limit rows.

    Usable without any environment: give it the DBB state, the obstacles, u_n and the
    control period. One OSQP workspace pair is kept per batch entry (warm starts follow
    each environment).

    Args:
        model: identified DBB model (J).
        config: filter parameters.
    """

    def __init__(self, model: DBBModel, config: FilterConfig | None = None) -> None:
        self.model = model
        self.config = config or FilterConfig()
        backend = self.config.backend
        if backend == "auto":
            backend = "active-set" if kernels.AVAILABLE else "osqp"
        self.backend = backend  # the one used
        self.points = face_points(self.config.num_points, self.config.box_dims)
        # per environment: (limit rows, workspaces), rebuilt when the row count changes
        self._workspaces: list[tuple[int, tuple[_Workspace | _DenseWorkspace, ...]] | None] = []
        self._limit_matrix = _limit_matrix(model)
        self._batch_matrices: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._batch_models: tuple[DBBModel, ...] = ()  # the models _batch_matrices hold
        self._kernel_constants: tuple[Any, ...] | None = None
        cfg = self.config
        self._bound = np.asarray(cfg.input_bound if cfg.input_bound else (cfg.alpha,) * 5)
        self._dims_min_scaled = 2.0 * np.asarray(self.config.limits.dims_min)
        self._dims_max_scaled = 2.0 * np.asarray(self.config.limits.dims_max)

    @property
    def bound(self) -> NDArray[np.float64]:
        """``(5,)`` the bound on |u_i| (``input_bound``, else alpha)."""
        return self._bound.copy()

    @property
    def num_points(self) -> int:
        """Number L of virtual points."""
        return int(self.points.shape[0])

    def _new_workspaces(self, limit_rows: int = _LIMIT_ROWS
                        ) -> tuple[_Workspace | _DenseWorkspace, ...]:
        """The hard QP's workspace, the relaxed QP's, and (staged) the limit-relaxed QP's.

        Each stage has its own: an infeasible solve leaves OSQP's step size adapted to the
        infeasibility, which made the next stage's solve in the same workspace stop at its
        iteration limit.
        """
        cfg = self.config
        workspace = _WORKSPACES[self.backend]
        w = 2.0 * np.asarray(cfg.weights)
        hard = workspace(w, cfg.working_set + limit_rows + 5)
        p_relaxed, m_relaxed = np.r_[w, cfg.slack_penalty, cfg.slack_penalty], \
            cfg.working_set + 2 * limit_rows + 5 + 2
        relaxed = workspace(p_relaxed, m_relaxed)
        if not cfg.staged_relaxation:
            return hard, relaxed
        return hard, relaxed, workspace(p_relaxed, m_relaxed)

    def _workspace(self, k: int, limit_rows: int = _LIMIT_ROWS
                   ) -> tuple[_Workspace | _DenseWorkspace, ...]:
        while len(self._workspaces) <= k:
            self._workspaces.append(None)
        held = self._workspaces[k]
        if held is None or held[0] != limit_rows:
            held = (limit_rows, self._new_workspaces(limit_rows))
            self._workspaces[k] = held
        return held[1]

    def reset(self, env_indices: Any = None) -> None:
        """Forget the warm starts of some (default: all) environments.

        Call it when an environment starts a new episode: the filter's answers then depend
        only on the episode, not on what the solver saw before (reproducible rollouts).
        """
        if env_indices is None:
            self._workspaces = []
            return
        for k in np.atleast_1d(env_indices):
            if k < len(self._workspaces):
                self._workspaces[k] = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_workspaces"] = []  # OSQP workspaces do not pickle; rebuilt on demand
        return state

    # ------------------------------------------------------------------ public API
    def __call__(
        self,
        state: DBBState,
        obstacle_positions: NDArray[np.float64],
        obstacle_velocities: NDArray[np.float64],
        safety_distances: NDArray[np.float64],
        u_nominal: NDArray[np.float64],
        dt: float,
        sensed: NDArray[np.bool_] | None = None,
        models: Sequence[DBBModel] | None = None,
        also_models: Sequence[DBBModel] | None = None,
        envelope: GraspEnvelope | None = None,
    ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """Filter a batch of nominal inputs.

        Args:
            state: ``DBBState`` of B boxes.
            obstacle_positions: ``(B, K, 3)`` centres q_j (m).
            obstacle_velocities: ``(B, K, 3)`` velocities (m/s).
            safety_distances: ``(K,)`` or ``(B, K)`` D_j (m).
            u_nominal: ``(B, 5)`` nominal inputs (eq. 18).
            dt: control period (s); the default horizon of eqs. (34)-(35).
            sensed: ``(B, K)`` obstacles within the sensing range (default: all).
            models: each environment's DBB model (B of them; default: this filter's
                model for all), for batches of different sheets or grasps.
            also_models: a second model per environment that the input must be safe for
                too (its CBF rows and J-dependent limit rows are added); every row is
                linear in J, so the input is then safe for every J between the two.
            envelope: the grasp the d_x, d_y limits hold on (:class:`GraspEnvelope`);
                default: the box's d (eq. 34 as printed).

        Returns:
            ``(u_safe (B, 5), results)`` with one :class:`FilterResult` per environment.
        """
        b = state.yaw.shape[0]
        arrays = {f"state.{part}": check.float_array(f"state.{part}", getattr(state, part))
                 for part in ("center", "dims", "yaw", "center_rate", "dims_rate", "yaw_rate")}
        u_n = arrays["u_nominal"] = check.float_array("u_nominal", u_nominal, (b, 5))
        q = arrays["obstacle_positions"] = check.float_array(
            "obstacle_positions", obstacle_positions, (b, None, 3))
        k = q.shape[1]
        qd = arrays["obstacle_velocities"] = check.float_array(
            "obstacle_velocities", obstacle_velocities, (b, k, 3))
        D = arrays["safety_distances"] = check.float_array("safety_distances", safety_distances)
        check.all_finite(arrays)
        if D.shape != (b, k):
            D = np.broadcast_to(D, (b, k))
        mask = np.ones((b, k), bool) if sensed is None else np.asarray(sensed, bool)
        if mask.shape != (b, k):
            raise ValueError(f"sensed must have shape ({b}, {k}), got {mask.shape}")
        dt = check.positive("dt", dt)
        for name, given in (("models", models), ("also_models", also_models)):
            if given is not None and len(given) != b:
                raise ValueError(f"{name}: need one per environment ({b}), got {len(given)}")
        if envelope is not None:
            for part in ("dims", "dims_rate", "gain"):
                check.all_finite({f"envelope.{part}": check.float_array(
                    f"envelope.{part}", getattr(envelope, part), (b, 2))})
        return self.filter_checked(state, q, qd, D, mask, u_n, dt, models, also_models,
                                   envelope)

    def filter_checked(
        self, state: DBBState, q: NDArray[np.float64], qd: NDArray[np.float64],
        D: NDArray[np.float64], mask: NDArray[np.bool_], u_n: NDArray[np.float64], dt: float,
        models: Sequence[DBBModel] | None = None,
        also_models: Sequence[DBBModel] | None = None,
        envelope: GraspEnvelope | None = None,
    ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """:meth:`__call__` on inputs already checked, without checking them again.

        Float64 arrays of the shapes ``__call__`` names, finite, ``D`` and ``mask`` (the
        sensed obstacles) ``(B, K)``, ``dt > 0``. The shield's path (its arrays are the
        engine's own, checked where they are made); what leaves is still guarded (no input
        non-finite or outside the box).
        """
        b = u_n.shape[0]
        if self.backend == "active-set" and kernels.AVAILABLE:
            u_out, results = self._filter_batch(state, q, qd, D, mask, u_n, dt, models,
                                                also_models, envelope)
            return self._guarded(u_out, results, state, u_n, dt, models)
        u_out = np.empty((b, 5))
        results = []
        for e in range(b):
            sel = mask[e]
            grasp = None if envelope is None else (envelope.dims[e], envelope.dims_rate[e],
                                                   envelope.gain[e])
            try:
                u_out[e], res = self.solve(
                    state.center[e], state.dims[e], float(state.yaw[e]), state.center_rate[e],
                    state.dims_rate[e], float(state.yaw_rate[e]), q[e, sel], qd[e, sel],
                    D[e, sel], u_n[e], dt, env_index=e,
                    model=None if models is None else models[e],
                    also_model=None if also_models is None else also_models[e], grasp=grasp)
            except Exception as err:  # noqa: BLE001 - e.g. OSQP's setup: brake instead
                self.reset([e])
                u_out[e] = np.nan  # replaced by the braking input below
                res = FilterResult("fallback", 0.0, 0.0, 0, 0.0, 0.0,
                                   f"solver raised {type(err).__name__}: {err}")
            results.append(res)
        return self._guarded(u_out, results, state, u_n, dt, models)

    def _guarded(self, u: NDArray[np.float64], results: list[FilterResult], state: DBBState,
                 u_n: NDArray[np.float64], dt: float, models: Sequence[DBBModel] | None
                 ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """No input leaves the filter non-finite or outside the box.

        Such an entry becomes the braking fallback (zero if even that is not finite), its
        reason reported.
        """
        # NaN compares False: one test catches non-finite entries and entries out of the box.
        inside = np.abs(u) <= self._bound * (1 + 1e-9) + 1e-9
        if inside.all():
            return u, results
        for e in np.flatnonzero(~inside.all(axis=1)).tolist():
            brake = self.braking_input(float(state.yaw[e]), state.center_rate[e],
                                       state.dims_rate[e], float(state.yaw_rate[e]), dt,
                                       None if models is None else models[e])
            u[e] = brake if np.isfinite(brake).all() else 0.0
            old = results[e]
            reason = old.reason or "the solver's input was not finite or outside the box"
            results[e] = FilterResult("fallback", old.slack, float(np.linalg.norm(u[e] - u_n[e])),
                                      old.active, old.solve_time, old.cbf_slack, reason)
        return u, results

    def constraint_rows(
        self, center: NDArray[np.float64], dims: NDArray[np.float64], yaw: float,
        center_rate: NDArray[np.float64], dims_rate: NDArray[np.float64], yaw_rate: float,
        q: NDArray[np.float64], qd: NDArray[np.float64], D: NDArray[np.float64],
        model: DBBModel | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """CBF rows as ``a u <= b`` for one box: ``(a (R, 5), b (R,), h (R,))``, unnormalised.

        Eq. (25) for every (point, obstacle) pair, followed, when ``recovery_rate`` is
        set, by one recovery row per pair (h holds h_0 = |r| - D for those); with
        recovery rows, the eq. (25) rows of the pairs inside D (h_0 < 0) are left out.
        """
        if q.shape[0] == 0:
            return np.zeros((0, 5)), np.zeros(0), np.zeros(0)
        cfg = self.config
        rows = cbf_rows(center, dims, yaw, center_rate, dims_rate, yaw_rate, self.points,
                        model or self.model, q, qd, D, cfg.braking or cfg.alpha, cfg.form)
        a, b, h = -rows.lg, rows.lf + cfg.class_k(rows.h), rows.h
        if cfg.recovery_rate is None:
            return a, b, h
        w = cfg.recovery_rate
        h0 = rows.distance - np.asarray(D)[rows.obstacle]
        b0 = rows.accel_drift + 2.0 * w * rows.speed + w * w * h0
        outside = h0 >= 0.0  # inside D the eq. (25) row loses its gain: recovery rows only
        return (np.vstack([a[outside], -rows.accel_gain]), np.r_[b[outside], b0],
                np.r_[h[outside], h0])

    def limit_rows(
        self, dims: NDArray[np.float64], yaw: float, center_rate: NDArray[np.float64],
        dims_rate: NDArray[np.float64], yaw_rate: float, dt: float,
        model: DBBModel | None = None, grasp: tuple[Any, Any, Any] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Rows of eqs. (34)-(35), ``lo <= A u <= hi``, with the frame fix for c'.

        ``grasp``: one environment's :class:`GraspEnvelope` entries ``(dims, dims_rate,
        gain)``, each ``(2,)``: the d_x, d_y rows then hold on it.
        """
        lim, h = self.config.limits, self.config.limit_horizon or dt
        A = self._limit_matrix.copy() if model is None else _limit_matrix(model)
        d, d_rate = np.array(dims, dtype=np.float64), np.array(dims_rate, dtype=np.float64)
        if grasp is not None:
            envelope = GraspEnvelope(*(np.asarray(x, dtype=np.float64)[None] for x in grasp))
            A = envelope.matrices(A[None])[0]
            d[:2], d_rate[:2] = envelope.dims[0], envelope.dims_rate[0]
        c, s = np.cos(yaw), np.sin(yaw)
        A[4, 3], A[4, 4], A[5, 3], A[5, 4] = c, -s, s, c  # world c'' = R [u4, u5]
        lo, hi = np.full(_LIMIT_ROWS, -np.inf), np.full(_LIMIT_ROWS, np.inf)
        w = self.config.dims_barrier_rate
        if w is None:  # eq. (34): d + d' h + d'' h^2 / 2 within the limits
            drift = 2.0 * (d / h**2 + d_rate / h)
            lo[:3] = self._dims_min_scaled / h**2 - drift
            hi[:3] = self._dims_max_scaled / h**2 - drift
        else:  # exponential CBF on d - d^min and d^max - d
            lo[:3] = -2.0 * w * d_rate - w * w * (d - np.asarray(lim.dims_min))
            hi[:3] = -2.0 * w * d_rate + w * w * (np.asarray(lim.dims_max) - d)
        lo[3], hi[3] = (-lim.yaw_rate_max - yaw_rate) / h, (lim.yaw_rate_max - yaw_rate) / h
        speed = np.asarray(center_rate)[:2]
        lo[4:6] = (-lim.center_speed_max - speed) / h
        hi[4:6] = (lim.center_speed_max - speed) / h
        if lim.dims_rate_max is not None:
            rate = np.asarray(dims_rate)[:2]
            lo[6:8], hi[6:8] = (-lim.dims_rate_max - rate) / h, (lim.dims_rate_max - rate) / h
        return A, lo, hi

    def braking_input(
        self, yaw: float, center_rate: NDArray[np.float64], dims_rate: NDArray[np.float64],
        yaw_rate: float, dt: float, model: DBBModel | None = None,
    ) -> NDArray[np.float64]:
        """Fallback: decelerate d_x, d_y, theta and c to rest within the horizon, |u| <= alpha."""
        h, J = self.config.limit_horizon or dt, (model or self.model).interaction_matrix
        u = np.empty(5)
        u[0:2] = -np.asarray(dims_rate)[:2] / h
        u[2] = -yaw_rate / (h * J[3, 2]) if abs(J[3, 2]) > 1e-6 else -yaw_rate / h
        u[3:5] = rotation_2d(yaw).T @ (-np.asarray(center_rate)[:2] / h)
        return np.clip(u, -self._bound, self._bound)

    def solve(
        self, center: NDArray[np.float64], dims: NDArray[np.float64], yaw: float,
        center_rate: NDArray[np.float64], dims_rate: NDArray[np.float64], yaw_rate: float,
        q: NDArray[np.float64], qd: NDArray[np.float64], D: NDArray[np.float64],
        u_nominal: NDArray[np.float64], dt: float, env_index: int = 0,
        model: DBBModel | None = None, also_model: DBBModel | None = None,
        grasp: tuple[Any, Any, Any] | None = None,
    ) -> tuple[NDArray[np.float64], FilterResult]:
        """Filter one nominal input (see :meth:`__call__`).

        ``q``, ``qd`` and ``D`` hold the sensed obstacles only; ``model``: this box's DBB
        model (default: the filter's); ``also_model``: a second one the input must be safe
        for too; ``grasp``: this box's :class:`GraspEnvelope` entries (:meth:`limit_rows`).
        """
        start = time.perf_counter()
        if self.backend == "active-set" and kernels.AVAILABLE:
            return self._solve_compiled(center, dims, yaw, center_rate, dims_rate, yaw_rate,
                                        q, qd, D, u_nominal, dt, start, model or self.model,
                                        also_model, grasp)
        a, b, _ = self.constraint_rows(center, dims, yaw, center_rate, dims_rate, yaw_rate,
                                       q, qd, D, model)
        if also_model is not None:
            a2, b2, _ = self.constraint_rows(center, dims, yaw, center_rate, dims_rate,
                                             yaw_rate, q, qd, D, also_model)
            a, b = np.vstack([a, a2]), np.r_[b, b2]
        norm = np.sqrt(np.einsum("ij,ij->i", a, a))
        flat = norm < 1e-9
        stuck = float(np.max(-b[flat], initial=0.0))  # violated rows no input can change
        norm = norm[~flat]
        a, b = a[~flat] / norm[:, None], b[~flat] / norm
        reachable = np.abs(a) @ self._bound > b  # prune rows inactive on the box
        a, b, norm = a[reachable], b[reachable], norm[reachable]
        A_lim, lo, hi = self.limit_rows(dims, yaw, center_rate, dims_rate, yaw_rate, dt, model,
                                        grasp)
        if also_model is not None:
            A_lim, lo, hi = self._paired_limits(A_lim, lo, hi, also_model, grasp is not None)
        hard, relaxed, *limits_relaxed = self._workspace(env_index, A_lim.shape[0])
        for ws in (hard, relaxed, *limits_relaxed):
            ws.error = ""
        staged = self.config.staged_relaxation
        u: NDArray[np.float64] | None = None
        if staged or stuck <= _FEASIBILITY_TOL:  # joint: a stuck row relaxes at once
            if self._feasible(u_nominal, a, b, A_lim, lo, hi):
                u = np.array(u_nominal, dtype=np.float64)  # zero cost: u_n is the optimum
            else:
                u = self._screened(hard, a, b, norm, A_lim, lo, hi, u_nominal, relax=None)
        status, slack, cbf_slack = "optimal", (stuck if staged else 0.0), 0.0
        reason = ""
        if u is None:
            status = "relaxed"
            x, stage = None, "all"
            if staged:  # limits first: the CBF rows stay hard while a solution exists
                x = self._screened(limits_relaxed[0], a, b, norm, A_lim, lo, hi, u_nominal,
                                   relax="limits")
                stage = "limits" if x is not None else "all"
            if x is None:
                x = self._screened(relaxed, a, b, norm, A_lim, lo, hi, u_nominal, relax="all")
            if x is None:
                status = "fallback"
                u = self.braking_input(yaw, center_rate, dims_rate, yaw_rate, dt, model)
                errors = [ws.error for ws in (hard, relaxed, *limits_relaxed) if ws.error]
                reason = errors[0] if errors else "no relaxed QP was solved"
            else:
                u, slack = x[:5], max(float(np.max(x[5:], initial=0.0)), stuck)
                cbf_slack = max(float(x[5]) if stage == "all" else 0.0, stuck)
        if status == "optimal" and stuck > _FEASIBILITY_TOL:
            status, cbf_slack = "relaxed", stuck  # rows no input can change stay violated
        active = int(np.sum(a @ u >= b - _ACTIVE_TOL))
        lim_val = A_lim @ u
        active += int(np.sum((lim_val <= lo + _ACTIVE_TOL) | (lim_val >= hi - _ACTIVE_TOL)))
        result = FilterResult(status, slack, float(np.linalg.norm(u - u_nominal)), active,
                              time.perf_counter() - start, cbf_slack, reason)
        return u, result

    def _filter_batch(
        self, state: DBBState, q: NDArray[np.float64], qd: NDArray[np.float64],
        D: NDArray[np.float64], sensed: NDArray[np.bool_], u_n: NDArray[np.float64], dt: float,
        models: Sequence[DBBModel] | None, also_models: Sequence[DBBModel] | None = None,
        envelope: GraspEnvelope | None = None,
    ) -> tuple[NDArray[np.float64], list[FilterResult]]:
        """:meth:`__call__` for every environment in one compiled call (``"active-set"``).

        Each environment's ``solve_time`` is its share of the batch's time.
        """
        start = time.perf_counter()
        cfg, lim = self.config, self.config.limits
        J, limit_matrix = self._matrices(u_n.shape[0], models)
        paired = also_models is not None
        J2, limit_matrix2 = (J, limit_matrix) if also_models is None else (
            np.stack([m.interaction_matrix for m in also_models]),
            np.stack([_limit_matrix(m) for m in also_models]))
        if self._kernel_constants is None:  # the configuration's part of the arguments
            self._kernel_constants = (
                np.asarray(lim.dims_min, dtype=np.float64),
                np.asarray(lim.dims_max, dtype=np.float64), float(lim.yaw_rate_max),
                float(lim.center_speed_max), float(lim.dims_rate_max or 0.0),
                float(cfg.dims_barrier_rate or 0.0), float(cfg.braking or cfg.alpha),
                cfg.form == "exact", cfg.class_k.kind == "cubic", float(cfg.class_k.gain),
                float(cfg.recovery_rate or 0.0), self._bound, 2.0 * np.asarray(cfg.weights),
                float(cfg.slack_penalty), cfg.working_set, cfg.staged_relaxation,
                _FEASIBILITY_TOL, _ACTIVE_TOL)
        (dims_min, dims_max, yaw_rate_max, speed_max, dims_rate_max, dims_barrier_rate, alpha,
         exact, cubic, gain, recovery_rate, bound, weights, slack_penalty, working_set,
         staged, feasibility_tol, active_tol) = self._kernel_constants
        c = np.ascontiguousarray
        limit_dims, limit_rates, paired_rows = state.dims, state.dims_rate, PAIRED_LIMIT_ROWS
        if envelope is not None:  # the d_x, d_y rows on the grasp
            limit_dims, limit_rates = envelope.limit_inputs(state.dims, state.dims_rate)
            limit_matrix = envelope.matrices(limit_matrix)
            paired_rows = PAIRED_LIMIT_ROWS_GRASP
        u, codes, slack, cbf_slack, active = compiled_filter.filter_batch(
            c(state.center), c(state.dims), c(state.yaw), c(state.center_rate),
            c(state.dims_rate), c(state.yaw_rate), c(limit_dims), c(limit_rates), c(q), c(qd),
            c(D), c(sensed), c(u_n), self.points, J, limit_matrix, J2, limit_matrix2, paired,
            paired_rows,
            float(cfg.limit_horizon or dt), dims_min, dims_max,
            yaw_rate_max, speed_max, dims_rate_max, dims_barrier_rate, alpha, exact, cubic,
            gain, recovery_rate, bound, weights, slack_penalty, working_set, staged,
            feasibility_tol, active_tol)
        share = (time.perf_counter() - start) / max(len(codes), 1)
        corrections = np.sqrt(np.sum((u - u_n) ** 2, axis=1))
        results = [FilterResult(STATUSES[code], s, corr, n, share, cs, _reason(code))
                   for code, s, corr, n, cs in zip(codes.tolist(), slack.tolist(),
                                                   corrections.tolist(), active.tolist(),
                                                   cbf_slack.tolist(), strict=True)]
        return u, results

    def _matrices(self, b: int, models: Sequence[DBBModel] | None
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """J ``(B, 4, 3)`` and the limit matrices ``(B, 8, 5)`` of every environment.

        Built again only when the models change (at resets that draw new sheets).
        """
        given = tuple(models) if models is not None else (self.model,) * b
        held = self._batch_models
        if len(held) != b or any(m is not h for m, h in zip(given, held, strict=True)):
            self._batch_models = given
            self._batch_matrices = (np.stack([m.interaction_matrix for m in given]),
                                    np.stack([_limit_matrix(m) for m in given]))
        assert self._batch_matrices is not None
        return self._batch_matrices

    def _solve_compiled(
        self, center: NDArray[np.float64], dims: NDArray[np.float64], yaw: float,
        center_rate: NDArray[np.float64], dims_rate: NDArray[np.float64], yaw_rate: float,
        q: NDArray[np.float64], qd: NDArray[np.float64], D: NDArray[np.float64],
        u_nominal: NDArray[np.float64], dt: float, start: float, model: DBBModel,
        also_model: DBBModel | None = None, grasp: tuple[Any, Any, Any] | None = None,
    ) -> tuple[NDArray[np.float64], FilterResult]:
        """:meth:`solve` with the rows and the QP logic compiled (``backend="active-set"``)."""
        cfg = self.config
        f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
        a, b, norm = np.zeros((0, 5)), np.zeros(0), np.zeros(0)
        stuck = 0.0
        for J in [m.interaction_matrix for m in (model, also_model) if m is not None]:
            a_m, b_m, norm_m, stuck_m = compiled_rows.screened_rows(
                f64(center), f64(dims), float(yaw), f64(center_rate), f64(dims_rate),
                float(yaw_rate), self.points, J, f64(q), f64(qd),
                f64(D).reshape(-1), float(cfg.braking or cfg.alpha), cfg.form == "exact",
                cfg.class_k.kind == "cubic", float(cfg.class_k.gain),
                float(cfg.recovery_rate or 0.0), self._bound)
            a, b, norm = np.vstack([a, a_m]), np.r_[b, b_m], np.r_[norm, norm_m]
            stuck = max(stuck, stuck_m)
        A_lim, lo, hi = self.limit_rows(dims, yaw, center_rate, dims_rate, yaw_rate, dt, model,
                                        grasp)
        if also_model is not None:
            A_lim, lo, hi = self._paired_limits(A_lim, lo, hi, also_model, grasp is not None)
        braking = self.braking_input(yaw, center_rate, dims_rate, yaw_rate, dt, model)
        u, code, slack, cbf_slack, active = compiled_filter.solve_rows(
            a, b, norm, stuck, A_lim, lo, hi, f64(u_nominal), self._bound,
            2.0 * np.asarray(cfg.weights), float(cfg.slack_penalty), cfg.working_set,
            cfg.staged_relaxation, braking, _FEASIBILITY_TOL, _ACTIVE_TOL)
        result = FilterResult(STATUSES[code], float(slack), float(np.linalg.norm(u - u_nominal)),
                              int(active), time.perf_counter() - start, float(cbf_slack),
                              _reason(code))
        return u, result

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _paired_limits(A_lim: NDArray[np.float64], lo: NDArray[np.float64],
                       hi: NDArray[np.float64], also_model: DBBModel, grasp: bool = False
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The limit rows with the second model's J-dependent rows added (same bounds)."""
        rows = PAIRED_LIMIT_ROWS_GRASP if grasp else PAIRED_LIMIT_ROWS
        extra = _limit_matrix(also_model)[rows]
        return np.vstack([A_lim, extra]), np.r_[lo, lo[rows]], np.r_[hi, hi[rows]]

    def _feasible(self, u: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64],
                  A_lim: NDArray[np.float64], lo: NDArray[np.float64],
                  hi: NDArray[np.float64]) -> bool:
        """True if u satisfies every CBF, limit and box row."""
        lim_val = A_lim @ u
        return bool(np.all(np.abs(u) <= self._bound) and np.all(a @ u <= b)
                    and np.all(lim_val >= lo) and np.all(lim_val <= hi))

    def _screened(
        self, ws: _Workspace | _DenseWorkspace, a: NDArray[np.float64], b: NDArray[np.float64],
        norm: NDArray[np.float64], A_lim: NDArray[np.float64], lo: NDArray[np.float64],
        hi: NDArray[np.float64], u_nominal: NDArray[np.float64], relax: str | None,
        max_rounds: int = 8,
    ) -> NDArray[np.float64] | None:
        """Solve the QP over all rows with a fixed working set of CBF rows (screening).

        ``a``, ``b`` are the normalised CBF rows and ``norm`` their original gradient norms.
        ``relax``: ``None`` (the hard QP, 5 variables), ``"limits"`` (a slack on the limit
        rows, the CBF slack held at zero) or ``"all"`` (both slacks). In the relaxed QP the
        CBF slack enters each normalised row as ``slack / norm``,
        i.e. in the units of the unnormalised row (h'): a row that no reasonable input
        can fix (nearly flat, as at rest inside D) is then relaxed cheaply instead of
        driving u to the corners of the box.
        """
        cfg = self.config
        K, bound = cfg.working_set, self._bound
        n = 5 if relax is None else 7
        w = 2.0 * np.asarray(cfg.weights)
        q = np.zeros(n)
        q[:5] = -w * u_nominal
        # Most violated (or nearest) first; stable, as the compiled path's selection.
        working = np.argsort(b - a @ u_nominal, kind="stable")[:K]
        for _ in range(max_rounds):
            A, low, high = self._assemble(a[working], b[working], norm[working], A_lim, lo, hi,
                                          n, K, bound, hold_cbf_slack=relax == "limits")
            x = ws.solve(q, A, low, high)
            if x is None:
                return None
            u = x[:5]
            slack_c = x[5] / norm if relax == "all" else 0.0
            if np.any(np.abs(u) > bound + _FEASIBILITY_TOL):
                return None
            if relax is None:
                lim_val = A_lim @ u
                tol = _FEASIBILITY_TOL
                if np.any(lim_val < lo - tol) or np.any(lim_val > hi + tol):
                    return None
            violation = a @ u - b - slack_c
            if not np.any(violation > _FEASIBILITY_TOL):
                return x
            keep = working[violation[working] > -_ACTIVE_TOL]
            order = np.argsort(-violation, kind="stable")
            fresh = order[~np.isin(order, keep)]
            working = np.r_[keep, fresh][:K]
        return None

    @staticmethod
    def _assemble(
        a: NDArray[np.float64], b: NDArray[np.float64], norm: NDArray[np.float64],
        A_lim: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64],
        n: int, K: int, bound: NDArray[np.float64], hold_cbf_slack: bool = False,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Constraint matrix and bounds of the hard (n = 5) or relaxed (n = 7) QP.

        ``hold_cbf_slack``: the relaxed QP's CBF slack is bounded to zero (only the limit
        rows relax).
        """
        relax, M = n == 7, A_lim.shape[0]
        m = K + (2 * M if relax else M) + 5 + (2 if relax else 0)
        A = np.zeros((m, n))
        low, high = np.full(m, -np.inf), np.full(m, np.inf)
        r = a.shape[0]
        A[:r, :5] = a
        high[:r] = b
        if relax:
            A[:r, 5] = -1.0 / norm
            A[K:K + M, :5], A[K:K + M, 6], low[K:K + M] = A_lim, 1.0, lo
            A[K + M:K + 2 * M, :5], A[K + M:K + 2 * M, 6] = A_lim, -1.0
            high[K + M:K + 2 * M] = hi
            row = K + 2 * M
        else:
            A[K:K + M, :5], low[K:K + M], high[K:K + M] = A_lim, lo, hi
            row = K + M
        A[row:row + 5, :5] = np.eye(5)
        low[row:row + 5], high[row:row + 5] = -bound, bound
        if relax:
            A[row + 5, 5] = A[row + 6, 6] = 1.0
            low[row + 5:row + 7] = 0.0
            if hold_cbf_slack:
                high[row + 5] = 0.0
        return A, low, high
