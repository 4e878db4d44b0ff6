"""Online identification of J: recursive least squares with forgetting, batched.

The paper identifies J once, offline (Section V-A), and leaves updating it during the
task as future work. :class:`RecursiveLeastSquares` fits the same nine parameters as
eq. (12) from the measurements a controller already has: each control period, the
deformation input it applied, ``[G_x'', G_y'', phi'']``, and the box's measured
accelerations ``[d_x'', d_y'', d_z'', theta'']`` (finite differences of the rates). Rows
d_x'', d_y'', d_z'' regress on ``(G_x'', G_y'')`` and theta'' on all three, the structural
zeros of Section III-A kept. Each row is an independent RLS with exponential forgetting
``lam``: ``g = P x / (lam + x^T P x)``, ``k += g (y - x^T k)``, ``P = (P - g x^T P) / lam``.
Steps whose input is too small to carry information (``|x| < min_excitation``) leave the
estimate alone, and P's trace is capped (by default at its starting value: never less
certain than the prior), so that the covariance cannot wind up while the inputs rest
(the usual failure of forgetting RLS under poor excitation).

:class:`ClosedLoopEstimator` is that estimate fed by a control loop, one period behind: it
keeps the input the loop applied last and the box's rates then, and at the next state
updates from them (what the environments' ``model="online"`` shield runs).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model.dbb import DBBModel

#: Least input norm of an update per unit of the input bound (the bound capped at
#: 1 m/s^2, the environments' action scale): below it a step carries little information.
EXCITATION_PER_BOUND = 1e-3
#: The environments' and the presets' online J stays within this of the offline J, entry
#: by entry: without it, d_z'' (the sag, driven by the sheet's own dynamics more than by
#: the input) drifted to -35 x G_y'' in a shielded run and the d_z rows held the box back.
TRUST_RADIUS = 0.5
#: The rows of J the environments and presets re-estimate: d_x'', d_y'', theta''. The sag
#: d_z follows the sheet's own dynamics far more than the inputs (eq. 13's d_z'' row is
#: the weakest of the offline fit too); re-estimated, it took in that drift, and two
#: d_z'' rows of opposite slopes left no input that keeps both models' d_z limits.
LEARNED_ROWS = (0, 1, 3)
#: Regressor columns of each output row (eq. 13): d_x'', d_y'', d_z'' on (G_x'', G_y''),
#: theta'' on (G_x'', G_y'', phi'').
ROW_INPUTS = ((0, 1), (0, 1), (0, 1), (0, 1, 2))


class RecursiveLeastSquares:
    """RLS estimates of J for B environments (module docstring).

    Args:
        prior: the starting J: a :class:`~dbb_gym.model.dbb.DBBModel`, a ``(4, 3)`` or
            ``(B, 4, 3)`` array (e.g. the offline model, or ``identity_prior()``).
        num_envs: B.
        forgetting: lam in (0, 1]; 1 = no forgetting (ordinary recursive least squares).
        prior_variance: P's initial diagonal: how little the prior is trusted (> 0).
        min_excitation: least input norm of an update (>= 0).
        max_trace: cap on each row's trace(P) (> 0); ``None``: its starting value,
            ``prior_variance`` x the row's parameter count.
        trust: each estimate is kept within ``trust`` of the prior, entry by entry
            (projection onto that box after every update; > 0); ``None``: unbounded.
        rows: the rows of J to re-estimate (of 0-3: d_x'', d_y'', d_z'', theta''); the
            others keep the prior.
    """

    def __init__(self, prior: Any, num_envs: int = 1, forgetting: float = 0.995,
                 prior_variance: float = 10.0, min_excitation: float = 1e-3,
                 max_trace: float | None = None, trust: float | None = None,
                 rows: tuple[int, ...] = (0, 1, 2, 3)) -> None:
        self.num_envs = check.integer_at_least("num_envs", num_envs, 1)
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.forgetting = float(forgetting)
        self.prior_variance = check.positive("prior_variance", prior_variance)
        self.min_excitation = check.non_negative("min_excitation", min_excitation)
        self.max_trace = None if max_trace is None else check.positive("max_trace",
                                                                        max_trace)
        self.trust = None if trust is None else check.positive("trust", trust)
        if not rows or any(r not in range(4) for r in rows):
            raise ValueError(f"rows must be a non-empty subset of (0, 1, 2, 3), got {rows!r}")
        self.rows = tuple(sorted(set(rows)))
        J = np.broadcast_to(_matrix(prior), (num_envs, 4, 3)).copy()
        for b in range(num_envs):
            DBBModel(J[b])  # the prior's shape, finiteness and structural zeros
        self._prior = J.copy()
        self.J = J
        self.P = [np.zeros((num_envs, len(cols), len(cols))) for cols in ROW_INPUTS]
        self.updates = np.zeros(num_envs, int)
        self.reset()

    def reset(self, env_indices: Any = None) -> None:
        """Back to the prior for some (default: all) environments."""
        idx = slice(None) if env_indices is None else env_indices
        self.J[idx] = self._prior[idx]
        for P, cols in zip(self.P, ROW_INPUTS, strict=True):
            P[idx] = self.prior_variance * np.eye(len(cols))
        self.updates[idx] = 0

    def set_prior(self, prior: Any, env_indices: Any = None) -> None:
        """Replace the prior of some (default: all) environments (applies at their reset)."""
        idx = slice(None) if env_indices is None else env_indices
        self._prior[idx] = _matrix(prior)

    def update(self, inputs: NDArray[np.float64], responses: NDArray[np.float64],
               mask: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
        """One measurement per environment; returns the prediction errors before it.

        Args:
            inputs: ``(B, 3)`` applied ``[G_x'', G_y'', phi'']``.
            responses: ``(B, 4)`` measured ``[d_x'', d_y'', d_z'', theta'']``.
            mask: ``(B,)`` environments to update (default: all with finite data).

        Returns:
            ``(B, 4)`` the a-priori errors ``y - J x`` (the model's prediction error).
        """
        x = np.asarray(inputs, float).reshape(self.num_envs, 3)
        y = np.asarray(responses, float).reshape(self.num_envs, 4)
        error = y - np.einsum("bij,bj->bi", self.J, x)
        ok = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
        if mask is not None:
            ok &= np.asarray(mask, bool)
        lam = self.forgetting
        for row, (P, cols) in enumerate(zip(self.P, ROW_INPUTS, strict=True)):
            if row not in self.rows:
                continue
            xr = x[:, cols]
            use = ok & (np.linalg.norm(xr, axis=1) >= max(self.min_excitation, 1e-12))
            if not use.any():
                continue
            Pu, xu = P[use], xr[use]
            Px = np.einsum("bij,bj->bi", Pu, xu)
            gain = Px / (lam + np.einsum("bi,bi->b", xu, Px))[:, None]
            envs, cols_ = np.flatnonzero(use)[:, None], np.asarray(cols)[None]
            self.J[envs, row, cols_] += gain * error[use, row][:, None]
            if self.trust is not None:  # projected onto the box around the prior
                prior = self._prior[envs, row, cols_]
                self.J[envs, row, cols_] = np.clip(self.J[envs, row, cols_],
                                                   prior - self.trust, prior + self.trust)
            Pu = (Pu - np.einsum("bi,bj->bij", gain, Px)) / lam
            Pu = 0.5 * (Pu + np.transpose(Pu, (0, 2, 1)))  # keep it symmetric
            cap = self.max_trace or self.prior_variance * len(cols)
            trace = np.trace(Pu, axis1=1, axis2=2)
            over = trace > cap
            Pu[over] *= (cap / trace[over])[:, None, None]
            P[use] = Pu
        self.updates += ok
        return error

    def models(self) -> list[DBBModel]:
        """The current estimates as models, one per environment."""
        return [DBBModel(self.J[b]) for b in range(self.num_envs)]


class ClosedLoopEstimator(RecursiveLeastSquares):
    """The RLS of a control loop (module docstring), with the environments' settings.

    Each row of J in :data:`LEARNED_ROWS`, kept within :data:`TRUST_RADIUS` of the prior,
    updates gated by :func:`excitation_gate` of the input bound.

    Args:
        prior: the starting J (as :class:`RecursiveLeastSquares`), per environment.
        num_envs: B.
        bound: the loop's input bound (sets the excitation gate).
    """

    def __init__(self, prior: Any, num_envs: int, bound: float) -> None:
        self._last_input = np.full((num_envs, 3), np.nan)
        self._last_rates = np.zeros((num_envs, 4))
        super().__init__(prior, num_envs, min_excitation=excitation_gate(bound),
                         trust=TRUST_RADIUS, rows=LEARNED_ROWS)

    def reset(self, env_indices: Any = None) -> None:
        """Back to the prior, with no input applied yet, for some (default: all) environments."""
        super().reset(env_indices)
        self._last_input[slice(None) if env_indices is None else env_indices] = np.nan

    def learn(self, state: Any, dt: float) -> list[DBBModel]:
        """One update from the last applied input and the rates since; the current models.

        ``state``: the box state now (a :class:`~dbb_gym.model.bbox.DBBState` batch);
        ``dt``: the control period. Environments with no input applied since their reset
        keep their estimate.
        """
        measured = (box_rates(state) - self._last_rates) / dt  # [d'', theta''], eq. (4)
        fresh = np.isfinite(self._last_input).all(axis=1)
        self.update(np.nan_to_num(self._last_input), measured, mask=fresh)
        return self.models()

    def applied(self, u: NDArray[np.float64], state: Any) -> None:
        """Record the input ``u`` ``(B, 5)`` applied at ``state`` (for the next :meth:`learn`)."""
        self._last_input = np.array(np.asarray(u, dtype=np.float64)[:, :3])
        self._last_rates = box_rates(state)


def _matrix(prior: Any) -> NDArray[np.float64]:
    """A prior's J: a :class:`~dbb_gym.model.dbb.DBBModel`'s, or the array itself."""
    return prior.interaction_matrix if isinstance(prior, DBBModel) else np.asarray(prior, float)


def box_rates(state: Any) -> NDArray[np.float64]:
    """``(B, 4)`` a box state's ``[d_x', d_y', d_z', theta']``.

    Their change over a control period, divided by it, is the measured response of eq. (4).
    """
    return np.concatenate([state.dims_rate, np.asarray(state.yaw_rate)[:, None]], axis=1)


def excitation_gate(bound: float) -> float:
    """``min_excitation`` for inputs bounded by ``bound``: ``EXCITATION_PER_BOUND min(bound, 1)``.

    The paper-scale presets' bound (alpha = 10, 15) gives 1e-3; the cloth's (0.05), whose
    deformation inputs are a few 1e-4, gives 5e-5.
    """
    return EXCITATION_PER_BOUND * min(check.positive("bound", bound), 1.0)


def identity_prior() -> NDArray[np.float64]:
    """A prior that knows only the structure: d_x'' = G_x'', d_y'' = G_y'', theta'' = phi''."""
    J = np.zeros((4, 3))
    J[0, 0] = J[1, 1] = J[3, 2] = 1.0
    return J
