"""The shield against constrained RL: what each way of training safely buys.

Every method trains the same learner on the same random tasks for the same budget: PPO
correcting the fast nominal controller (the shipped recipe, ``--recipe residual``), with
the CBF shield (shield-trained), with PPO-Lagrangian instead of it
(:mod:`dbb_gym.lagrangian`, cost limits 0 and 25 collision steps per episode), with both,
and with neither (unconstrained). Each model is then evaluated as it was trained (the
shielded ones with the shield) on held-out random tasks.
``agents/constrained.py`` trains the runs and calls :func:`comparison`,
:func:`to_markdown` and :func:`plot_curves` on them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym._extras import require
from dbb_gym.evaluation import pooled_rate, summarise
from dbb_gym.figures import tensorboard_scalars
from dbb_gym.training import run_parts

#: The methods compared: name -> (experiment name, ``agents/train.py`` arguments besides
#: the budget and seed, evaluated with the shield).
METHODS: dict[str, tuple[str, tuple[str, ...], bool]] = {
    "shield-trained": ("shield", ("--recipe", "residual"), True),
    "PPO-Lagrangian d=0": ("lag0", ("--recipe", "residual", "--no-shield", "--lagrangian",
                                    "--cost-limit", "0"), False),
    "PPO-Lagrangian d=25": ("lag25", ("--recipe", "residual", "--no-shield", "--lagrangian",
                                      "--cost-limit", "25"), False),
    "PPO-Lagrangian d=0 + shield": ("lag0shield", ("--recipe", "residual", "--lagrangian",
                                                   "--cost-limit", "0"), True),
    "unconstrained": ("unconstrained", ("--recipe", "residual", "--no-shield"), False),
}

#: The table's columns: key, heading.
COLUMNS = [("method", "method"), ("seeds", "seeds"),
           ("violation_steps", "training violations, steps (mean [min, max])"),
           ("violating_episodes", "training episodes with a violation"),
           ("success", "held-out success [95 % CI]"),
           ("success_60s", "success within 60 s [95 % CI]"),
           ("safe_success", "success without a collision [95 % CI]"),
           ("collisions", "held-out collision rate"),
           ("error_center", "final centre error (m)"),
           ("interventions", "interventions/step"),
           ("wall_time", "training wall time (s)")]


def method_of(run_dir: Path) -> str | None:
    """The :data:`METHODS` name of a run folder (by its experiment name), or None."""
    parts = run_parts(Path(run_dir).name)
    exp = parts[0].split("_")[0] if parts else None
    return next((name for name, (e, _, _) in METHODS.items() if e == exp), None)


def comparison(runs: dict[str, list[Path]], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One table row per method from its runs' ``summary.json`` and evaluation rows.

    ``runs``: method -> run folders (one per seed); ``rows``: the evaluation's rows, whose
    ``policy`` is the method's name (the seeds' episodes pooled). Success counts an
    episode that reached the target whatever touched on the way; safe success only one
    without a collision.
    """
    by_policy = {r["policy"]: r for r in summarise(rows)}
    table = []
    for method, dirs in runs.items():
        summaries = [json.loads((Path(d) / "summary.json").read_text()) for d in dirs]
        steps = np.array([s["safety_violations"] for s in summaries], float)
        episodes = sum(s.get("episodes", math.nan) for s in summaries)
        violating = sum(s.get("violating_episodes", math.nan) for s in summaries)
        held = by_policy.get(method)
        mine = [r for r in rows if r["policy"] == method]
        safe = pooled_rate(mine, "safe_success_rate") if mine else None
        table.append({
            "method": method, "seeds": len(dirs),
            "violation_steps": [float(steps.mean()), float(steps.min()), float(steps.max())],
            "violating_episodes": [violating, episodes],
            "success": None if held is None else [held["success_rate"], *held["success_ci"]],
            "success_60s": None if held is None or held["success_at_horizon"] is None else
            [held["success_at_horizon"], *held["success_at_horizon_ci"]],
            "safe_success": None if safe is None else [safe[0], *safe[1]],
            "collisions": None if held is None else held["collision_rate"],
            "error_center": None if held is None else
            [held["error_center"], held["error_center_ci"]],
            "interventions": None if held is None else held["interventions_per_step"],
            "wall_time": float(np.mean([s["wall_time_s"] for s in summaries])),
        })
    return table


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "–"
    if key == "violation_steps":
        return f"{value[0]:.0f} [{value[1]:.0f}, {value[2]:.0f}]"
    if key == "violating_episodes":
        return f"{value[0]:.0f} of {value[1]:.0f}"
    if key in ("success", "success_60s", "safe_success"):
        return f"{value[0]:.3f} [{value[1]:.2f}, {value[2]:.2f}]"
    if key == "error_center":
        return f"{value[0]:.3f}" + ("" if value[1] is None else f" ± {value[1]:.3f}")
    if key in ("collisions", "interventions"):
        return f"{value:.3f}"
    if key == "wall_time":
        return f"{value:.0f}"
    return str(value)


def to_markdown(table: list[dict[str, Any]]) -> str:
    """The comparison as a markdown table (:data:`COLUMNS`)."""
    lines = ["| " + " | ".join(h for _, h in COLUMNS) + " |",
             "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_cell(k, row[k]) for k, _ in COLUMNS) + " |" for row in table]
    return "\n".join(lines) + "\n"


#: The learning-curve panels: TensorBoard tag, title.
CURVES = {"rollout/success_rate": "success of the training episodes",
          "safety/episode_cost": "episode cost (collision steps, last 100 episodes)",
          "lagrangian/multiplier": "Lagrange multiplier"}


def run_scalars(run_dir: Path, tags: Any) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Steps and values of each of ``tags`` a run logged, over its TensorBoard folders."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for events in sorted(Path(run_dir).glob("tb/*")):
        for tag, (steps, values) in tensorboard_scalars(events, tags).items():
            old_steps, old_values = out.get(tag, (np.empty(0), np.empty(0)))
            out[tag] = (np.r_[old_steps, steps], np.r_[old_values, values])
    return out


def scalars(run_dir: Path, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps and values of one TensorBoard scalar of a run (empty arrays if absent)."""
    return run_scalars(run_dir, (tag,)).get(tag, (np.empty(0), np.empty(0)))


def plot_curves(runs: dict[str, list[Path]], path: Path) -> Path:
    """Success, episode cost and multiplier against steps, one line per method.

    Each line is the mean over the method's seeds (on the steps all of them logged), its
    band the lowest and highest seed.
    """
    require("matplotlib", "viz", "the figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(15, 4.2))
    for k, dirs in enumerate(runs.values()):
        colour = f"C{k % 10}"
        logged = [run_scalars(d, CURVES) for d in dirs]  # each run's log read once
        for ax, tag in zip(axes, CURVES, strict=True):
            curves = [run[tag] for run in logged if tag in run]
            if not curves:
                continue
            end = min(c[0][-1] for c in curves)
            grid = np.linspace(max(c[0][0] for c in curves), end, 100)
            values = np.array([np.interp(grid, s, v) for s, v in curves])
            ax.plot(grid, values.mean(axis=0), color=colour, lw=1.5)
            ax.fill_between(grid, values.min(axis=0), values.max(axis=0), color=colour,
                            alpha=0.2, lw=0)
    from matplotlib.ticker import FuncFormatter

    for ax, title in zip(axes, CURVES.values(), strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1e3:g}k"))
        ax.grid(alpha=0.3)
    axes[1].set_yscale("symlog", linthresh=1.0)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=f"C{k % 10}", lw=1.5) for k in range(len(runs))]
    fig.legend(handles, [f"{m} ({len(d)} seeds)" for m, d in runs.items()],
               loc="lower center", ncol=min(len(runs), 5), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
