"""Which yaw estimator should the bounding box use? A measurement (docs/design.md §3 and §11).

One open-loop manoeuvre of the paper's sheet (4 corner grippers) driven through eq. (9)
from a commanded rigid-plus-deformation box whose yaw is known exactly:

1. 0-6 s: translate 1.8 m along x with a bang-bang acceleration profile while
   turning by 0.5 rad; then hold still until 12 s, so the sheet swings;
2. 12-20 s: deform from 2 x 3 m towards 2.4 x 2.4 m (the paper's dynamic target, where
   the horizontal variances cross), then hold until 26 s.

Every estimator sees the same simulation; the error is the estimate minus the commanded
yaw. The slow drift that all three share is the robots' own: eq. (9) integrated open loop
under a zero-order hold does not rotate the grippers exactly as commanded, and the grasp
polygon measures that drift. What tells the estimators apart is the fast part, the swing
and deformation of the mesh leaking into theta and (ten times amplified by the finite
difference of eq. 8) into theta', which feeds the yaw loop: see the RMS yaw-rate error.
Measured (``dbb-gym yaw-study``): grasp 0.01 deg/s, kabsch 0.12, pca 0.11, so ``"grasp"``
is the default.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym._extras import require
from dbb_gym.model.bbox import YAW_METHODS, BoundingBoxTracker
from dbb_gym.model.configurations import paper_configuration
from dbb_gym.model.dbb import gripper_accelerations, rotation_2d
from dbb_gym.sim.sheet import SheetSim


def _profile(t: float) -> NDArray[np.float64]:
    """Commanded u = [G_x'', G_y'', phi'', c_tx''^BB, c_ty''^BB] at time t (s)."""
    u = np.zeros(5)
    if t < 6.0:
        sign = 1.0 if t < 3.0 else -1.0
        u[2] = sign * 0.5 / 9.0  # 0.5 rad in 6 s
        u[3] = sign * 1.8 / 9.0  # along the box's x axis (rotated by R in eq. 9)
    elif 12.0 <= t < 20.0:
        sign = 1.0 if t < 16.0 else -1.0
        u[0] = sign * 0.4 / 16.0  # d_x: +0.4 m in 8 s
        u[1] = sign * -0.6 / 16.0  # d_y: -0.6 m in 8 s
    return u


def yaw_study(duration: float = 26.0, control_dt: float = 0.05) -> dict[str, Any]:
    """Yaw error of every estimator along the manoeuvre (see the module docstring)."""
    sheet, grasp = paper_configuration(1)
    sim = SheetSim(sheet, grasp, num_envs=1, control_dt=control_dt)
    trackers = {m: BoundingBoxTracker(m, nominal_dims=sheet.size) for m in YAW_METHODS}
    for tracker in trackers.values():
        tracker.reset(sim.nodes, sim.gripper_positions)
    c = sim.gripper_positions[0].mean(axis=0)
    c_dot, theta, theta_dot = np.zeros(2), 0.0, 0.0
    times, truth = [], []
    estimates: dict[str, list[float]] = {m: [] for m in YAW_METHODS}
    for k in range(int(round(duration / control_dt))):
        u = _profile(k * control_dt)
        acc = gripper_accelerations(sim.gripper_positions, sim.gripper_velocities, c[None],
                                    c_dot[None], np.array([theta]), np.array([theta_dot]), u[None])
        sim.step(acc)
        c_acc = rotation_2d(theta) @ u[3:5]
        c = c + control_dt * c_dot + 0.5 * control_dt**2 * c_acc
        c_dot = c_dot + control_dt * c_acc
        theta += control_dt * theta_dot + 0.5 * control_dt**2 * u[2]
        theta_dot += control_dt * u[2]
        times.append((k + 1) * control_dt)
        truth.append(theta)
        for m, tracker in trackers.items():
            estimates[m].append(float(tracker.update(sim.nodes, sim.gripper_positions,
                                                     control_dt).yaw[0]))
    truth_arr = np.array(truth)
    summary = {}
    for m, est in estimates.items():
        err = np.array(est) - truth_arr
        rate_err = np.diff(err) / control_dt
        summary[m] = {"max_abs_error_rad": float(np.max(np.abs(err))),
                      "rms_error_rad": float(np.sqrt(np.mean(err**2))),
                      "rms_rate_error_rad_s": float(np.sqrt(np.mean(rate_err**2)))}
    return {"time": times, "truth": truth, "estimates": estimates, "summary": summary}


def format_yaw_study(result: dict[str, Any]) -> str:
    """Markdown table of :func:`yaw_study`'s summary."""
    lines = ["| yaw method | max abs error (deg) | RMS error (deg) | RMS yaw-rate error (deg/s) |",
             "|---|---|---|---|"]
    for m, s in result["summary"].items():
        lines.append(f"| {m} | {np.degrees(s['max_abs_error_rad']):.2f} | "
                     f"{np.degrees(s['rms_error_rad']):.2f} | "
                     f"{np.degrees(s['rms_rate_error_rad_s']):.2f} |")
    return "\n".join(lines)


def plot_yaw_study(result: dict[str, Any], path: str) -> None:
    """Save the yaw error of every estimator over time as a PNG."""
    require("matplotlib", "viz", "the figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    truth = np.array(result["truth"])
    for m, est in result["estimates"].items():
        ax.plot(result["time"], np.degrees(np.array(est) - truth), label=m)
    ax.axvspan(0, 6, color="0.9", label="translate + turn")
    ax.axvspan(12, 20, color="0.8", label="deform to 2.4 x 2.4")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("yaw estimate - commanded (deg)")
    ax.set_title("Yaw estimators on the simulated sheet")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
