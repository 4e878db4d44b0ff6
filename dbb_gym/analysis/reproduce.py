"""``dbb-gym reproduce``: the paper's method on the Section V scenarios (Figs. 4-8).

The method: J identified with an O1-maximising design of S = 7 inputs (Section V-A), the
nominal controllers (eqs. 15-18) and, unless ``shield=False``, the CBF-QP (eqs. 31-35).
Two departures, each an argument: the robots keep their formation (``formation_gain``,
docs/design.md §11; 0 = the paper's robots as printed), and a deadlock resolution can be
switched on (``deadlock``, off as in the paper; :mod:`dbb_gym.control.deadlock`).
:func:`run_scenario` returns a :class:`RunLog` of the whole closed loop; :func:`metrics`
and :func:`plot_run` turn it into ``metrics.json`` and figures.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.cbf.filter import CBFQPFilter
from dbb_gym.control.deadlock import DeadlockConfig, DeadlockResolver, StallRule
from dbb_gym.control.nominal import NominalController, errors
from dbb_gym.engine.config import FORMATION_GAIN
from dbb_gym.engine.plant import TransportCore, _grasp_shape_projector
from dbb_gym.model.dbb import DBBModel, rotation_2d
from dbb_gym.model.identification import identify_model
from dbb_gym.model.online import (
    LEARNED_ROWS,
    TRUST_RADIUS,
    RecursiveLeastSquares,
    box_rates,
    excitation_gate,
)
from dbb_gym.scenarios import Scenario


@dataclass
class RunLog:
    """Time series of one closed-loop run (index k: after k control steps)."""

    scenario: Scenario
    shield: bool
    model: DBBModel
    time: list[float] = field(default_factory=list)
    center: list[NDArray[np.float64]] = field(default_factory=list)
    dims: list[NDArray[np.float64]] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    center_rate: list[NDArray[np.float64]] = field(default_factory=list)
    dims_rate: list[NDArray[np.float64]] = field(default_factory=list)
    yaw_rate: list[float] = field(default_factory=list)
    clearance: list[float] = field(default_factory=list)
    sensed_clearance: list[float] = field(default_factory=list)
    grippers: list[NDArray[np.float64]] = field(default_factory=list)
    obstacles: list[NDArray[np.float64]] = field(default_factory=list)
    u_nominal: list[NDArray[np.float64]] = field(default_factory=list)
    u: list[NDArray[np.float64]] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    solve_time: list[float] = field(default_factory=list)
    snapshots: list[tuple[float, NDArray[np.float64]]] = field(default_factory=list)
    resolving: list[bool] = field(default_factory=list)
    sensed: list[NDArray[np.bool_]] = field(default_factory=list)
    # With online identification: per step, the measured box accelerations and the
    # a-priori errors of the online and of the offline model, [d_x'', d_y'', d_z'', theta''].
    measured_acceleration: list[NDArray[np.float64]] = field(default_factory=list)
    online_error: list[NDArray[np.float64]] = field(default_factory=list)
    offline_error: list[NDArray[np.float64]] = field(default_factory=list)
    online_J: NDArray[np.float64] | None = None
    diverged: bool = False
    formation_gain: float = 0.0
    deadlock: DeadlockConfig | None = None

    def array(self, name: str) -> NDArray[np.float64]:
        """A logged series as an array."""
        return np.asarray(getattr(self, name), dtype=np.float64)


def run_scenario(
    scenario: Scenario,
    shield: bool = True,
    model: DBBModel | None = None,
    snapshot_every: float | None = None,
    progress: bool = False,
    formation_gain: float = FORMATION_GAIN,
    deadlock: bool | DeadlockConfig | None = None,
    online: bool = False,
) -> RunLog:
    """Run the paper's method on one scenario (see the module docstring).

    ``snapshot_every`` (s) sets how often the mesh is stored for the figures (default: a
    twelfth of the duration). ``formation_gain``: the robots' formation keeping (1/s^2,
    the environments' default; 0 = off, the paper's robots as printed). ``deadlock``:
    resolve stalls behind obstacles (``True`` or a
    :class:`~dbb_gym.control.deadlock.DeadlockConfig`; needs the shield). ``online``: the
    shield's J is re-estimated every step by recursive least squares
    (:class:`~dbb_gym.model.online.RecursiveLeastSquares`) from the applied deformation
    input and the box's measured accelerations, starting from ``model`` (the offline one).
    """
    deadlock = DeadlockConfig.of(deadlock)
    if deadlock is not None and not shield:
        raise ValueError("deadlock resolution needs the shield (shield=True): the CBF-QP "
                         "makes its push safe")
    if model is None:
        model = identify_model(scenario.sheet, scenario.grasp_layout(),
                               scenario.identification_samples,
                               rng=np.random.default_rng(scenario.seed)).model
    core = TransportCore(scenario, num_envs=1, seed=scenario.seed,
                         formation_gain=check.non_negative("formation_gain", formation_gain))
    controller = NominalController(scenario.gains)
    shield_filter = CBFQPFilter(model, scenario.filter) if shield else None
    resolver = None if deadlock is None else DeadlockResolver(
        1, scenario.control_dt, min(scenario.sheet.size), deadlock)
    rls = RecursiveLeastSquares(model, min_excitation=excitation_gate(scenario.filter.alpha),
                                trust=TRUST_RADIUS, rows=LEARNED_ROWS) if online else None
    log = RunLog(scenario, shield, model, formation_gain=float(formation_gain),
                 deadlock=deadlock)
    snapshot_every = snapshot_every or scenario.duration / 12
    every = max(1, int(round(snapshot_every / scenario.control_dt)))
    steps = range(scenario.num_steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc=f"{scenario.name}{' + shield' if shield else ''}", unit="step")

    def record(state: Any, status: str, solve_time: float, u_n: Any, u: Any) -> None:
        pos, _, sensed = core.obstacle_states()
        log.time.append(float(core.time[0]))
        log.center.append(state.center[0].copy())
        log.dims.append(state.dims[0].copy())
        log.yaw.append(float(state.yaw[0]))
        log.center_rate.append(state.center_rate[0].copy())
        log.dims_rate.append(state.dims_rate[0].copy())
        log.yaw_rate.append(float(state.yaw_rate[0]))
        gap = core.clearance()[0]
        log.clearance.append(float(gap))
        log.sensed_clearance.append(float(gap) if sensed[0].any() else np.nan)
        log.grippers.append(core.sim.gripper_positions[0].copy())
        log.obstacles.append(pos[0].copy())
        log.sensed.append(sensed[0].copy())
        log.u_nominal.append(np.asarray(u_n).copy())
        log.u.append(np.asarray(u).copy())
        log.status.append(status)
        log.solve_time.append(solve_time)
        log.resolving.append(bool(resolver is not None and resolver.active[0]))
        if len(log.time) % every == 1 or every == 1:
            log.snapshots.append((float(core.time[0]), core.sim.nodes[0].copy()))

    state = core.state
    record(state, "none", 0.0, np.zeros(5), np.zeros(5))
    for _ in steps:
        u_n = controller(state, scenario.target)
        if shield_filter is not None:
            pos, vel, sensed = core.obstacle_states()
            if resolver is not None:  # the push is part of what the shield certifies
                u_n = resolver(state.center, state.yaw, state.dims, core.targets.position,
                               pos, core.safety_distances, sensed, u_n)
            models = None if rls is None else rls.models()  # online: kept safe for both
            u, (res,) = shield_filter(state, pos, vel, core.safety_distances, u_n,
                                      scenario.control_dt, sensed, models,
                                      None if rls is None else [model])
            status, solve_time = res.status, res.solve_time
        else:
            u, status, solve_time = u_n, "none", 0.0
        before = state
        state = core.step(u)
        if rls is not None:  # eq. (4) measured: the rates' change over the period
            measured = (box_rates(state) - box_rates(before)) / scenario.control_dt
            log.measured_acceleration.append(measured[0])
            log.offline_error.append(measured[0] - model.predict(u[0, :3]))
            log.online_error.append(rls.update(u[:, :3], measured)[0])
        record(state, status, solve_time, u_n[0], u[0])
        if core.sim.diverged[0]:
            log.diverged = True
            break
    log.snapshots.append((float(core.time[0]), core.sim.nodes[0].copy()))
    if rls is not None:
        log.online_J = rls.J[0].copy()
    return log


def metrics(log: RunLog) -> dict[str, Any]:
    """The ``metrics.json`` record of a run."""
    sc = log.scenario
    target = sc.target
    center, dims, yaw = log.array("center"), log.array("dims"), log.array("yaw")
    lim = sc.filter.limits
    e_c = np.linalg.norm(center[-1, :2] - np.asarray(target.position))
    e_d = np.abs(dims[-1] - np.asarray(target.dims))
    e_theta = float(np.abs(np.angle(np.exp(1j * (yaw[-1] - target.yaw)))))
    solve = np.asarray([t for t, s in zip(log.solve_time, log.status, strict=True)
                        if s != "none"])
    clearance = log.array("clearance")
    rates = {"center": log.array("center_rate")[:, :2], "yaw": log.array("yaw_rate")}
    overshoot = {
        "dims_above_max": float(np.max(dims - np.asarray(lim.dims_max), initial=-np.inf)),
        "dims_below_min": float(np.max(np.asarray(lim.dims_min) - dims, initial=-np.inf)),
        # Steps with some d outside [d^min, d^max] by more than 2 cm.
        "dims_steps_outside": int(np.sum(np.any((dims > np.asarray(lim.dims_max) + 0.02)
                                                | (dims < np.asarray(lim.dims_min) - 0.02),
                                                axis=1))),
        "yaw_rate_above_max": float(np.max(np.abs(rates["yaw"])) - lim.yaw_rate_max),
        "center_speed_above_max": float(np.max(np.abs(rates["center"])) - lim.center_speed_max),
        # The same bound on the mesh box's own finite-difference speed (includes swing).
        "mesh_center_speed_above_max": float(
            np.max(np.abs(np.diff(center[:, :2], axis=0))) / sc.control_dt
            - lim.center_speed_max),
    }
    finite = np.isfinite(clearance)
    stall = _stall_record(log)
    return {
        "longest_stall": stall["longest"],
        "stall": stall,
        "formation": _formation_record(log),
        "timeline": _timeline(log),
        "scenario": sc.name,
        "shield": log.shield,
        "min_clearance": float(np.min(clearance[finite])) if finite.any() else None,
        "collided": bool(np.any(clearance[finite] < 0.0)),
        "final_errors": {
            "center": float(e_c),
            "dims": float(np.max(e_d[:2])),
            "yaw": e_theta,
            "dz": float(e_d[2]),
        },
        "steps": len(log.time) - 1,
        "sim_time": float(log.time[-1]),
        "diverged": log.diverged,
        "qp_time_median": float(np.median(solve)) if solve.size else None,
        "qp_time_p99": float(np.percentile(solve, 99)) if solve.size else None,
        "qp_status_counts": dict(Counter(s for s in log.status[1:] if s != "none")),
        "limit_overshoot": overshoot,
        "model_J": log.model.to_list(),
        **({"online": _online_record(log)} if log.online_J is not None else {}),
    }


def _online_record(log: RunLog) -> dict[str, Any]:
    """Prediction errors of the online and offline models on the run's own measurements."""
    online, offline = log.array("online_error"), log.array("offline_error")
    half = len(online) // 2  # the second half: after the estimate has settled
    rms = lambda e: np.sqrt(np.mean(e * e, axis=0)).tolist()  # noqa: E731
    return {
        "J_final": np.asarray(log.online_J).tolist(),
        "rms_error_online": rms(online), "rms_error_offline": rms(offline),
        "rms_error_online_second_half": rms(online[half:]),
        "rms_error_offline_second_half": rms(offline[half:]),
    }


#: The formation the presets keep: RMS shape residual of the grasp polygon (what the box's
#: translation, stretch and rotation cannot express, :func:`formation`) at most this
#: fraction of the sheet's shorter side (0.1 m for the 2 x 3 m sheet).
FORMATION_TOLERANCE = 0.05
#: Centre tolerance of ``time_to_target``, fraction of the sheet's shorter side (0.1 m for
#: the 2 x 3 m sheet, as the tests' and the environments' default).
REACHED = 0.05


def formation(log: RunLog) -> dict[str, NDArray[np.float64]]:
    """The grasp polygon's shape over a run (true gripper positions).

    ``shape_residual`` ``(T,)``: RMS over the grippers of what is left of their BB
    coordinates after the best fit by the box's own modes (translation, stretch along
    its axes, rotation; :func:`~dbb_gym.engine.plant.shape_projector`), m: 0 for a
    rectangle of any size, the shear of a folding quadrilateral otherwise. The box cannot
    see it (its yaw and rates come from the same grippers). ``diagonals`` ``(T, 2)`` for
    four grippers (corners 0-2 and 1-3), else absent.
    """
    sc = log.scenario
    P = _grasp_shape_projector(sc.sheet, sc.grasp_layout())
    grippers = log.array("grippers")
    center, yaw = log.array("center")[:, :2], log.array("yaw")
    p_bb = np.einsum("tji,tnj->tni", rotation_2d(yaw), grippers - center[:, None])
    e = (p_bb.reshape(len(yaw), -1) @ P.T).reshape(p_bb.shape)
    out = {"shape_residual": np.sqrt(np.mean(np.sum(e * e, axis=-1), axis=-1))}
    if grippers.shape[1] == 4:
        out["diagonals"] = np.stack([np.linalg.norm(grippers[:, 2] - grippers[:, 0], axis=-1),
                                     np.linalg.norm(grippers[:, 3] - grippers[:, 1], axis=-1)],
                                    axis=-1)
    return out


def _formation_record(log: RunLog) -> dict[str, Any]:
    shape = formation(log)
    residual = shape["shape_residual"]
    side = min(log.scenario.sheet.size)
    out: dict[str, Any] = {
        "formation_gain": log.formation_gain,
        "shape_residual_max": float(residual.max()),
        "shape_residual_final": float(residual[-1]),
        "tolerance": FORMATION_TOLERANCE * side,
        "kept": bool(residual.max() <= FORMATION_TOLERANCE * side),
    }
    if "diagonals" in shape:
        diag = shape["diagonals"]
        out["diagonals_start"] = diag[0].tolist()
        out["diagonals_final"] = diag[-1].tolist()
        out["diagonal_ratio_min"] = float(np.min(diag.min(axis=1) / diag.max(axis=1)))
    return out


def _intervals(flags: NDArray[np.bool_], t: NDArray[np.float64], gap: float
               ) -> list[list[float]]:
    """``[start, end]`` times of the runs of True flags, runs less than ``gap`` s apart merged."""
    out: list[list[float]] = []
    for k in np.flatnonzero(flags):
        if out and t[k] - out[-1][1] <= gap:
            out[-1][1] = float(t[k])
        else:
            out.append([float(t[k]), float(t[k])])
    return out


def _timeline(log: RunLog) -> dict[str, Any]:
    """When things happen: obstacles sensed, the shield at work, the target reached."""
    sc = log.scenario
    t = log.array("time")
    e_c = _distance_to_target(log)
    each = np.asarray(log.sensed, bool).reshape(len(t), -1)  # (T, K)
    sensed = np.asarray(each.any(axis=1))
    change = np.linalg.norm(log.array("u") - log.array("u_nominal"), axis=1)
    change[0] = 0.0
    tolerance = REACHED * min(sc.sheet.size)
    outside = np.flatnonzero(e_c >= tolerance)
    if outside.size == 0:
        reached: float | None = float(t[0])
    elif outside[-1] + 1 < len(t):
        reached = float(t[outside[-1] + 1])
    else:
        reached = None
    every = max(1, int(round(50.0 / sc.control_dt)))
    return {
        "last_sensed": float(t[sensed][-1]) if sensed.any() else None,
        "last_sensed_by_obstacle": [float(t[col][-1]) if col.any() else None
                                    for col in each.T],
        "sensed_until_end": bool(sensed[-1]),
        # The shield changing the nominal input by more than 1 % of its bound.
        "shield_intervals": _intervals(change > 0.01 * sc.filter.alpha, t, 2.0),
        "time_to_target": reached,
        "target_tolerance": tolerance,
        "center_error_every_50s": {f"{t[k]:.0f}": float(e_c[k])
                                   for k in range(0, len(t), every)},
    }


def _distance_to_target(log: RunLog) -> NDArray[np.float64]:
    target = np.asarray(log.scenario.target.position)
    return np.linalg.norm(log.array("center")[:, :2] - target, axis=1)


def longest_stall(log: RunLog, rule: StallRule | None = None) -> float:
    """Longest time (s) the box made no progress towards its target while far from it.

    The rule (:class:`~dbb_gym.control.deadlock.StallRule`) counts progress, not motion: a
    box sliding along an obstacle without getting closer is stalled (V-D's long slide).
    """
    sc = log.scenario
    return (rule or StallRule()).longest(_distance_to_target(log), sc.control_dt,
                                         min(sc.sheet.size))


def _stall_record(log: RunLog) -> dict[str, Any]:
    sc = log.scenario
    stalls = StallRule().measure(_distance_to_target(log), sc.control_dt, min(sc.sheet.size))
    return {
        "longest": stalls.longest,
        "intervals": _intervals(stalls.flags, log.array("time"), 2.0),
        "at_end": stalls.at_end,
        "resolution": log.deadlock is not None,
        "resolving_time": float(np.sum(log.resolving) * sc.control_dt),
    }


def plot_run(log: RunLog, out_dir: Path) -> list[Path]:
    """Figures like the paper's Figs. 4-8: top and side views, clearance, errors."""
    require("matplotlib", "viz", "the figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    from dbb_gym.model.dbb import rotation_2d

    sc = log.scenario
    center, dims, yaw = log.array("center"), log.array("dims"), log.array("yaw")
    grippers = log.array("grippers")
    obstacles = log.array("obstacles")
    t = log.array("time")
    paths = []

    fig, (top, side) = plt.subplots(2, 1, figsize=(10, 8.5), gridspec_kw={"height_ratios": [2, 1]})
    start, goal = np.asarray(sc.start_position), np.asarray(sc.target.position)
    top.plot([start[0], goal[0]], [start[1], goal[1]], "g--", lw=1, label="straight route")
    for k in range(grippers.shape[1]):
        top.plot(grippers[:, k, 0], grippers[:, k, 1], color="tab:orange", lw=0.8,
                 label="gripper paths" if k == 0 else None)
    for snap_t, nodes in log.snapshots:
        k = int(np.argmin(np.abs(t - snap_t)))
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * dims[k, :2] / 2
        poly = corners @ rotation_2d(yaw[k]).T + center[k, :2]
        top.add_patch(Polygon(poly, closed=True, fill=False, ec="tab:blue", lw=0.8))
        top.plot(nodes[:, 0], nodes[:, 1], ".", ms=1.5, color="tab:blue", alpha=0.5)
        side.plot(nodes[:, 0], nodes[:, 2], ".", ms=1.5, color="tab:blue", alpha=0.5)
        side.add_patch(plt.Rectangle((center[k, 0] - dims[k, 0] / 2, center[k, 2] - dims[k, 2] / 2),
                                     dims[k, 0], dims[k, 2], fill=False, ec="tab:blue", lw=0.6))
    for j, obstacle in enumerate(sc.obstacles):
        traj = obstacles[:, j]
        if not obstacle.is_static:
            top.plot(traj[:, 0], traj[:, 1], ":", color="saddlebrown", lw=1)
        for k in ([0, len(t) // 2, len(t) - 1] if not obstacle.is_static else [0]):
            xy, xz = (float(traj[k, 0]), float(traj[k, 1])), (float(traj[k, 0]), float(traj[k, 2]))
            top.add_patch(Circle(xy, obstacle.radius, color="saddlebrown", alpha=0.6))
            top.add_patch(Circle(xy, obstacle.safety_distance, fill=False, ec="saddlebrown",
                                 ls="--", lw=0.8))
            side.add_patch(Circle(xz, obstacle.radius, color="saddlebrown", alpha=0.6))
    k_mid = len(t) // 3
    top.add_patch(Circle((float(center[k_mid, 0]), float(center[k_mid, 1])), sc.sensing_range,
                         fill=False, ec="tab:orange", ls="-.", lw=0.8,
                         label=f"sensing range (t = {t[k_mid]:.0f} s)"))
    top.set_aspect("equal")
    pts = np.concatenate([grippers.reshape(-1, 2), obstacles[..., :2].reshape(-1, 2),
                          center[:, :2]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * float(np.max(hi - lo)) + 0.1
    top.set_xlim(lo[0] - pad, hi[0] + pad)
    top.set_ylim(lo[1] - pad, hi[1] + pad)
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.legend(fontsize=8, loc="upper left")
    mode = "nominal + CBF-QP" if log.shield else "nominal only"
    top.set_title(f"{sc.name}: {mode}, bounding boxes every snapshot")
    side.set_aspect("equal")
    side.set_xlim(lo[0] - pad, hi[0] + pad)
    side.set_ylim(0.0, sc.sheet.gripper_height + 0.1 * pad)
    side.set_xlabel("x (m)")
    side.set_ylabel("z (m)")
    side.set_title("side view")
    fig.tight_layout()
    paths.append(out_dir / "views.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True,
                                        gridspec_kw={"height_ratios": [1, 1.3, 0.8]})
    ax1.plot(t, log.array("sensed_clearance"), color="tab:blue")
    ax1.axhline(0.0, color="k", lw=0.8)
    ax1.set_ylabel("min node-obstacle\nclearance (m)")
    ax1.set_title("minimum distance of the mesh nodes to the nearest sensed obstacle, minus radius")
    from types import SimpleNamespace

    state = SimpleNamespace(center=center, dims=dims, yaw=yaw)
    e_c, e_d, e_theta = errors(state, sc.target)  # type: ignore[arg-type]
    ax2.plot(t, 0.1 * e_c[:, 0], label="0.1 e_cx (m)")
    ax2.plot(t, 0.1 * e_c[:, 1], label="0.1 e_cy (m)")
    ax2.plot(t, e_d[:, 0], label="e_dx (m)")
    ax2.plot(t, e_d[:, 1], label="e_dy (m)")
    ax2.plot(t, e_d[:, 2], ":", label="e_dz (m, not steered)")
    ax2.plot(t, e_theta, label="e_theta (rad)")
    ax2.axhline(0.0, color="k", lw=0.8)
    ax2.set_ylabel("errors")
    ax2.legend(fontsize=8, ncol=3)
    shape = formation(log)
    ax3.plot(t, shape["shape_residual"], color="tab:red", label="shape residual (m)")
    ax3.axhline(FORMATION_TOLERANCE * min(sc.sheet.size), color="tab:red", ls=":", lw=0.8,
                label="tolerance")
    if "diagonals" in shape:
        ax3.plot(t, shape["diagonals"][:, 0] / shape["diagonals"][0, 0] - 1.0, color="tab:gray",
                 lw=0.8, label="diagonals, relative change")
        ax3.plot(t, shape["diagonals"][:, 1] / shape["diagonals"][0, 1] - 1.0, color="tab:gray",
                 lw=0.8, ls="--")
    ax3.set_title(f"grasp polygon's shape (formation gain {log.formation_gain:g} 1/s²)",
                  fontsize=9)
    ax3.set_xlabel("time (s)")
    ax3.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    paths.append(out_dir / "clearance_errors.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def spread(scenario: Scenario, runs: int = 8, offset: float = 1e-6, **kwargs: Any
           ) -> dict[str, list[float]]:
    """``[min, median, max]`` of a run's headline figures over tiny start shifts.

    The closed loop is chaotic: a difference in the last bits (another CPU's rounding,
    BLAS or summation order) grows into a different trajectory. Shifting the start by
    ``offset`` m (1 um: far below anything physical) in ``runs`` directions shows how far
    the figures move for that reason alone. ``kwargs`` go to :func:`run_scenario`.
    """
    runs = check.integer_at_least("runs", runs, 1)
    x, y = scenario.start_position
    records = []
    for k in range(runs):
        angle = 2.0 * np.pi * k / runs
        shifted = scenario.replace(start_position=(x + offset * np.cos(angle),
                                                   y + offset * np.sin(angle)))
        records.append(metrics(run_scenario(shifted, **kwargs)))
    figures = {
        "center": lambda m: m["final_errors"]["center"],
        "dims": lambda m: m["final_errors"]["dims"],
        "yaw": lambda m: m["final_errors"]["yaw"],
        "dz": lambda m: m["final_errors"]["dz"],
        "min_clearance": lambda m: m["min_clearance"],
        "relaxed_or_fallback": lambda m: sum(v for k, v in m["qp_status_counts"].items()
                                             if k != "optimal"),
        "time_to_target": lambda m: m["timeline"]["time_to_target"],
        "longest_stall": lambda m: m["longest_stall"],
        "diagonal_ratio_min": lambda m: m["formation"].get("diagonal_ratio_min"),
    }
    out: dict[str, Any] = {"runs": runs, "offset": offset}
    for key, get in figures.items():
        values = np.array([np.nan if get(m) is None else get(m) for m in records], float)
        out[key] = [float(np.nanmin(values)), float(np.nanmedian(values)),
                    float(np.nanmax(values))] if np.isfinite(values).any() else None
    return out


def reproduce(
    name: str, out_dir: Path, shield: bool = True, progress: bool = True,
    formation_gain: float = FORMATION_GAIN, deadlock: bool | DeadlockConfig | None = None,
    spread_runs: int = 0, online: bool = False,
) -> dict[str, Any]:
    """Run a preset and write ``metrics.json`` and the figures into ``out_dir``.

    ``formation_gain`` and ``deadlock`` as in :func:`run_scenario`; ``spread_runs > 0``
    adds ``metrics.json["spread"]`` (:func:`spread`).
    """
    from dbb_gym.scenarios import preset

    out_dir.mkdir(parents=True, exist_ok=True)
    options: dict[str, Any] = {"shield": shield, "formation_gain": formation_gain,
                               "deadlock": deadlock, "online": online}
    log = run_scenario(preset(name), progress=progress, **options)
    record = metrics(log)
    if spread_runs > 0:
        record["spread"] = spread(preset(name), spread_runs, **options)
    (out_dir / "metrics.json").write_text(json.dumps(record, indent=2))
    record["figures"] = [str(p) for p in plot_run(log, out_dir)]
    return record
