"""Ground-parallel bounding box of a point set, and its yaw over time.

Definitions 1-2 of the paper and docs/design.md §3:

* at t = 0 the yaw theta_0 comes from the minimal-area rectangle of the points projected
  on the ground plane (rotating calipers on the convex hull), with the axis order chosen
  so that d_x matches the object's nominal x side;
* later the yaw follows a continuous estimator (below); the dimensions are the extents of
  the points in the BB frame, ``d = max - min``, and c is the centre of that box (not the
  mean of the points).

Yaw estimators (``YAW_METHODS``):

``"pca"``
    The paper's: theta_k = theta_0 - phi_0 + phi_k with phi the principal direction of
    the points (3-D SVD of the centred points, ``atan2(V_21, V_11)``), unwrapped mod pi to
    the value nearest phi_{k-1}. It jumps by 90 degrees when the two horizontal variances
    cross, e.g. on the way from 2 x 3 to 2.4 x 2.4 m (docs/design.md §3.2).
``"kabsch"``
    2-D Procrustes (Kabsch) rotation of the current horizontal points against the points
    at t = 0, both centred on their means: well defined through square shapes.
``"grasp"``
    The same Procrustes rotation applied to the grippers' own positions (the grasp
    polygon) instead of the mesh. Default: the grippers do not swing, so the sheet's
    pendulum motion does not enter the yaw loop (docs/design.md §11).

Angles are unwrapped against the previous estimate, so theta is continuous through any
number of turns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

from dbb_gym import _validation as check
from dbb_gym.model import kernels as compiled
from dbb_gym.model.dbb import rotation_2d, wrap_angle

YAW_METHODS = ("grasp", "kabsch", "pca")


@dataclass(frozen=True)
class BoundingBox:
    """A batch of ground-parallel bounding boxes.

    Attributes:
        center: ``(B, 3)`` centroid c (m).
        dims: ``(B, 3)`` dimensions ``[d_x, d_y, d_z]`` (m).
        yaw: ``(B,)`` orientation theta around z (rad).
    """

    center: NDArray[np.float64]
    dims: NDArray[np.float64]
    yaw: NDArray[np.float64]


@dataclass(frozen=True)
class DBBState(BoundingBox):
    """A bounding box with its rates from finite differences (eqs. 6 and 8).

    Attributes:
        center_rate: ``(B, 3)`` c' (m/s).
        dims_rate: ``(B, 3)`` d' (m/s).
        yaw_rate: ``(B,)`` theta' (rad/s).
    """

    center_rate: NDArray[np.float64]
    dims_rate: NDArray[np.float64]
    yaw_rate: NDArray[np.float64]


def select_state(mask: NDArray[np.bool_], a: DBBState, b: DBBState) -> DBBState:
    """Entry by entry, ``a`` where ``mask`` ``(B,)`` holds, else ``b``."""
    m = np.asarray(mask, bool)

    def pick(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.where(m.reshape(-1, *([1] * (np.ndim(x) - 1))), x, y).astype(np.float64)

    return DBBState(pick(a.center, b.center), pick(a.dims, b.dims), pick(a.yaw, b.yaw),
                    pick(a.center_rate, b.center_rate), pick(a.dims_rate, b.dims_rate),
                    pick(a.yaw_rate, b.yaw_rate))


def box_with_yaw(points: NDArray[np.float64], yaw: NDArray[np.float64]) -> BoundingBox:
    """Bounding box of ``points`` ``(B, M, 3)`` whose horizontal axes have yaw ``(B,)``.

    ``d = max - min`` of the points' coordinates in the BB frame, c the box centre.
    """
    pts = np.asarray(points, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    if compiled.ENABLED:
        center, dims = compiled.box_with_yaw(np.ascontiguousarray(pts), np.ascontiguousarray(yaw))
        return BoundingBox(center=center, dims=dims, yaw=yaw.copy())
    R = rotation_2d(yaw)  # (B, 2, 2)
    local = np.einsum("bji,bmj->bmi", R, pts[..., :2])  # R^T p (about the origin)
    lo = np.concatenate([local.min(axis=1), pts[..., 2].min(axis=1)[:, None]], axis=1)
    hi = np.concatenate([local.max(axis=1), pts[..., 2].max(axis=1)[:, None]], axis=1)
    mid = 0.5 * (lo + hi)
    center = np.concatenate([np.einsum("bij,bj->bi", R, mid[:, :2]), mid[:, 2:]], axis=1)
    return BoundingBox(center=center, dims=hi - lo, yaw=yaw.copy())


def min_area_rectangle(points_xy: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
    """Minimal-area enclosing rectangle of planar points (rotating calipers).

    Args:
        points_xy: ``(M, 2)`` points (m), M >= 1.

    Returns:
        ``(angle, extents)``: the rectangle's first axis angle in [0, pi/2) (rad) and the
        extents ``(2,)`` along that axis and the perpendicular one (m).
    """
    pts = check.finite_array("points_xy", points_xy, (None, 2))
    try:
        hull = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # collinear or too few points: any edge direction
        hull = pts
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2)
    if angles.size == 0:
        angles = np.zeros(1)
    R = rotation_2d(angles)  # (E, 2, 2)
    local = np.einsum("eji,mj->emi", R, hull)
    extents = local.max(axis=1) - local.min(axis=1)  # (E, 2)
    best = int(np.argmin(extents[:, 0] * extents[:, 1]))
    return float(angles[best]), extents[best]


def initial_yaw(
    points_xy: NDArray[np.float64],
    nominal_dims: tuple[float, float] | NDArray[np.float64] | None = None,
    reference_yaw: float = 0.0,
) -> float:
    """theta_0 of Definition 2 from the minimal rectangle of the points at t = 0.

    Among the rectangle's four axis choices (angle + k pi/2) keep those whose x extent
    best matches ``nominal_dims[0]`` (the object's nominal x side; default: the longer
    side goes to y, as for the paper's 2 x 3 m sheet), then the one nearest
    ``reference_yaw``.
    """
    angle, extents = min_area_rectangle(points_xy)
    candidates = angle + np.arange(4) * np.pi / 2
    ext_x = np.where(np.arange(4) % 2 == 0, extents[0], extents[1])
    ext_y = np.where(np.arange(4) % 2 == 0, extents[1], extents[0])
    if nominal_dims is None:
        mismatch = np.maximum(ext_x - ext_y, 0.0)
    else:
        mismatch = np.abs(ext_x - float(nominal_dims[0])) + np.abs(ext_y - float(nominal_dims[1]))
    ok = mismatch <= mismatch.min() + 1e-9
    distance = np.abs(wrap_angle(candidates - reference_yaw))
    distance[~ok] = np.inf
    return float(wrap_angle(candidates[int(np.argmin(distance))]))


def principal_direction(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Phi of Definition 2: ``atan2(V_21, V_11)`` of the SVD of the centred points.

    Args:
        points: ``(B, M, 3)``.

    Returns:
        ``(B,)`` principal horizontal direction (rad), defined mod pi.
    """
    pts = np.asarray(points, dtype=np.float64)
    centred = pts - pts.mean(axis=1, keepdims=True)
    _, _, vh = np.linalg.svd(centred, full_matrices=False)
    return np.arctan2(vh[:, 0, 1], vh[:, 0, 0])


def procrustes_rotation(
    points_xy: NDArray[np.float64], reference_xy: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Angle of the least-squares rotation taking ``reference_xy`` onto ``points_xy``.

    2-D Kabsch: both sets ``(B, M, 2)`` are centred on their means; the optimal angle is
    ``atan2(sum r x q, sum r . q)``. Returns ``(B,)`` in (-pi, pi].
    """
    if compiled.ENABLED:
        return compiled.procrustes_rotation(np.ascontiguousarray(points_xy, dtype=np.float64),
                                            np.ascontiguousarray(reference_xy, dtype=np.float64))
    q = points_xy - points_xy.mean(axis=1, keepdims=True)
    r = reference_xy - reference_xy.mean(axis=1, keepdims=True)
    cross = np.sum(r[..., 0] * q[..., 1] - r[..., 1] * q[..., 0], axis=1)
    dot = np.sum(r[..., 0] * q[..., 0] + r[..., 1] * q[..., 1], axis=1)
    return np.arctan2(cross, dot)


class BoundingBoxTracker:
    """Deformable bounding box of a batch of point sets over time (Definition 2).

    Args:
        method: yaw estimator, one of ``YAW_METHODS`` (see the module docstring).
        nominal_dims: ``(d_x, d_y)`` nominal horizontal sides of the object (m), used to
            order the axes of the t = 0 minimal rectangle; ``None``: longer side along y.
        reference_yaw: preferred theta_0 among the rectangle's equivalent axes (rad).
    """

    def __init__(
        self,
        method: str = "grasp",
        nominal_dims: tuple[float, float] | None = None,
        reference_yaw: float | NDArray[np.float64] = 0.0,
    ) -> None:
        if method not in YAW_METHODS:
            raise ValueError(f"method must be one of {YAW_METHODS}, got {method!r}")
        self.method = method
        self.nominal_dims = nominal_dims
        self.reference_yaw = reference_yaw
        self._state: DBBState | None = None
        self._theta0 = np.zeros(0)
        self._phi_prev = np.zeros(0)
        self._phi0 = np.zeros(0)
        self._ref_xy = np.zeros((0, 0, 2))

    @property
    def state(self) -> DBBState:
        """The last estimate (raises before :meth:`reset`)."""
        if self._state is None:
            raise RuntimeError("BoundingBoxTracker.reset must be called before state")
        return self._state

    def _tracked_points(
        self, points: NDArray[np.float64], grasp_points: NDArray[np.float64] | None
    ) -> NDArray[np.float64]:
        if self.method == "grasp":
            if grasp_points is None:
                raise ValueError("grasp_points are required by the 'grasp' yaw method")
            return np.asarray(grasp_points, dtype=np.float64)[..., :2]
        return points[..., :2]

    def reset(
        self,
        points: NDArray[np.float64],
        grasp_points: NDArray[np.float64] | None = None,
        env_mask: NDArray[np.bool_] | None = None,
    ) -> DBBState:
        """Start tracking: theta_0 from the minimal rectangle, rates zero.

        Args:
            points: ``(B, M, 3)`` measured object points (m).
            grasp_points: ``(B, N, 2|3)`` gripper positions (required by ``"grasp"``).
            env_mask: ``(B,)`` which batch entries to (re)start; default all. Entries
                not selected keep their history (used by auto-resetting vector envs).
        """
        pts = check.finite_array("points", points, (None, None, 3))
        b = pts.shape[0]
        mask = np.ones(b, dtype=bool) if env_mask is None else np.asarray(env_mask, bool)
        if self._theta0.shape[0] != b:
            if not mask.all():
                raise ValueError("env_mask: the first reset must select every environment")
            self._theta0 = np.zeros(b)
            self._phi0 = np.zeros(b)
            self._phi_prev = np.zeros(b)
        ref = np.broadcast_to(np.asarray(self.reference_yaw, dtype=np.float64), (b,))
        tracked = self._tracked_points(pts, grasp_points)
        if self._ref_xy.shape != tracked.shape:
            self._ref_xy = tracked.copy()
        for k in np.flatnonzero(mask):
            self._theta0[k] = initial_yaw(pts[k, :, :2], self.nominal_dims, float(ref[k]))
        self._ref_xy[mask] = tracked[mask]
        if self.method == "pca":
            phi = principal_direction(pts)
            self._phi0[mask] = phi[mask]
            self._phi_prev[mask] = phi[mask]
        old = self._state if self._state is not None and self._state.yaw.shape == (b,) else None
        yaw = self._theta0.copy() if old is None else np.where(mask, self._theta0, old.yaw)
        box = box_with_yaw(pts, yaw)
        if old is None:
            zero3 = np.zeros((b, 3))
            self._state = DBBState(box.center, box.dims, box.yaw, zero3, zero3.copy(), np.zeros(b))
        else:
            m3 = mask[:, None]
            self._state = DBBState(
                np.where(m3, box.center, old.center), np.where(m3, box.dims, old.dims),
                box.yaw, np.where(m3, 0.0, old.center_rate),
                np.where(m3, 0.0, old.dims_rate), np.where(mask, 0.0, old.yaw_rate),
            )
        return self._state

    def estimate_yaw(
        self, points: NDArray[np.float64], grasp_points: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """Continuous yaw ``(B,)`` of the current points, unwrapped against the last one."""
        prev = self.state.yaw
        if self.method == "pca":
            phi = principal_direction(points)
            # Unwrap mod pi to the value nearest phi_{k-1} (docs/design.md §3.1).
            phi = self._phi_prev + 0.5 * wrap_angle(2.0 * (phi - self._phi_prev))
            self._phi_prev = phi
            raw = self._theta0 - self._phi0 + phi
        else:
            tracked = self._tracked_points(points, grasp_points)
            raw = self._theta0 + procrustes_rotation(tracked, self._ref_xy)
        return prev + wrap_angle(raw - prev)

    def update(
        self,
        points: NDArray[np.float64],
        grasp_points: NDArray[np.float64] | None = None,
        dt: float = 0.05,
        env_mask: NDArray[np.bool_] | None = None,
    ) -> DBBState:
        """New box from the current points; rates by backward differences (eqs. 6, 8).

        Args:
            points: ``(B, M, 3)`` measured object points (m).
            grasp_points: ``(B, N, 2|3)`` gripper positions (required by ``"grasp"``).
            dt: time since the previous call (s).
            env_mask: ``(B,)`` the entries to update (default all); the others keep their
                state and history.
        """
        pts = np.asarray(points, dtype=np.float64)
        dt = check.positive("dt", dt)
        prev = self.state
        phi_prev = self._phi_prev
        box = box_with_yaw(pts, self.estimate_yaw(pts, grasp_points))
        new = DBBState(
            box.center, box.dims, box.yaw,
            (box.center - prev.center) / dt, (box.dims - prev.dims) / dt,
            (box.yaw - prev.yaw) / dt,
        )
        if env_mask is not None:
            keep = ~np.asarray(env_mask, bool)
            new = select_state(keep, prev, new)
            if self.method == "pca":
                self._phi_prev = np.where(keep, phi_prev, self._phi_prev)
        self._state = new
        return self._state
