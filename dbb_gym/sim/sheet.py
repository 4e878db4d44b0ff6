"""Batched mass-spring-damper sheet held by kinematic grippers.

This is the simulated "real" object of the paper (Section V: a 2 x 3 m sheet of 77
point masses, 20 N/m, 0.5 N s/m, 0.025 kg; docs/design.md §2). The package's
controllers never read its parameters: they see node positions (the measured points
v_m of Definition 1) and the grippers' states.

Conventions
-----------
* World frame z up, floor at z = 0.
* Nodes form an ``nx x ny`` grid; node ``(ix, iy)`` has index ``iy * nx + ix`` and rest
  position ``(-Lx/2 + ix Lx/(nx-1), -Ly/2 + iy Ly/(ny-1), z_g)``: the sheet's nominal
  x side (length ``Lx``) lies along the world x axis at zero yaw.
* Every array carries a leading batch axis ``B``; the state is stored contiguously per
  environment, ``(B, n, 3)``, which is what the compiled kernel walks.
* Environments of one batch share the grid, geometry, gravity and grippers' height; each
  may have its own material (stiffness, damping, nodal mass, hence substep) and its own
  grasp nodes (:meth:`SheetSim.assign`), so that domain randomisation keeps batching.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.sim import kernels

GRAVITY = 9.81  # m/s^2


def check_proposition_1(grasp_points: NDArray[np.float64], center: NDArray[np.float64]) -> None:
    """Raise unless consecutive grippers are less than pi apart around ``center``.

    Proposition 1 of the paper: with every angular gap between neighbouring grippers
    (sorted by angle around the BB centroid c) below pi, each BB horizontal axis has a
    gripper on either side for any orientation, so the half-inputs of eq. (9) balance
    (Remark 1).

    Args:
        grasp_points: ``(N, 2)`` planar gripper positions (m), N >= 3.
        center: ``(2,)`` planar BB centroid (m).
    """
    points = check.finite_array("grasp_points", grasp_points, (None, 2))
    c = check.finite_array("center", center, (2,))
    if points.shape[0] < 3:
        raise ValueError(f"grasp_points needs N >= 3 grippers, got N = {points.shape[0]}")
    rel = points - c
    if np.any(np.hypot(rel[:, 0], rel[:, 1]) < 1e-9):
        raise ValueError("grasp_points: a gripper sits on the BB centroid (Proposition 1 "
                         "needs every gripper at a defined angle around c)")
    angles = np.sort(np.arctan2(rel[:, 1], rel[:, 0]))
    gaps = np.diff(np.r_[angles, angles[0] + 2.0 * np.pi])
    largest = float(np.max(gaps))
    if largest >= np.pi - 1e-9:
        raise ValueError(
            "grasp layout violates Proposition 1: neighbouring grippers must be less than "
            f"pi rad apart around the BB centroid, largest gap is {largest:.4f} rad "
            "(allowed range: (0, pi))"
        )


@dataclass(frozen=True)
class SheetConfig:
    """Material and geometry of the simulated sheet.

    Attributes:
        size: ``(Lx, Ly)`` side lengths of the flat sheet (m); Lx along the BB x axis.
        grid: ``(nx, ny)`` number of nodes along each side (>= 2 each).
        stiffness: spring constant of every structural and shear spring (N/m).
        damping: damper along each spring's axis (N s/m), acting on the relative
            velocity projected on the spring. The paper's "0.5 N s/m".
        nodal_mass: mass of each node (kg).
        air_drag: linear drag of each node against the world frame (N s/m); 0 = off.
        shear: add diagonal (shear) springs.
        bending: add 2-hop (bending) springs along both grid directions.
        bending_stiffness: stiffness of the bending springs (N/m); ``None`` = ``stiffness``.
        gravity: gravitational acceleration (m/s^2).
        floor: nodes cannot go below z = 0 (unilateral contact, no friction).
        gripper_height: height z_g of the grippers' plane (m).
        substep_safety: fraction (0, 1] of the stability limit used as the substep.
    """

    size: tuple[float, float] = (2.0, 3.0)
    grid: tuple[int, int] = (7, 11)
    stiffness: float = 20.0
    damping: float = 0.5
    nodal_mass: float = 0.025
    air_drag: float = 0.0
    shear: bool = True
    bending: bool = False
    bending_stiffness: float | None = None
    gravity: float = GRAVITY
    floor: bool = True
    gripper_height: float = 1.7
    substep_safety: float = 0.8

    def __post_init__(self) -> None:
        if len(self.size) != 2:
            raise ValueError(f"size must be (Lx, Ly), got {self.size!r}")
        if len(self.grid) != 2:
            raise ValueError(f"grid must be (nx, ny), got {self.grid!r}")
        object.__setattr__(
            self, "size", (check.positive("size[0]", self.size[0]),
                           check.positive("size[1]", self.size[1]))
        )
        object.__setattr__(
            self, "grid", (check.integer_at_least("grid[0]", self.grid[0], 2),
                           check.integer_at_least("grid[1]", self.grid[1], 2))
        )
        check.positive("stiffness", self.stiffness)
        check.non_negative("damping", self.damping)
        check.positive("nodal_mass", self.nodal_mass)
        check.non_negative("air_drag", self.air_drag)
        check.non_negative("gravity", self.gravity)
        check.positive("gripper_height", self.gripper_height)
        check.in_range("substep_safety", self.substep_safety, 1e-3, 1.0)
        if self.bending_stiffness is not None:
            check.positive("bending_stiffness", self.bending_stiffness)

    @property
    def num_nodes(self) -> int:
        """Number of point masses ``nx * ny``."""
        return self.grid[0] * self.grid[1]

    def node_index(self, ix: int, iy: int) -> int:
        """Index of grid node ``(ix, iy)``."""
        nx, ny = self.grid
        if not (0 <= ix < nx and 0 <= iy < ny):
            raise ValueError(f"grid node ({ix}, {iy}) must lie in [0, {nx - 1}] x [0, {ny - 1}]")
        return iy * nx + ix

    def rest_positions(self) -> NDArray[np.float64]:
        """Flat, unstretched node positions centred at the origin, shape ``(n, 3)``."""
        (lx, ly), (nx, ny) = self.size, self.grid
        xs = np.linspace(-lx / 2, lx / 2, nx)
        ys = np.linspace(-ly / 2, ly / 2, ny)
        gx, gy = np.meshgrid(xs, ys)  # (ny, nx): index iy * nx + ix after ravel
        return np.stack([gx.ravel(), gy.ravel(), np.full(nx * ny, self.gripper_height)], axis=1)


@dataclass(frozen=True)
class GraspLayout:
    """Which nodes the grippers hold, in counter-clockwise order around the sheet.

    Build one with :meth:`corners`, :meth:`paper_three`, :meth:`paper_five` or
    :meth:`from_nodes`; :class:`SheetSim` checks it against the sheet (range, uniqueness,
    N >= 3, Proposition 1).
    """

    nodes: tuple[int, ...]
    name: str = "custom"

    @classmethod
    def corners(cls, config: SheetConfig) -> GraspLayout:
        """Four grippers at the sheet's corners (paper configurations 1 and 4)."""
        nx, ny = config.grid
        idx = config.node_index
        return cls((idx(0, 0), idx(nx - 1, 0), idx(nx - 1, ny - 1), idx(0, ny - 1)), "corners")

    @classmethod
    def paper_three(cls, config: SheetConfig) -> GraspLayout:
        """Paper configuration 2: two corners of one long side, middle of the other."""
        nx, ny = config.grid
        idx = config.node_index
        return cls((idx(0, 0), idx(nx - 1, (ny - 1) // 2), idx(0, ny - 1)), "three")

    @classmethod
    def three_short(cls, config: SheetConfig) -> GraspLayout:
        """Three grippers: the corners of one short side, the middle of the other.

        The random tasks' team of three. On the paper's 2 x 3 m sheet it hangs 1.19 m at
        rest; the paper's three (:meth:`paper_three`) hangs 1.56 m, beyond the shield's
        d_z^max of 1.5 m, at any stretch the deformation envelope allows
        (docs/beyond.md, "Teams of 3, 4 and 5").
        """
        nx, ny = config.grid
        idx = config.node_index
        return cls((idx(0, 0), idx(nx - 1, 0), idx((nx - 1) // 2, ny - 1)), "three-short")

    @classmethod
    def paper_five(cls, config: SheetConfig) -> GraspLayout:
        """Paper configuration 3: the four corners plus the middle node of one long side."""
        nx, ny = config.grid
        idx = config.node_index
        return cls(
            (idx(0, 0), idx(nx - 1, 0), idx(nx - 1, (ny - 1) // 2), idx(nx - 1, ny - 1),
             idx(0, ny - 1)),
            "five",
        )

    @classmethod
    def from_nodes(cls, nodes: tuple[int, ...] | list[int], name: str = "custom") -> GraspLayout:
        """Any node indices (checked against the sheet by :class:`SheetSim`)."""
        return cls(tuple(int(n) for n in nodes), name)

    @property
    def num_grippers(self) -> int:
        """Number of grippers N."""
        return len(self.nodes)

    def validate(self, config: SheetConfig) -> None:
        """Raise ``ValueError`` unless the layout fits the sheet and Proposition 1 holds."""
        n = config.num_nodes
        if len(self.nodes) < 3:
            raise ValueError(f"grasp layout needs N >= 3 grippers, got N = {len(self.nodes)}")
        for k, node in enumerate(self.nodes):
            if not 0 <= node < n:
                raise ValueError(f"grasp node index nodes[{k}] = {node} must lie in [0, {n - 1}]")
        if len(set(self.nodes)) != len(self.nodes):
            raise ValueError(f"grasp nodes must be distinct, got {self.nodes}")
        rest = config.rest_positions()[list(self.nodes), :2]
        check_proposition_1(rest, np.zeros(2))


def grasp_reach(config: SheetConfig, grasp: GraspLayout) -> float:
    """Largest distance (m) of a grasped node from the grasp centroid, at rest."""
    rest = config.rest_positions()[list(grasp.nodes), :2]
    return float(np.max(np.linalg.norm(rest - rest.mean(axis=0), axis=1)))


@dataclass(frozen=True)
class SheetTopology:
    """Springs of a sheet and their constants, derived once from a :class:`SheetConfig`."""

    first: NDArray[np.intp]  # (S,) node index at one end
    second: NDArray[np.intp]  # (S,) node index at the other end
    rest_length: NDArray[np.float64]  # (S,) m
    stiffness: NDArray[np.float64]  # (S,) N/m
    damping: NDArray[np.float64]  # (S,) N s/m
    incidence: sp.csr_matrix = field(repr=False)  # (n, S): +1 at first, -1 at second

    @classmethod
    def build(cls, config: SheetConfig) -> SheetTopology:
        """Structural (+ shear, + bending) springs of the grid of ``config``."""
        nx, ny = config.grid
        idx = np.arange(nx * ny).reshape(ny, nx)  # idx[iy, ix]
        pairs: list[tuple[NDArray[np.intp], NDArray[np.intp], float]] = []
        k, kb = config.stiffness, config.bending_stiffness or config.stiffness
        pairs.append((idx[:, :-1].ravel(), idx[:, 1:].ravel(), k))  # structural along x
        pairs.append((idx[:-1, :].ravel(), idx[1:, :].ravel(), k))  # structural along y
        if config.shear:
            pairs.append((idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), k))
            pairs.append((idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), k))
        if config.bending:
            pairs.append((idx[:, :-2].ravel(), idx[:, 2:].ravel(), kb))
            pairs.append((idx[:-2, :].ravel(), idx[2:, :].ravel(), kb))
        first = np.concatenate([p[0] for p in pairs])
        second = np.concatenate([p[1] for p in pairs])
        stiffness = np.concatenate([np.full(p[0].size, p[2]) for p in pairs])
        # Damping proportional to stiffness per spring (Rayleigh-like): c_s = c k_s / k.
        damping = stiffness * (config.damping / config.stiffness)
        rest = config.rest_positions()
        rest_length = np.linalg.norm(rest[second] - rest[first], axis=1)
        s = first.size
        incidence = sp.csr_matrix(
            (np.r_[np.ones(s), -np.ones(s)],
             (np.r_[first, second], np.r_[np.arange(s), np.arange(s)])),
            shape=(nx * ny, s),
        )
        return cls(first, second, rest_length, stiffness, damping, incidence)

    def laplacian_max_eigenvalue(self, weights: NDArray[np.float64], num_nodes: int) -> float:
        """Largest eigenvalue of the weighted graph Laplacian.

        It bounds the largest eigenvalue of the 3-D stiffness (or damping) matrix in any
        configuration of the sheet; Gershgorin's bound is used above 600 nodes.
        """
        lap = self.incidence @ sp.diags(weights) @ self.incidence.T
        if num_nodes <= 600:
            return float(np.linalg.eigvalsh(lap.toarray())[-1])
        return float(np.max(np.asarray(abs(lap).sum(axis=1))))  # Gershgorin


PHYSICS_BACKENDS = ("auto", "numba", "numpy")

#: SheetConfig fields every environment of one batch shares (the rest is material).
SHARED_FIELDS = ("size", "grid", "air_drag", "shear", "bending", "gravity", "floor",
                 "gripper_height")


def stable_substep(config: SheetConfig, topology: SheetTopology) -> float:
    """Largest stable substep of semi-implicit Euler for this sheet, times the safety.

    For a mode with stiffness rate w^2 = lambda_K / m and damping rate beta = lambda_C / m,
    semi-implicit Euler is stable iff ``h^2 w^2 + 2 h beta < 4`` (Jury test on the 2 x 2
    update matrix). The worst mode is bounded by the Laplacians' largest eigenvalues;
    nodal air drag adds ``c_air / m`` to beta.
    """
    n, m = config.num_nodes, config.nodal_mass
    w2 = topology.laplacian_max_eigenvalue(topology.stiffness, n) / m
    beta = topology.laplacian_max_eigenvalue(topology.damping, n) / m + config.air_drag / m
    h_max = (-beta + math.sqrt(beta * beta + 4.0 * w2)) / w2
    return config.substep_safety * h_max


#: Most substeps per control period a sheet may need: a stiffer or lighter material makes
#: the simulation slower in proportion (1e9 N/m would need millions per period and never
#: settle), so it is refused at construction instead.
MAX_SUBSTEPS = 2000


def substep_count(config: SheetConfig, topology: SheetTopology, control_dt: float) -> int:
    """Substeps per control period for a stable simulation; refuses more than MAX_SUBSTEPS."""
    h = stable_substep(config, topology)
    count = max(1, math.ceil(control_dt / h))
    if count > MAX_SUBSTEPS:
        raise ValueError(
            f"sheet: stiffness {config.stiffness:g} N/m with nodal_mass {config.nodal_mass:g} "
            f"kg (damping {config.damping:g}) is stable only with substeps of {h:.3g} s: "
            f"{count} per {control_dt:g} s control period, more than the {MAX_SUBSTEPS} "
            "allowed (dbb_gym.sim.sheet.MAX_SUBSTEPS); lower the stiffness or damping or "
            "raise the nodal mass")
    return count


@functools.lru_cache(maxsize=256)
def _material(config: SheetConfig, control_dt: float
              ) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """Per-spring stiffness and damping ``(S,)`` and the substep count of a material."""
    topology = SheetTopology.build(config)
    return topology.stiffness, topology.damping, substep_count(config, topology, control_dt)


class SheetSim:
    """B sheets, each held by N double-integrator grippers, stepped at once.

    Each call to :meth:`step` advances every environment by one control period
    ``control_dt`` with constant planar gripper accelerations, in semi-implicit Euler
    substeps (``num_substeps`` for the template's material; each environment uses its own
    material's count, :attr:`env_substeps`). Grasped nodes are kinematic: every substep
    their position and velocity are overwritten with their gripper's (z = z_g, vz = 0).

    Args:
        config: material and geometry (every environment's until :meth:`assign`).
        grasp: grasp layout (validated, including Proposition 1).
        num_envs: batch size B >= 1.
        control_dt: control period (s).
        max_speed: a node faster than this (m/s) marks its environment diverged.
        initial_state: ``"settled"`` (default) starts every env from the cached hanging
            equilibrium; ``"flat"`` from the flat, unstretched sheet at the grippers'
            height (used to compute that equilibrium).
        backend: ``"numba"`` (the compiled kernel, :mod:`dbb_gym.sim.kernels`),
            ``"numpy"`` (the reference path) or ``"auto"`` (numba when installed); both
            give bit-identical states.
    """

    def __init__(
        self,
        config: SheetConfig,
        grasp: GraspLayout,
        num_envs: int = 1,
        control_dt: float = 0.05,
        max_speed: float = 50.0,
        initial_state: str = "settled",
        backend: str = "auto",
    ) -> None:
        if initial_state not in ("settled", "flat"):
            raise ValueError(f"initial_state must be 'settled' or 'flat', got {initial_state!r}")
        grasp.validate(config)
        self.config = config
        self.grasp = grasp
        self.num_envs = check.integer_at_least("num_envs", num_envs, 1)
        self.control_dt = check.positive("control_dt", control_dt)
        self.max_speed = check.positive("max_speed", max_speed)
        self.topology = SheetTopology.build(config)
        self.num_substeps = substep_count(config, self.topology, self.control_dt)
        self.substep = self.control_dt / self.num_substeps
        if backend not in PHYSICS_BACKENDS:
            raise ValueError(f"backend must be one of {PHYSICS_BACKENDS}, got {backend!r}")
        if backend == "numba" and not kernels.AVAILABLE:
            raise ValueError("backend='numba' needs numba (pip install numba)")
        if backend == "auto":
            backend = "numba" if kernels.PHYSICS_COMPILED else "numpy"
        self.backend = backend
        n, b, g = config.num_nodes, self.num_envs, grasp.num_grippers
        # Each environment's material and grasp nodes (assign() changes them).
        self.configs = [config] * b
        self.grasps = [grasp] * b
        springs = self.topology.first.size
        self._stiffness = np.tile(self.topology.stiffness, (b, 1))  # (B, S) N/m
        self._damping = np.tile(self.topology.damping, (b, 1))  # (B, S) N s/m
        self._mass = np.full(b, config.nodal_mass)  # (B,) kg
        self.env_substeps = np.full(b, self.num_substeps, dtype=np.int64)
        self._h = np.full(b, self.substep)  # (B,) s
        self._grasp_nodes = np.tile(np.asarray(grasp.nodes, dtype=np.intp), (b, 1))  # (B, N)
        assert self._stiffness.shape == (b, springs)
        # State contiguous per environment: (B, n, 3) nodes, (B, N, 2) grippers.
        self._x = np.zeros((b, n, 3))
        self._v = np.zeros((b, n, 3))
        self._gp = np.zeros((b, g, 2))
        self._gv = np.zeros((b, g, 2))
        self._grasp_force = np.zeros((b, g, 3))
        self.time = np.zeros(b)
        self.diverged = np.zeros(b, dtype=bool)
        self._flat_start = initial_state == "flat"
        self.reset()

    # ------------------------------------------------------------------ state access
    @property
    def num_nodes(self) -> int:
        """Number of sheet nodes n."""
        return self.config.num_nodes

    @property
    def num_grippers(self) -> int:
        """Number of grippers N."""
        return self.grasp.num_grippers

    @property
    def nodes(self) -> NDArray[np.float64]:
        """Node positions (m), ``(B, n, 3)`` (the live state: do not write)."""
        return self._x

    @property
    def node_velocities(self) -> NDArray[np.float64]:
        """Node velocities (m/s), ``(B, n, 3)``."""
        return self._v

    @property
    def gripper_positions(self) -> NDArray[np.float64]:
        """Planar gripper positions (m), ``(B, N, 2)``."""
        return self._gp

    @property
    def gripper_velocities(self) -> NDArray[np.float64]:
        """Planar gripper velocities (m/s), ``(B, N, 2)``."""
        return self._gv

    @property
    def grasp_forces(self) -> NDArray[np.float64]:
        """Force (N) each gripper applies to its node, ``(B, N, 3)``.

        Balances the springs and gravity at the last substep (the node's inertia excluded).
        """
        return self._grasp_force

    def get_state(self) -> dict[str, NDArray[np.float64]]:
        """Copy of the full dynamic state (batch-first arrays)."""
        return {
            "nodes": self.nodes.copy(),
            "node_velocities": self.node_velocities.copy(),
            "gripper_positions": self.gripper_positions.copy(),
            "gripper_velocities": self.gripper_velocities.copy(),
            "time": self.time.copy(),
            "diverged": self.diverged.copy(),
        }

    def set_state(self, state: dict[str, NDArray[np.float64]]) -> None:
        """Restore a state produced by :meth:`get_state` (same B, n, N)."""
        self._x[...] = state["nodes"]
        self._v[...] = state["node_velocities"]
        self._gp[...] = state["gripper_positions"]
        self._gv[...] = state["gripper_velocities"]
        self.time[...] = state["time"]
        self.diverged[...] = state["diverged"]

    # ------------------------------------------------------------------ per-env sheets
    def assign(self, env: int, config: SheetConfig, grasp: GraspLayout) -> None:
        """Give environment ``env`` its own material and grasp nodes (from its next reset).

        ``config`` may differ from the template's in material only (stiffness, bending
        stiffness, damping, nodal mass, substep safety: fields outside
        :data:`SHARED_FIELDS`); ``grasp`` must hold as many grippers.
        """
        env = check.integer_at_least("env", env, 0)
        if env >= self.num_envs:
            raise ValueError(f"env must lie in [0, {self.num_envs - 1}], got {env}")
        for name in SHARED_FIELDS:
            if getattr(config, name) != getattr(self.config, name):
                raise ValueError(f"config.{name} must equal the batch's "
                                 f"({getattr(self.config, name)!r}) to share one simulator, "
                                 f"got {getattr(config, name)!r}")
        if grasp.num_grippers != self.num_grippers:
            raise ValueError(f"grasp: the batch has {self.num_grippers} grippers, got "
                             f"{grasp.num_grippers}")
        if config == self.configs[env] and grasp == self.grasps[env]:
            return
        grasp.validate(config)
        stiffness, damping, substeps = _material(config, self.control_dt)
        self.configs[env], self.grasps[env] = config, grasp
        self._stiffness[env], self._damping[env] = stiffness, damping
        self._mass[env] = config.nodal_mass
        self.env_substeps[env] = substeps
        self._h[env] = self.control_dt / substeps
        self._grasp_nodes[env] = grasp.nodes

    # ------------------------------------------------------------------ reset / step
    def reset(
        self,
        positions: NDArray[np.float64] | None = None,
        yaws: NDArray[np.float64] | None = None,
        env_mask: NDArray[np.bool_] | None = None,
    ) -> None:
        """Place the settled rest state of the sheet, at rest, in the selected envs.

        Args:
            positions: ``(B, 2)`` planar position of the rest sheet's grid centre (m);
                default the origin.
            yaws: ``(B,)`` yaw of the sheet's x side (rad); default 0.
            env_mask: ``(B,)`` which environments to reset; default all.
        """
        b = self.num_envs
        pos = np.zeros((b, 2)) if positions is None else check.finite_array(
            "positions", positions, (b, 2))
        yaw = np.zeros(b) if yaws is None else check.finite_array("yaws", yaws, (b,))
        mask = np.ones(b, dtype=bool) if env_mask is None else np.asarray(env_mask, dtype=bool)
        if mask.shape != (b,):
            raise ValueError(f"env_mask must have shape ({b},), got {mask.shape}")
        chosen = np.flatnonzero(mask)
        if self._flat_start:
            rest = np.broadcast_to(self.config.rest_positions(), (chosen.size, self.num_nodes, 3))
        else:  # (n, 3) each, centred, yaw 0
            rest = np.stack([settled_rest_state(self.configs[i], self.grasps[i])
                             for i in chosen])
        cos, sin = np.cos(yaw[mask])[:, None], np.sin(yaw[mask])[:, None]
        self._x[mask, :, 0] = rest[..., 0] * cos - rest[..., 1] * sin + pos[mask, 0, None]
        self._x[mask, :, 1] = rest[..., 0] * sin + rest[..., 1] * cos + pos[mask, 1, None]
        self._x[mask, :, 2] = rest[..., 2]
        self._v[mask] = 0.0
        self._gp[mask] = self._x[chosen[:, None], self._grasp_nodes[chosen], :2]
        self._gv[mask] = 0.0
        self._grasp_force[mask] = 0.0
        self.time[mask] = 0.0
        self.diverged[mask] = False

    def step(self, gripper_accelerations: NDArray[np.float64],
             env_mask: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
        """Advance one control period with constant planar gripper accelerations.

        Args:
            gripper_accelerations: ``(B, N, 2)`` accelerations (m/s^2), finite.
            env_mask: ``(B,)`` the environments to advance (default all); the others keep
                their state and time.

        Returns:
            ``(B,)`` boolean mask of environments that diverged (now or earlier, since
            their last reset): a non-finite state or a node faster than ``max_speed``.
        """
        b, g = self.num_envs, self.num_grippers
        acc = np.ascontiguousarray(
            check.finite_array("gripper_accelerations", gripper_accelerations, (b, g, 2)))
        substeps = self.env_substeps
        moving = np.ones(b, bool)
        if env_mask is not None:
            moving = np.asarray(env_mask, bool)
            substeps = np.where(moving, substeps, 0)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            if self.backend == "numba":
                bad = self._advance_compiled(acc, substeps)
            else:
                self._advance_numpy(acc, substeps)
                speed2 = np.einsum("bnk,bnk->bn", self._v, self._v)
                bad = ~np.all(np.isfinite(speed2), axis=1) | (np.max(speed2, axis=1)
                                                               > self.max_speed**2)
        self.diverged |= bad & moving
        self.time += np.where(moving, self.control_dt, 0.0)
        return self.diverged.copy()

    def _advance_compiled(self, acc: NDArray[np.float64], substeps: NDArray[np.int64]
                          ) -> NDArray[np.bool_]:
        """All ``substeps`` of one period, compiled (bit-identical); the diverged envs."""
        top, cfg, inc = self.topology, self.config, self.topology.incidence
        bad = np.empty(self.num_envs, dtype=bool)
        order = np.argsort(substeps, kind="stable")  # SIMD groups of close counts
        kernels.advance(self._x, self._v, self._gp, self._gv, self._grasp_force, acc,
                        top.first, top.second, top.rest_length, self._stiffness,
                        self._damping, inc.indptr, inc.indices, inc.data, self._grasp_nodes,
                        self._h, substeps, self._mass, cfg.gravity, cfg.air_drag,
                        cfg.gripper_height, cfg.floor, self.max_speed, bad, order)
        return bad

    def _advance_numpy(self, acc: NDArray[np.float64], substeps: NDArray[np.int64]) -> None:
        """All ``substeps`` of one control period, the environments of each count at once."""
        counts = np.unique(substeps)
        for count in counts[counts > 0]:
            whole = counts.size == 1
            envs = slice(None) if whole else np.flatnonzero(substeps == count)
            # A view of the whole batch, else copies written back below.
            x, v, gp, gv = self._x[envs], self._v[envs], self._gp[envs], self._gv[envs]
            grasp_force = self._grasp_force[envs]
            for _ in range(int(count)):
                self._substep(envs, x, v, gp, gv, grasp_force, acc[envs])
            if not whole:
                self._x[envs], self._v[envs], self._gp[envs], self._gv[envs] = x, v, gp, gv
                self._grasp_force[envs] = grasp_force

    def _forces(self, envs: slice | NDArray[np.intp], x: NDArray[np.float64],
                v: NDArray[np.float64]) -> NDArray[np.float64]:
        """Spring, damper, gravity and drag forces on every node, ``(b, n, 3)``."""
        top = self.topology
        stiffness, damping = self._stiffness[envs], self._damping[envs]
        delta = x[:, top.second] - x[:, top.first]  # (B, S, 3)
        # Dot products written out, summed x + y + z: the compiled kernel does the same
        # operations in the same order (an einsum's order depends on its SIMD path).
        length = np.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1]
                         + delta[..., 2] * delta[..., 2])
        unit = delta / np.maximum(length, 1e-12)[..., None]
        rel_vel = v[:, top.second] - v[:, top.first]
        tension = stiffness * (length - top.rest_length)
        tension += damping * (rel_vel[..., 0] * unit[..., 0] + rel_vel[..., 1] * unit[..., 1]
                                  + rel_vel[..., 2] * unit[..., 2])
        pull = tension[..., None] * unit  # force on `first`, towards `second`
        b, s = pull.shape[:2]
        by_spring = np.ascontiguousarray(pull.transpose(1, 0, 2)).reshape(s, 3 * b)
        force = (top.incidence @ by_spring).reshape(-1, b, 3).transpose(1, 0, 2)
        force[..., 2] -= (self._mass[envs] * self.config.gravity)[:, None]
        if self.config.air_drag > 0.0:
            force -= self.config.air_drag * v
        return force

    def _substep(self, envs: slice | NDArray[np.intp], x: NDArray[np.float64],
                 v: NDArray[np.float64], gp: NDArray[np.float64], gv: NDArray[np.float64],
                 grasp_force: NDArray[np.float64], acc: NDArray[np.float64]) -> None:
        """One substep of the environments ``envs`` (their state arrays, in place)."""
        cfg, h = self.config, self._h[envs][:, None, None]
        rows, grasp = np.arange(x.shape[0])[:, None], self._grasp_nodes[envs]
        force = self._forces(envs, x, v)
        grasp_force[...] = -force[rows, grasp]
        v += (h / self._mass[envs][:, None, None]) * force
        x += h * v
        gp += h * gv + (0.5 * h * h) * acc
        gv += h * acc
        x[rows, grasp, :2] = gp
        x[rows, grasp, 2] = cfg.gripper_height
        v[rows, grasp, :2] = gv
        v[rows, grasp, 2] = 0.0
        if cfg.floor:
            below = x[..., 2] < 0.0
            if below.any():
                x[..., 2][below] = 0.0
                vz = v[..., 2]
                vz[below] = np.maximum(vz[below], 0.0)


def settled_rest_state(config: SheetConfig, grasp: GraspLayout) -> NDArray[np.float64]:
    """Equilibrium node positions ``(n, 3)`` of the sheet hanging from its grippers.

    Starts flat at the grippers' height and integrates with extra nodal drag (a fast
    critically-damped settle that does not change the equilibrium) until every node is
    slower than 1e-5 m/s, or 60 s of simulated time. Cached per (config, grasp).
    """
    return settled_state(config, grasp)


@functools.lru_cache(maxsize=256)
def settled_state(config: SheetConfig, grasp: GraspLayout,
                  stretch: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.float64]:
    """Equilibrium node positions ``(n, 3)`` with the grasp stretched by ``(Δd_x, Δd_y)``.

    Each gripper is moved from its rest position by ``sgn(p_i) Δd / 2`` along the sheet's
    axes (``p_i`` its rest position from the grid centre), as the box's d_x'' and d_y''
    move it (eq. 9), and the sheet settles from its flat state stretched the same way
    (as :func:`settled_rest_state`, which is the stretch 0). Cached per argument.
    """
    delta = check.finite_array("stretch", stretch, (2,))
    rest = config.rest_positions()
    size = np.array([*config.size, 1.0])  # z unscaled: the grippers' height
    start = rest * (1.0 + np.r_[delta, 0.0] / size)
    held = rest[list(grasp.nodes), :2]
    held = held + np.sign(np.round(held, 9)) * delta / 2.0
    settle_cfg = replace(config, air_drag=max(config.air_drag, 20.0 * config.nodal_mass))
    sim = SheetSim(settle_cfg, grasp, num_envs=1, initial_state="flat")
    sim.set_state({**sim.get_state(), "nodes": start[None], "gripper_positions": held[None]})
    zero = np.zeros((1, grasp.num_grippers, 2))
    for _ in range(int(60.0 / sim.control_dt)):
        sim.step(zero)
        if np.max(np.abs(sim.node_velocities)) < 1e-5:
            break
    if sim.diverged[0]:
        raise RuntimeError("sheet diverged while settling: check the material parameters")
    state = sim.nodes[0].copy()
    state.flags.writeable = False
    return state


def held_dims(config: SheetConfig, grasp: GraspLayout,
              stretch: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.float64]:
    """``(d_x, d_y, d_z)`` (m) of the sheet hanging still from the stretched grasp.

    The extents of :func:`settled_state` along the sheet's axes: d_z is how far the sheet
    hangs below the grippers, which the shield's d_z^max bounds (eq. 34; it keeps the
    sheet off the floor).
    """
    return np.ptp(settled_state(config, grasp, tuple(float(x) for x in stretch)), axis=0)
