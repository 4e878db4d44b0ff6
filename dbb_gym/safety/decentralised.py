"""The CBF-QP split per gripper: each robot filters its own 2-D acceleration.

The centralised shield solves one QP in u (eq. 31). Through eq. (9) the box input the
grippers' joint acceleration a ``(2N,)`` commands is ``u = G^+ (a - f)`` (least squares),
so every row ``w u <= b`` of the CBF (eqs. 25, 30) and of the limits (eqs. 34-35) is a
row on a, ``W a <= beta`` with ``W = w G^+`` and ``beta = b + w G^+ f``, a sum over the
grippers of ``W_i a_i``. :func:`split_rows` gives gripper i the share
``s_i = |W_i| / sum_k |W_k|`` of each row (its contribution through eq. 9) and
:func:`gripper_qp` has it keep ``W_i a_i <= s_i (beta - margin |W|)``: if every gripper
keeps its shares, the shares add up to the joint row with ``margin |W|`` to spare.

**The assumption under which the joint input is safe** (with respect to the model, as
the centralised certificate): every gripper builds the same rows — it knows the
broadcast box state and every gripper's position and velocity (from which the box state
is computed anyway: N x 4 more numbers in the same broadcast), and every obstacle that
gives a row is within the sensing range of every gripper whose share of it is not zero.
A gripper that does not sense an obstacle does not keep its share; the others' margin is
what is left. The sheet's extent is at most L from its centre, so obstacles within
R - L of the box centre are sensed by all (``tests/test_decentralised.py`` checks the
sum on the model; the environments measure the rest).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dbb_gym.safety.dense_qp import solve as solve_dense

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

    def subset(self, keep: NDArray[np.bool_]) -> GripperRows:
        """The rows ``keep`` selects."""
        return GripperRows(self.A[keep], self.b[keep],
                           None if self.soft is None else self.soft[keep])


def split_rows(w: NDArray[np.float64], b: NDArray[np.float64], G: NDArray[np.float64],
               f: NDArray[np.float64], margin: float = 0.0,
               soft: NDArray[np.bool_] | None = None) -> list[GripperRows]:
    """Each gripper's share of the rows ``w u <= b`` (module docstring).

    Args:
        w: ``(R, 5)`` rows on u. b: ``(R,)``.
        G: ``(2N, 5)`` and f ``(2N,)`` of eq. (9): ``a = G u + f``.
        margin: each joint row is kept with ``margin |W_r|`` to spare (>= 0).
        soft: ``(R,)`` rows that may give way first (:class:`GripperRows`).

    Returns:
        N :class:`GripperRows`; their sum over the grippers is ``W a <= beta - margin |W|``.
    """
    n = G.shape[0] // 2
    pinv = np.linalg.pinv(G)  # (5, 2N)
    W = w @ pinv  # (R, 2N)
    beta = b + W @ f
    blocks = W.reshape(W.shape[0], n, 2)
    size = np.linalg.norm(blocks, axis=2)  # (R, N)
    total = size.sum(axis=1)
    share = np.divide(size, total[:, None], out=np.zeros_like(size), where=total[:, None] > 0)
    room = beta - margin * np.linalg.norm(W, axis=1)
    return [GripperRows(blocks[:, i], share[:, i] * room, soft) for i in range(n)]


def gripper_qp(rows: GripperRows, nominal: NDArray[np.float64], bound: float
               ) -> tuple[NDArray[np.float64], bool]:
    """``argmin |a - a_nom|^2`` over ``|a| <= bound`` keeping the rows; ``(a, relaxed)``.

    When the rows cannot all be kept within the bound, the soft rows get a slack first
    (the others stay hard), then every row (weighted by :data:`SLACK_WEIGHT`); ``relaxed``
    is True then.
    """
    nominal = np.asarray(nominal, dtype=np.float64)
    A = np.vstack([rows.A, np.eye(2)])
    lo = np.r_[np.full(rows.A.shape[0], -np.inf), -bound, -bound]
    hi = np.r_[rows.b, bound, bound]
    a = solve_dense(np.ones(2), -nominal, A, lo, hi)
    if a is not None:
        return a, False
    stages = [np.ones(rows.A.shape[0], bool)]
    if rows.soft is not None and rows.soft.any() and not rows.soft.all():
        stages.insert(0, rows.soft)
    for relax in stages:  # one slack s >= 0 on the relaxed rows: A a - s <= b
        k = rows.A.shape[0]
        A_s = np.zeros((k + 3, 3))
        A_s[:k, :2], A_s[:k, 2] = rows.A, -relax.astype(np.float64)
        A_s[k:k + 2, :2] = np.eye(2)
        A_s[k + 2, 2] = 1.0
        lo_s = np.r_[np.full(k, -np.inf), -bound, -bound, 0.0]
        hi_s = np.r_[rows.b, bound, bound, np.inf]
        x = solve_dense(np.array([1.0, 1.0, SLACK_WEIGHT]), np.r_[-nominal, 0.0], A_s, lo_s,
                        hi_s)
        if x is not None:
            return x[:2], True
    return np.clip(nominal, -bound, bound), True  # not reached for a consistent box
