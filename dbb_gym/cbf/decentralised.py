"""The CBF-QP split per gripper: each robot filters its own 2-D acceleration.

The centralised shield solves one QP in u (eq. 31). Through eq. (9) the box input the
grippers' joint acceleration a ``(2N,)`` commands is ``u = G^+ (a - f)`` (least squares),
so every row ``w u <= b`` of the CBF (eqs. 25, 30) and of the limits (eqs. 34-35) is a
row on a, ``W a <= beta`` with ``W = w G^+`` and ``beta = b + w G^+ f``, a sum over the
grippers of ``W_i a_i``. :func:`split_rows` gives each gripper a share ``s_i`` of each
row's room ``beta - margin |W|`` and :func:`gripper_qp` has it keep ``W_i a_i <= s_i``:
the shares add up to the room, so if every gripper keeps its own, the joint row holds.
Two rules (``SHARE_RULES``):

- ``"agreed"`` (default): the grippers broadcast the accelerations they propose; each
  solves the box's CBF-QP (the centralised one, eq. 31) on them with the rows it builds
  and takes the answer ``a*`` as the joint input to share: ``s_i = W_i a*_i + |W_i|^2 /
  sum_k |W_k|^2 x max(room - W a*, 0)``. A row the box's QP had to relax stays at a*'s
  terms: a gripper tightening it alone moves the grippers in ways the box model does
  not describe, which let the sheet touch an obstacle under random actions. Where the
  grippers build the same rows they agree on the same a*, every gripper's QP returns its
  part of it and the team applies the centralised shield's input; where one senses an
  obstacle another does not, each keeps its own share of what it sees.
- ``"fixed"``: ``s_i = |W_i| / sum_k |W_k| x room`` (the gripper's contribution through
  eq. 9), no proposals needed. It ignores that the grippers' terms cancel (a pure
  translation pushes the grippers on either side of the centre in opposite senses along
  the yaw row), so a joint input far inside a row can still break one gripper's share:
  measured, it holds the box back on every task (docs/beyond.md).

**The assumption under which the joint input is safe** (with respect to the model, as
the centralised certificate): every gripper builds the same rows — it knows the
broadcast box state and every gripper's position and velocity (from which the box state
is computed anyway: N x 4 more numbers in the same broadcast), with ``"agreed"`` also
every gripper's proposed acceleration (2N numbers more, one broadcast per control period
before the grippers filter) — and every obstacle that gives a row is sensed by every
gripper that keeps a share of it. The rows of an obstacle a gripper does not sense are
split among the grippers that do (``owners``; with ``"agreed"`` the others' terms count
at the agreed input), which holds as long as that gripper applies its part of the same
agreed input; when it does not (it agreed on another a* without the obstacle), the row is
not certified. The sheet's extent is at most L from its centre, so obstacles within R - L
of the box centre are sensed by all; broadcasting the detections too
(``DecentralisedShield(sensing="shared")``) makes every row common
(``tests/test_decentralised.py`` checks the sums and the agreement on the model, and that
with shared detections the team applies the centralised shield's input; the
environments measure the rest).

:func:`filter_team` is one environment's step of the whole team: the rows each gripper
builds, the shares of its rule, and each gripper's QP (the environments' per-gripper
shield, :class:`~dbb_gym.engine.shield.DecentralisedShield`, runs it per environment).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym.cbf.dense_qp import SOLVED, solve_dense
from dbb_gym.cbf.filter import CBFQPFilter, FilterResult
from dbb_gym.model.bbox import DBBState
from dbb_gym.model.dbb import DBBModel
from dbb_gym.sim.kernels import njit

#: How the rows' room is shared among the grippers (module docstring).
SHARE_RULES = ("agreed", "fixed")
#: Weight of the slack of a relaxed gripper QP (its rows cannot all be kept).
SLACK_WEIGHT = 1e4


@dataclass(frozen=True)
class GripperRows:
    """One gripper's share of the joint rows: ``A a_i <= b`` (``A (R, 2)``, ``b (R,)``).

    ``soft`` ``(R,)`` marks the rows that give way first when not all can be kept (the
    limit rows, as the centralised shield's staged relaxation); ``None``: none.
    """

    A: NDArray[np.float64]
    b: NDArray[np.float64]
    soft: NDArray[np.bool_] | None = None


def joint_rows(w: NDArray[np.float64], b: NDArray[np.float64], G: NDArray[np.float64],
               f: NDArray[np.float64], margin: float = 0.0,
               G_pinv: NDArray[np.float64] | None = None
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rows ``w u <= b`` on the joint acceleration: ``(W (R, 2N), room (R,))``.

    ``W = w G^+``, ``room = b + W f - margin |W|`` (eq. 9: ``u = G^+ (a - f)``);
    ``G_pinv``: G^+ if the caller has it.
    """
    W = w @ (np.linalg.pinv(G) if G_pinv is None else G_pinv)
    return W, b + W @ f - margin * np.linalg.norm(W, axis=1)


def split_rows(w: NDArray[np.float64], b: NDArray[np.float64], G: NDArray[np.float64],
               f: NDArray[np.float64], margin: float = 0.0,
               soft: NDArray[np.bool_] | None = None,
               around: NDArray[np.float64] | None = None,
               owners: NDArray[np.bool_] | None = None,
               G_pinv: NDArray[np.float64] | None = None) -> list[GripperRows]:
    """Each gripper's share of the rows ``w u <= b`` (module docstring).

    Args:
        w: ``(R, 5)`` rows on u. b: ``(R,)``.
        G: ``(2N, 5)`` and f ``(2N,)`` of eq. (9): ``a = G u + f``.
        margin: each joint row is kept with ``margin |W_r|`` to spare (>= 0).
        soft: ``(R,)`` rows that may give way first (:class:`GripperRows`).
        around: ``(2N,)`` the joint acceleration the shares are centred on (the agreed
            one): the ``"agreed"`` rule; ``None``: the ``"fixed"`` rule.
        owners: ``(R, N)`` the grippers that keep each row (default: all); the
            ``"agreed"`` rule gives a row's room to its owners only.
        G_pinv: as :func:`joint_rows`.

    Returns:
        N :class:`GripperRows`; over the grippers their bounds sum to
        ``beta - margin |W|`` (``"agreed"``: with the non-owners' terms at ``around``, and
        to ``W around`` for a row ``around`` breaks).
    """
    n = G.shape[0] // 2
    W, room = joint_rows(w, b, G, f, margin, G_pinv)
    blocks = W.reshape(W.shape[0], n, 2)
    if around is None:
        size = np.linalg.norm(blocks, axis=2)  # (R, N)
        shares = _fractions(size) * room[:, None]
    else:
        owned = np.ones((W.shape[0], n), bool) if owners is None else np.asarray(owners, bool)
        terms = np.einsum("rik,ik->ri", blocks, np.asarray(around, float).reshape(n, 2))
        # Where the joint input breaks a row (the box's QP had to relax it), its shares are
        # the joint input's own terms: no gripper tightens alone what the team could not keep.
        spare = np.maximum(room - terms.sum(axis=1), 0.0)
        weight = _fractions(np.where(owned, np.sum(blocks**2, axis=2), 0.0))
        shares = terms + weight * spare[:, None]
    return [GripperRows(blocks[:, i], shares[:, i], soft) for i in range(n)]


def _fractions(size: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(R, N)`` each row's entries over their sum (0 for a row of zeros)."""
    total = size.sum(axis=1, keepdims=True)
    return np.divide(size, total, out=np.zeros_like(size), where=total > 0)


def gripper_qp(rows: GripperRows, nominal: NDArray[np.float64], bound: float
               ) -> tuple[NDArray[np.float64], bool]:
    """``argmin |a - a_nom|^2`` over ``|a| <= bound`` keeping the rows; ``(a, relaxed)``.

    When the rows cannot all be kept within the bound, the soft rows get a slack first
    (the others stay hard), then every row (weighted by :data:`SLACK_WEIGHT`); ``relaxed``
    is True then.
    """
    k = rows.A.shape[0]
    soft = np.zeros(k, bool) if rows.soft is None else np.asarray(rows.soft, bool)
    a, relaxed = _gripper_qp(np.ascontiguousarray(rows.A, dtype=np.float64),
                             np.ascontiguousarray(rows.b, dtype=np.float64), soft,
                             np.ascontiguousarray(nominal, dtype=np.float64), float(bound),
                             SLACK_WEIGHT)
    return a, bool(relaxed)


@njit(cache=True)
def _gripper_qp(A: Any, b: Any, soft: Any, nominal: Any, bound: float,
                slack_weight: float) -> tuple[Any, bool]:
    """:func:`gripper_qp` on arrays (element loops: one small compiled call per gripper)."""
    k = A.shape[0]
    M, lo, hi = np.empty((k + 2, 2)), np.empty(k + 2), np.empty(k + 2)
    for r in range(k):
        M[r, 0], M[r, 1], lo[r], hi[r] = A[r, 0], A[r, 1], -np.inf, b[r]
    M[k, 0], M[k, 1], M[k + 1, 0], M[k + 1, 1] = 1.0, 0.0, 0.0, 1.0
    lo[k], lo[k + 1], hi[k], hi[k + 1] = -bound, -bound, bound, bound
    a, status = solve_dense(np.ones(2), -nominal, M, lo, hi)
    if status == SOLVED and np.isfinite(a[0]) and np.isfinite(a[1]):
        return a, False
    num_soft = 0
    for r in range(k):
        num_soft += soft[r]
    # One slack s >= 0 on the relaxed rows (A a - s <= b): the soft rows first when some
    # but not all rows are soft, then every row.
    for stage in range(2):
        if stage == 0 and (num_soft == 0 or num_soft == k):
            continue
        M_s, lo_s, hi_s = np.zeros((k + 3, 3)), np.empty(k + 3), np.empty(k + 3)
        for r in range(k):
            M_s[r, 0], M_s[r, 1] = A[r, 0], A[r, 1]
            M_s[r, 2] = -1.0 if (stage == 1 or soft[r]) else -0.0  # as -relax
            lo_s[r], hi_s[r] = -np.inf, b[r]
        M_s[k, 0], M_s[k + 1, 1], M_s[k + 2, 2] = 1.0, 1.0, 1.0
        lo_s[k], lo_s[k + 1], lo_s[k + 2] = -bound, -bound, 0.0
        hi_s[k], hi_s[k + 1], hi_s[k + 2] = bound, bound, np.inf
        p = np.array([1.0, 1.0, slack_weight])
        q = np.array([-nominal[0], -nominal[1], 0.0])
        x, status = solve_dense(p, q, M_s, lo_s, hi_s)
        if status == SOLVED and np.isfinite(x[0]) and np.isfinite(x[1]) and np.isfinite(x[2]):
            return x[:2].copy(), True
    out = np.empty(2)  # not reached for a consistent box
    for i in range(2):
        out[i] = min(max(nominal[i], -bound), bound)
    return out, True


def filter_team(filt: CBFQPFilter, state: DBBState, b: int,
                obstacles: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]],
                sees: NDArray[np.bool_], G: NDArray[np.float64], f: NDArray[np.float64],
                a: NDArray[np.float64], dt: float, model: DBBModel, bound: float,
                rule: str = "agreed", margin: float = 0.0,
                G_pinv: NDArray[np.float64] | None = None,
                grasp: tuple[Any, Any, Any] | None = None
                ) -> tuple[NDArray[np.float64], FilterResult]:
    """Environment b's joint gripper acceleration, each gripper's part from its own QP.

    Args:
        filt: the box's CBF-QP (its rows, limits and, with ``"agreed"``, its solve).
        state: the box states of the batch.
        b: the environment.
        obstacles: ``(q, q', D)`` of environment b's obstacle slots, ``(K, 3)``, ``(K, 3)``,
            ``(K,)``.
        sees: ``(N, K)`` the obstacles each gripper builds rows for.
        G: ``(2N, 5)`` eq. (9) of environment b, ``a = G u + f``.
        f: ``(2N,)`` its drift.
        a: ``(2N,)`` the proposed joint acceleration (m/s^2).
        dt: the control period (s).
        model: environment b's J.
        bound: each gripper's acceleration bound per axis (m/s^2).
        rule: one of :data:`SHARE_RULES`.
        margin: as :func:`split_rows`.
        G_pinv: G^+ ``(5, 2N)`` if the caller has it (computed otherwise).
        grasp: environment b's :class:`~dbb_gym.cbf.filter.GraspEnvelope` entries (the
            d_x, d_y limits on the grasp, :meth:`~dbb_gym.cbf.filter.CBFQPFilter.limit_rows`).

    Returns:
        The safe joint acceleration ``(2N,)`` and the step's report: ``status``
        ``"relaxed"`` when any gripper's QP (or, agreed, the box's QP it solved) had to
        relax and ``"fallback"`` when a box's QP braked, ``slack`` the share of grippers
        that relaxed, ``correction`` ``|a_safe - a|``, ``active`` the rows active over all
        grippers.
    """
    start = time.perf_counter()
    q, qd, D = obstacles
    n = G.shape[0] // 2
    box = (state.center[b], state.dims[b], state.yaw[b], state.center_rate[b],
           state.dims_rate[b], state.yaw_rate[b])
    w_rows, b_rows, owner, soft = [], [], [], []
    for k in np.flatnonzero(sees.any(axis=0)):  # eq. (25) rows of every obstacle seen
        w, rhs, _ = filt.constraint_rows(*box, q[k:k + 1], qd[k:k + 1], D[k:k + 1], model)
        w_rows.append(w)
        b_rows.append(rhs)
        owner.append(np.tile(sees[:, k], (len(rhs), 1)))
        soft.append(np.zeros(len(rhs), bool))
    A_lim, lo, hi = filt.limit_rows(box[1], box[2], box[3], box[4], box[5], dt, model, grasp)
    up, down = np.isfinite(hi), np.isfinite(lo)
    w_rows += [A_lim[up], -A_lim[down]]
    b_rows += [hi[up], -lo[down]]
    limits = int(up.sum() + down.sum())
    owner.append(np.ones((limits, n), bool))  # the box's own: every gripper's
    soft.append(np.ones(limits, bool))  # the limits give way before the CBF rows
    W, beta, own = np.vstack(w_rows), np.concatenate(b_rows), np.vstack(owner)
    soft_rows = np.concatenate(soft)
    relaxed, active, fallback = 0, 0, False
    inverse = np.asarray(np.linalg.pinv(G), dtype=np.float64) if G_pinv is None else G_pinv
    u_n = np.clip(inverse @ (a - f), -filt.bound, filt.bound)
    safe = np.empty_like(a)
    # Grippers that sense the same obstacles build the same rows and compute the same box
    # QP and shares: computed once per distinct set.
    known: dict[bytes, tuple[list[GripperRows], NDArray[np.float64] | None, str]] = {}
    for i in range(n):  # gripper i, from what it knows: the rows it builds
        key = sees[i].tobytes()
        if key not in known:
            mine = own[:, i]
            around, agreed = None, "optimal"
            if rule == "agreed":  # the box's CBF-QP (eq. 31) on the obstacles i senses
                sel = sees[i]
                u_i, box_qp = filt.solve(box[0], box[1], float(box[2]), box[3], box[4],
                                         float(box[5]), q[sel], qd[sel], D[sel], u_n, dt,
                                         env_index=b, model=model, grasp=grasp)
                around, agreed = G @ u_i + f, box_qp.status
                fallback |= agreed == "fallback"
            known[key] = (split_rows(W[mine], beta[mine], G, f, margin, soft_rows[mine],
                                     around, own[mine], inverse), around, agreed)
        shares, around, agreed = known[key]
        target = a[2 * i:2 * i + 2] if around is None else around[2 * i:2 * i + 2]
        a_i, was_relaxed = gripper_qp(shares[i], target, bound)
        safe[2 * i:2 * i + 2] = a_i
        relaxed += was_relaxed or agreed != "optimal"
        active += int(np.sum(shares[i].A @ a_i >= shares[i].b - 1e-9))
    status = "fallback" if fallback else "relaxed" if relaxed else "optimal"
    return safe, FilterResult(status, relaxed / n, float(np.linalg.norm(safe - a)), active,
                              time.perf_counter() - start)
