"""Identification of the DBB model, Section III-B and V-A of the paper.

* :func:`measure_responses` runs the measurement protocol in the simulator: from the
  settled rest state, one constant input ``[G_x'', G_y'', phi'']`` is applied through
  eq. (9) (with ``c_t''^BB = 0``) for ``window`` seconds, the bounding box is extracted
  every control period, and ``d''`` and ``theta''`` are the least-squares fits of
  ``d(t) - d(0) = d'' t^2 / 2`` and ``theta(t) - theta(0) = theta'' t^2 / 2`` over the
  window (the system starts at rest, so the rate term vanishes). This is a smoothed form
  of the finite differences (5)-(8), which on a swinging mesh are too noisy to use raw.
* :func:`least_squares` solves eq. (12) with the regressor (13) and measurements (14).
* :func:`observability_indices` computes O1..O5 from A's singular values.
* :func:`maximize_index` is Algorithm 1 at fixed experiment size S (docs/design.md §5:
  the removal step keeps the design whose index is *highest*, as the text says).
* :func:`model_mse` is eq. (36).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.model.bbox import YAW_METHODS, BoundingBoxTracker
from dbb_gym.model.dbb import DBBModel, gripper_accelerations
from dbb_gym.sim.sheet import GraspLayout, SheetConfig, SheetSim

NUM_PARAMETERS = 9  # r: free entries of J (k13 = k23 = k33 = 0)


# ---------------------------------------------------------------------------- protocol
@dataclass(frozen=True)
class MeasurementProtocol:
    """How one identification measurement is taken in the simulator.

    Attributes:
        window: duration of the constant input (s).
        control_dt: period of the bounding-box samples and of eq. (9) updates (s).
        yaw_method: bounding-box yaw estimator (see :mod:`dbb_gym.model.bbox`).
    """

    window: float = 1.0
    control_dt: float = 0.05
    yaw_method: str = "grasp"

    def __post_init__(self) -> None:
        check.positive("window", self.window)
        check.positive("control_dt", self.control_dt)
        if self.window < 2 * self.control_dt:
            raise ValueError(
                f"window must be >= 2 * control_dt = {2 * self.control_dt}, got {self.window}")
        if self.yaw_method not in YAW_METHODS:
            raise ValueError(f"yaw_method must be one of {YAW_METHODS}, got {self.yaw_method!r}")

    @property
    def num_steps(self) -> int:
        """Control periods in one window."""
        return int(round(self.window / self.control_dt))


def candidate_pool(
    size: int, rng: np.random.Generator, deformation_max: float = 0.4, rotation_max: float = 0.3
) -> NDArray[np.float64]:
    """Candidate inputs eta: ``(size, 3)`` uniform in ``[-G, G]^2 x [-Phi, Phi]``.

    Args:
        size: number of candidates (the paper: 2500 per configuration).
        rng: seeded generator.
        deformation_max: bound G on |G_x''|, |G_y''| (m/s^2).
        rotation_max: bound Phi on |phi''| (rad/s^2).
    """
    size = check.integer_at_least("size", size, 1)
    check.positive("deformation_max", deformation_max)
    check.positive("rotation_max", rotation_max)
    scale = np.array([deformation_max, deformation_max, rotation_max])
    return rng.uniform(-1.0, 1.0, size=(size, 3)) * scale


def measure_responses(
    config: SheetConfig,
    grasp: GraspLayout,
    inputs: NDArray[np.float64],
    protocol: MeasurementProtocol | None = None,
    batch_size: int = 1024,
    progress: bool = False,
) -> NDArray[np.float64]:
    """Measured ``[d_x'', d_y'', d_z'', theta'']`` for each input, shape ``(P, 4)``.

    Every input runs in its own simulated environment (batched), from the settled rest
    state at the origin with yaw 0; see the module docstring for the protocol.

    Args:
        config: sheet material and geometry.
        grasp: grasp layout.
        inputs: ``(P, 3)`` inputs ``[G_x'', G_y'', phi'']`` (m/s^2, rad/s^2).
        protocol: measurement protocol (default :class:`MeasurementProtocol()`).
        batch_size: environments simulated at once.
        progress: show a progress bar.
    """
    protocol = protocol or MeasurementProtocol()
    inputs = check.finite_array("inputs", inputs, (None, 3))
    batch_size = check.integer_at_least("batch_size", batch_size, 1)
    steps = protocol.num_steps
    t = protocol.control_dt * np.arange(1, steps + 1)
    basis = 0.5 * t**2  # d(t) - d(0) = d'' t^2 / 2
    out = np.empty((inputs.shape[0], 4))
    starts = range(0, inputs.shape[0], batch_size)
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="measuring", unit="batch")
    nominal = config.size
    for start in starts:
        batch = inputs[start:start + batch_size]
        b = batch.shape[0]
        sim = SheetSim(config, grasp, num_envs=b, control_dt=protocol.control_dt)
        tracker = BoundingBoxTracker(protocol.yaw_method, nominal_dims=nominal)
        state = tracker.reset(sim.nodes, sim.gripper_positions)
        d0, yaw0 = state.dims.copy(), state.yaw.copy()
        u = np.zeros((b, 5))
        u[:, :3] = batch
        trace = np.empty((steps, b, 4))
        for k in range(steps):
            acc = gripper_accelerations(
                sim.gripper_positions, sim.gripper_velocities, state.center,
                state.center_rate, state.yaw, state.yaw_rate, u,
            )
            sim.step(acc)
            state = tracker.update(sim.nodes, sim.gripper_positions, protocol.control_dt)
            trace[k, :, :3] = state.dims - d0
            trace[k, :, 3] = state.yaw - yaw0
        out[start:start + b] = np.einsum("k,kbj->bj", basis, trace) / np.dot(basis, basis)
    return out


# ---------------------------------------------------------------------------- least squares
def regressor_matrix(inputs: NDArray[np.float64]) -> NDArray[np.float64]:
    """A of eq. (13): ``blkdiag([Gx Gy], [Gx Gy], [Gx Gy], [Gx Gy phi])``, ``(4S, 9)``."""
    X = check.finite_array("inputs", inputs, (None, 3))
    s = X.shape[0]
    A = np.zeros((4 * s, NUM_PARAMETERS))
    for row in range(3):
        A[row * s:(row + 1) * s, 2 * row:2 * row + 2] = X[:, :2]
    A[3 * s:, 6:] = X
    return A


def measurement_vector(responses: NDArray[np.float64]) -> NDArray[np.float64]:
    """B of eq. (14): ``[dx''_1..dx''_S, dy''_1.., dz''_1.., theta''_1..]``, ``(4S,)``."""
    Y = check.finite_array("responses", responses, (None, 4))
    return Y.T.reshape(-1)


def parameters_to_matrix(k: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 9 free parameters ``[k11, k12, k21, k22, k31, k32, k41, k42, k43]`` as J."""
    J = np.zeros((4, 3))
    J[0, :2], J[1, :2], J[2, :2], J[3, :] = k[0:2], k[2:4], k[4:6], k[6:9]
    return J


def least_squares(inputs: NDArray[np.float64], responses: NDArray[np.float64]) -> DBBModel:
    """The DBB model fitted to S measurements. Eq. (12) of the paper.

    ``k = (A^T A)^-1 A^T b`` with A from eq. (13) and b from eq. (14), solved with an
    orthogonal factorisation (``lstsq``) rather than the normal equations.

    Args:
        inputs: ``(S, 3)`` inputs ``[G_x'', G_y'', phi'']``, S >= 3.
        responses: ``(S, 4)`` measured ``[d_x'', d_y'', d_z'', theta'']``.
    """
    X = check.finite_array("inputs", inputs, (None, 3))
    Y = check.finite_array("responses", responses, (X.shape[0], 4))
    if X.shape[0] < 3:
        raise ValueError(f"inputs needs S >= 3 measurements, got S = {X.shape[0]}")
    k, *_ = np.linalg.lstsq(regressor_matrix(X), measurement_vector(Y), rcond=None)
    return DBBModel(parameters_to_matrix(np.asarray(k, dtype=np.float64)))


def model_mse(
    model: DBBModel, inputs: NDArray[np.float64], responses: NDArray[np.float64]
) -> float:
    """Mean squared error of the model on measurements. Eq. (36) of the paper.

    ``MSE = 1/S sum_i ||[d''_i, theta''_i] - [d~_i, theta~_i]||^2``: squared error
    summed over the four outputs, averaged over the S measurements.
    """
    X = check.finite_array("inputs", inputs, (None, 3))
    Y = check.finite_array("responses", responses, (X.shape[0], 4))
    return float(np.mean(np.sum((Y - model.predict(X)) ** 2, axis=1)))


# ---------------------------------------------------------------------------- indices
def _sigma_from_gram(gram3: NDArray[np.float64]) -> NDArray[np.float64]:
    """A's 9 singular values from the 3 x 3 Gram matrices ``X^T X`` (``(..., 3, 3)``).

    A is block diagonal, so its singular values are those of its blocks: three copies of
    ``sigma([Gx Gy])`` and ``sigma([Gx Gy phi])``. Sorted descending, ``(..., 9)``.
    """
    e2 = np.linalg.eigvalsh(gram3[..., :2, :2])
    e3 = np.linalg.eigvalsh(gram3)
    sigma = np.sqrt(np.clip(np.concatenate([e2, e2, e2, e3], axis=-1), 0.0, None))
    return -np.sort(-sigma, axis=-1)


def singular_values(inputs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Singular values sigma_1 >= ... >= sigma_9 of A (eq. 13) for ``(..., S, 3)`` inputs."""
    X = np.asarray(inputs, dtype=np.float64)
    return _sigma_from_gram(np.einsum("...si,...sj->...ij", X, X))


def _o1(sigma: NDArray[np.float64], s: int) -> NDArray[np.float64]:
    with np.errstate(divide="ignore"):
        return np.exp(np.mean(np.log(sigma), axis=-1)) / np.sqrt(s)


def _o5(sigma: NDArray[np.float64], s: int) -> NDArray[np.float64]:
    with np.errstate(divide="ignore"):
        return 1.0 / np.sum(1.0 / sigma, axis=-1)


#: O1..O5 of Section III-B as functions of (sigma sorted descending, S).
INDEX_FUNCTIONS: dict[str, Callable[[NDArray[np.float64], int], NDArray[np.float64]]] = {
    "O1": _o1,
    "O2": lambda sigma, s: sigma[..., -1] / sigma[..., 0],
    "O3": lambda sigma, s: sigma[..., -1],
    "O4": lambda sigma, s: sigma[..., -1] ** 2 / sigma[..., 0],
    "O5": _o5,
}
INDEX_NAMES = tuple(INDEX_FUNCTIONS)


def observability_indices(inputs: NDArray[np.float64]) -> dict[str, float]:
    """O1..O5 of the regressor built from ``(S, 3)`` inputs (Section III-B).

    ``O1 = (sigma_1...sigma_r)^(1/r) / sqrt(S)``, ``O2 = sigma_r / sigma_1``,
    ``O3 = sigma_r``, ``O4 = sigma_r^2 / sigma_1``, ``O5 = (sum 1/sigma_i)^-1``, r = 9.
    """
    X = check.finite_array("inputs", inputs, (None, 3))
    sigma = singular_values(X)
    return {name: float(fn(sigma, X.shape[0])) for name, fn in INDEX_FUNCTIONS.items()}


def o1_upper_bound(deformation_max: float, rotation_max: float) -> float:
    """The largest O1 any design of inputs in ``[-G, G]^2 x [-Phi, Phi]`` can reach, any S.

    A's Gram matrix is block diagonal: three copies of the (G_x'', G_y'') moment matrix M2
    (rows d_x'', d_y'', d_z'') and the (G_x'', G_y'', phi'') one M3 (row theta''), so
    ``prod sigma^2 = det(M2)^3 det(M3)``. Hadamard's inequality with every entry in the box
    gives ``det M2 <= (S G^2)^2`` and ``det M3 <= S^3 G^4 Phi^2``, hence
    ``O1 = (prod sigma)^(1/9) / sqrt(S) <= G^(8/9) Phi^(1/9)``, with equality for any
    two-level orthogonal design (S a multiple of 4). The bound does not depend on S, and
    repeating a design leaves O1 unchanged: O1's peak value is set by the input box, and
    its position by how densely a finite pool fills the box's corners, not by S itself.
    """
    check.positive("deformation_max", deformation_max)
    check.positive("rotation_max", rotation_max)
    return float(deformation_max ** (8 / 9) * rotation_max ** (1 / 9))


@dataclass(frozen=True)
class ExperimentDesign:
    """Result of :func:`maximize_index`.

    Attributes:
        rows: ``(S,)`` indices of the chosen inputs in the candidate pool.
        value: final index value.
        history: index value after each exchange (first entry: the initial design).
    """

    rows: NDArray[np.intp]
    value: float
    history: list[float] = field(default_factory=list)


def maximize_index(
    pool: NDArray[np.float64],
    size: int,
    index: str = "O1",
    rng: np.random.Generator | None = None,
    tolerance: float = 1e-3,
    max_iterations: int = 500,
    initial: NDArray[np.intp] | None = None,
) -> ExperimentDesign:
    """Algorithm 1: exchange inputs between the design and the pool to maximise O.

    Each iteration adds the candidate whose addition gives the highest index, then
    removes the row whose removal leaves the highest index ("remove input that less
    diminishes O"; the printed lines 19-22 keep the opposite, see docs/design.md §5),
    and stops when the gain falls to ``tolerance`` or below. Since removing the row just
    added is one of the options, the index never decreases. Candidates already in the
    design are not added again.

    Args:
        pool: ``(P, 3)`` candidate inputs eta, P > S.
        size: experiment size S >= 3.
        index: one of ``"O1"..."O5"``.
        rng: generator for the random initial design (ignored if ``initial`` is given).
        tolerance: stopping tolerance on the index gain (paper: 1e-3).
        max_iterations: safety bound on the exchanges.
        initial: optional ``(S,)`` initial design (pool rows).
    """
    X = check.finite_array("pool", pool, (None, 3))
    s = check.integer_at_least("size", size, 3)
    if X.shape[0] <= s:
        raise ValueError(f"pool needs more than size = {s} candidates, got {X.shape[0]}")
    if index not in INDEX_FUNCTIONS:
        raise ValueError(f"index must be one of {INDEX_NAMES}, got {index!r}")
    check.non_negative("tolerance", tolerance)
    fn = INDEX_FUNCTIONS[index]
    if initial is None:
        rng = rng if rng is not None else np.random.default_rng()
        rows = rng.choice(X.shape[0], size=s, replace=False)
    else:
        rows = np.asarray(initial, dtype=np.intp).copy()
        if rows.shape != (s,) or len(set(rows.tolist())) != s:
            raise ValueError(f"initial must hold {s} distinct pool rows, got {rows!r}")
    outer = np.einsum("pi,pj->pij", X, X)  # (P, 3, 3) rank-one terms
    gram = outer[rows].sum(axis=0)
    value = float(fn(_sigma_from_gram(gram), s))
    history = [value]
    for _ in range(max_iterations):
        # Add: the candidate maximising O of the (S + 1)-design (lines 7-15).
        added = fn(_sigma_from_gram(gram + outer), s + 1)
        added[rows] = -np.inf
        best = int(np.argmax(added))
        grown_rows = np.r_[rows, best]
        grown = gram + outer[best]
        # Remove: the row whose removal leaves O highest (lines 16-24, as the text says).
        removed = fn(_sigma_from_gram(grown - outer[grown_rows]), s)
        drop = int(np.argmax(removed))
        new_value = float(removed[drop])
        if new_value < value:  # cannot happen in exact arithmetic; guards round-off
            break
        rows = np.delete(grown_rows, drop)
        gram = grown - outer[grown_rows[drop]]
        gain, value = new_value - value, new_value
        history.append(value)
        if gain <= tolerance:
            break
    return ExperimentDesign(rows=rows, value=value, history=history)


# ---------------------------------------------------------------------------- pipeline
@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify_model`.

    Attributes:
        model: the fitted DBB model.
        inputs: ``(S, 3)`` the design's inputs. responses: ``(S, 4)`` their measurements.
        design: the Algorithm 1 run that chose the inputs.
    """

    model: DBBModel
    inputs: NDArray[np.float64]
    responses: NDArray[np.float64]
    design: ExperimentDesign


def identify_model(
    config: SheetConfig,
    grasp: GraspLayout,
    samples: int = 7,
    index: str = "O1",
    rng: np.random.Generator | None = None,
    pool_size: int = 2500,
    deformation_max: float | None = None,
    rotation_max: float = 0.3,
    tolerance: float = 1e-3,
    protocol: MeasurementProtocol | None = None,
) -> Identification:
    """The paper's identification of J from an index-maximising design of S inputs.

    Choose S inputs maximising ``index`` over a random pool (Algorithm 1), measure only
    those S in the simulator, fit J by least squares (eq. 12).

    ``deformation_max`` defaults to 0.2 x the sheet's shorter side per s^2 (0.4 m/s^2 for
    the 2 x 3 m sheet), so that a 1 s window deforms any sheet by the same fraction.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    g_max = 0.2 * min(config.size) if deformation_max is None else deformation_max
    pool = candidate_pool(pool_size, rng, g_max, rotation_max)
    design = maximize_index(pool, samples, index, rng, tolerance)
    inputs = pool[design.rows]
    responses = measure_responses(config, grasp, inputs, protocol)
    return Identification(least_squares(inputs, responses), inputs, responses, design)
