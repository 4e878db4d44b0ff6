"""Nominal controllers, eqs. (15)-(18) of the paper (docs/design.md §6).

``G'' = -k1d e_d - k2d d'`` (x, y components), ``phi'' = -k1r e_theta - k2r theta'``
with e_theta wrapped to (-pi, pi], and ``c_t''^BB = R^T (-k1t e_c - k2t c')`` (horizontal
components; the target's z is ignored, eq. 1). Stacked as u_n (eq. 18).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model.bbox import DBBState
from dbb_gym.model.dbb import rotation_2d, wrap_angle


@dataclass(frozen=True)
class NominalGains:
    """Positive gains of eqs. (15)-(17)."""

    k1d: float = 0.4
    k2d: float = 1.0
    k1r: float = 1.0
    k2r: float = 2.5
    k1t: float = 0.01
    k2t: float = 0.3

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            check.positive(name, value)

    @classmethod
    def preset(cls, name: str) -> NominalGains:
        """The paper's gains: ``"static"`` (V-B), ``"dynamic"`` (V-C), ``"realistic"`` (V-D)."""
        if name not in GAIN_PRESETS:
            raise ValueError(f"gain preset must be one of {sorted(GAIN_PRESETS)}, got {name!r}")
        return GAIN_PRESETS[name]

    def fast(self) -> NominalGains:
        """These gains with the translation loop sped up (``k1t = 0.1``, ``k2t = 0.6``).

        The paper's ``k1t = 0.01`` needs 140-195 s for a 6-12 m trip; 0.1 with
        ``k2t = 0.6`` (near critical damping, ``k2t^2 ~ 4 k1t``) covers it in under 60 s,
        and the shield keeps it safe (not in the paper; docs/design.md §6).
        """
        return replace(self, k1t=FAST_TRANSLATION[0], k2t=FAST_TRANSLATION[1])

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form."""
        return asdict(self)


#: ``(k1t, k2t)`` of :meth:`NominalGains.fast`.
FAST_TRANSLATION = (0.1, 0.6)

GAIN_PRESETS = {
    "static": NominalGains(0.4, 1.0, 1.0, 2.5, 0.01, 0.3),
    "dynamic": NominalGains(1.0, 2.0, 1.5, 3.0, 0.01, 0.3),
    "realistic": NominalGains(0.02, 0.5, 0.01, 0.3, 0.0005, 0.06),
}


@dataclass(frozen=True)
class Target:
    """Target configuration of the bounding box (eqs. 1-3).

    Attributes:
        position: ``(2,)`` planar target of the centroid c_t (m).
        dims: ``(3,)`` target dimensions d_t (m); only d_x and d_y are steered.
        yaw: target yaw theta_t (rad).
    """

    position: tuple[float, float]
    dims: tuple[float, float, float]
    yaw: float = 0.0

    def __post_init__(self) -> None:
        position = check.finite_array("target.position", self.position, (2,))
        object.__setattr__(self, "position", tuple(position.tolist()))
        dims = check.finite_array("target.dims", self.dims, (3,))
        if np.any(dims <= 0):
            raise ValueError(f"target.dims must be > 0, got {dims.tolist()}")
        object.__setattr__(self, "dims", tuple(dims.tolist()))
        object.__setattr__(self, "yaw", float(check.finite_array("target.yaw", self.yaw, ())))


@dataclass(frozen=True)
class TargetBatch:
    """One target per environment (same fields as :class:`Target`, batched).

    Attributes:
        position: ``(B, 2)`` (m). dims: ``(B, 3)`` (m). yaw: ``(B,)`` (rad).
    """

    position: NDArray[np.float64]
    dims: NDArray[np.float64]
    yaw: NDArray[np.float64]

    @classmethod
    def of(cls, targets: list[Target]) -> TargetBatch:
        """Stack single targets."""
        return cls(np.array([t.position for t in targets]), np.array([t.dims for t in targets]),
                   np.array([t.yaw for t in targets]))


def errors(state: DBBState, target: Target | TargetBatch
           ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """e_c (B, 2), e_d (B, 3) and e_theta (B,) of eqs. (1)-(3), e_theta wrapped."""
    e_c = state.center[:, :2] - np.asarray(target.position)
    e_d = state.dims - np.asarray(target.dims)
    e_theta = wrap_angle(state.yaw - target.yaw)
    return e_c, e_d, e_theta


class NominalController:
    """u_n of eq. (18) from the DBB state and the target.

    Args:
        gains: the PD gains (e.g. ``NominalGains.preset("static")``).
    """

    def __init__(self, gains: NominalGains | None = None) -> None:
        self.gains = gains or NominalGains()

    def __call__(self, state: DBBState, target: Target | TargetBatch) -> NDArray[np.float64]:
        """``(B, 5)`` nominal control ``[G_x'', G_y'', phi'', c_tx''^BB, c_ty''^BB]``."""
        e_c, e_d, e_theta = errors(state, target)
        u = pd_law(self.gains, e_c, e_d, e_theta, state.center_rate[:, :2], state.dims_rate,
                   state.yaw_rate)
        u[:, 3:5] = np.einsum("bji,bj->bi", rotation_2d(state.yaw), u[:, 3:5])  # eq. (17): R^T
        return u


def pd_law(gains: NominalGains, center_error: NDArray[np.float64],
           dims_error: NDArray[np.float64], yaw_error: NDArray[np.float64],
           center_rate: NDArray[np.float64], dims_rate: NDArray[np.float64],
           yaw_rate: NDArray[np.float64]) -> NDArray[np.float64]:
    """The PD laws of eqs. (15)-(17), stacked as u of eq. (18), ``(B, 5)``.

    ``c_t''`` is returned in the frame of ``center_error`` and ``center_rate`` (``(B, 2)``
    each): give them in BB axes for eq. (17)'s ``c_t''^BB`` (the law is linear, so rotating
    the errors or the result is the same). ``dims_error``, ``dims_rate`` ``(B, >= 2)``;
    ``yaw_error`` (wrapped), ``yaw_rate`` ``(B,)``.
    """
    g = gains
    u = np.empty((np.shape(yaw_error)[0], 5))
    u[:, 0:2] = -g.k1d * dims_error[:, :2] - g.k2d * dims_rate[:, :2]  # eq. (15)
    u[:, 2] = -g.k1r * yaw_error - g.k2r * yaw_rate  # eq. (16)
    u[:, 3:5] = -g.k1t * center_error - g.k2t * center_rate  # eq. (17) before R^T
    return u
