"""The evaluation's figures (needs the ``viz`` extra); :func:`write_figures` draws both.

:func:`plot_summary` draws one row per policy of a summary
(:func:`~dbb_gym.evaluation.summarise`): success with its 95 % interval over all tasks
and over the random tasks, success within the horizon, collision rate, worst clearance
and mean final centre error with its interval, sorted by success. :func:`plot_task_map`
draws the per-(policy, task) rows as a map of outcomes: success shaded by the time to
target, or stall, timeout, collision; the tasks ordered from the ones most policies reach
to the ones few do. :func:`plot_learning_curves` draws training runs' TensorBoard logs.
A policy keeps its colour (its family: ``fast-nominal``, ``ppo-dbb-residual(...)``)
and marker (its shield stack) in every figure.
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym._extras import require
from dbb_gym.evaluation import summarise, wilson_interval
from dbb_gym.training import run_parts

#: Colours of the policy families (tab10); other families take one from their name.
FAMILY_COLOURS = {"random": "#7f7f7f", "nominal": "#1f77b4", "fast-nominal": "#ff7f0e",
                  "decentralised-nominal": "#9467bd", "decentralised-random": "#c7c7c7",
                  "ppo-dbb": "#2ca02c", "ppo-shared": "#d62728", "ppolag": "#8c564b",
                  "ppo-grippers": "#17becf", "sac": "#bcbd22", "rllib": "#e377c2"}
_OTHER_COLOURS = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd")
#: Markers of the shield stacks (name suffix, marker, legend), most specific first.
STACK_MARKERS = (("+deadlock", "s", "shield + deadlock resolver"),
                 ("+online", "^", "shield, online J"), ("+dshield", "D", "per-gripper shield"),
                 ("+shield", "o", "shield"), ("", "x", "no shield"))
#: The task map's outcomes and their colours (a success is shaded by its time instead).
OUTCOME_COLOURS = {"stall": "#f0a030", "timeout": "#d0d0d0", "collision": "#c0392b"}


def policy_family(policy: str) -> str:
    """The part of a policy's name before its shield stack and seed label."""
    return policy.split("+", 1)[0].split(" s", 1)[0]


def policy_colour(policy: str) -> str:
    """The colour of a policy's family (the longest known prefix, else from its name)."""
    family = policy_family(policy)
    if family in FAMILY_COLOURS:
        return FAMILY_COLOURS[family]
    known = [f for f in FAMILY_COLOURS if family.startswith(f + "-") or
             family.startswith(f + "(")]
    if known:
        return FAMILY_COLOURS[max(known, key=len)]
    return _OTHER_COLOURS[zlib.crc32(family.encode()) % len(_OTHER_COLOURS)]


def policy_marker(policy: str) -> str:
    """The marker of a policy's shield stack (``x`` unshielded)."""
    return next(m for suffix, m, _ in STACK_MARKERS if suffix in policy)


def _pyplot() -> Any:
    require("matplotlib", "viz", "the figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_summary(summary: list[dict[str, Any]], path: Path,
                 title: str | None = None) -> Path:
    """Dot-and-whisker panels of a summary, one row per policy, best success on top."""
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    rows = sorted(summary, key=lambda r: (-r["success_rate"], r["error_center"]))
    y = np.arange(len(rows))[::-1]
    horizon = any(r.get("success_at_horizon") is not None for r in rows)
    panels = ["success", *(["within"] if horizon else []), "collision", "clearance",
              "centre"]
    # two rows of panels: the figure stays readable at the docs' width (~800 px)
    columns = math.ceil(len(panels) / 2)
    height = 0.9 + 0.26 * len(rows)
    fig, grid = plt.subplots(2, columns, sharey=True, figsize=(9.5, 2 * height + 0.5),
                             squeeze=False)
    axes = dict(zip(panels, grid.ravel(), strict=False))
    for ax in grid.ravel()[len(panels):]:
        ax.axis("off")

    def whisker(ax: Any, k: int, value: float | None, interval: Any, offset: float = 0.0,
                hollow: bool = False) -> None:
        if value is None:
            return
        colour, marker = policy_colour(rows[k]["policy"]), policy_marker(rows[k]["policy"])
        if interval is not None:
            ax.plot(interval, [y[k] + offset] * 2, color=colour, lw=1.6, alpha=0.7)
        ax.plot([value], [y[k] + offset], marker=marker, ms=6, ls="none", color=colour,
                mfc="white" if hollow else colour, mew=1.4)

    def apart(r: dict[str, Any]) -> bool:  # random tasks besides others: a second marker
        return r.get("success_random") is not None and \
            r.get("success_random_episodes", 0) < r["episodes"]

    for k, r in enumerate(rows):
        random = apart(r)
        whisker(axes["success"], k, r["success_rate"], r["success_ci"],
                0.15 if random else 0.0)
        if random:
            whisker(axes["success"], k, r["success_random"], r["success_random_ci"], -0.15,
                    hollow=True)
        if horizon:
            whisker(axes["within"], k, r.get("success_at_horizon"),
                    r.get("success_at_horizon_ci"))
        whisker(axes["collision"], k, r["collision_rate"],
                wilson_interval(r["collision_rate"] * r["episodes"], r["episodes"]))
        whisker(axes["clearance"], k, r.get("worst_clearance"), None)
        half = r.get("error_center_ci")
        whisker(axes["centre"], k, r["error_center"], None if half is None else
                (max(r["error_center"] - half, 1e-3), r["error_center"] + half))
    titles = {"success": "success\n(● all tasks, ○ random)" if any(map(apart, rows))
              else "success",
              "within": "success within\nthe horizon", "collision": "collision rate",
              "clearance": "worst clearance (m)", "centre": "mean final\ncentre error (m)"}
    for name, ax in axes.items():
        ax.set_title(titles[name], fontsize=10)
        ax.grid(axis="x", color="0.9")
        ax.tick_params(labelsize=9)
        if name in ("success", "within", "collision"):
            ax.set_xlim(-0.04, 1.04)
        if name == "clearance":
            ax.axvline(0.0, color="k", lw=0.8)
        errors = [r["error_center"] for r in rows]
        if name == "centre" and min(errors) > 0:
            ax.set_xscale("log")  # from centimetres at the target to metres away
            ax.set_xlim(min(errors) / 2, 2 * max(
                e + (r.get("error_center_ci") or 0.0) for e, r in zip(errors, rows,
                                                                        strict=True)))
            # ticks at 1, 2, 5 per decade, plainly labelled (minor labels overlap)
            ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_ylim(-0.6, len(rows) - 0.4)
    grid[0, 0].set_yticks(y, [r["policy"] for r in rows], fontsize=9)
    used = {policy_marker(r["policy"]) for r in rows}
    fig.legend(handles=[Line2D([], [], marker=m, ls="none", color="0.3", label=label)
                        for _, m, label in STACK_MARKERS if m in used],
               loc="lower center", ncol=3, fontsize=9, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    lines = math.ceil(len(used) / 3)  # room for the legend
    fig.subplots_adjust(bottom=(0.45 + 0.25 * lines) / (2 * height + 0.5))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """An evaluation's figures in ``out``: ``summary.png`` and the task map ``results.png``."""
    out.mkdir(parents=True, exist_ok=True)
    return [plot_summary(summarise(rows), out / "summary.png"),
            plot_task_map(rows, out / "results.png")]


def task_outcomes(rows: list[dict[str, Any]]) -> dict[tuple[str, str], tuple[str, float]]:
    """``(policy, scenario) -> (outcome, time to target or nan)`` over the rows' episodes.

    Rows of one pair (one per seed of a pooled policy) count together: ``collision`` if
    any episode touched an obstacle, else ``success`` if at least half reached the
    target, else ``stall`` if at least half ended stalled, else ``timeout``.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["policy"], r["scenario"]), []).append(r)
    out = {}
    for key, sel in groups.items():
        episodes = sum(r["episodes"] for r in sel)
        rate = {name: sum(r.get(name, 0.0) * r["episodes"] for r in sel) / episodes
                for name in ("collision_rate", "success_rate", "stall_rate")}
        times = [r["time_to_target"] for r in sel if r.get("time_to_target") is not None]
        outcome = ("collision" if rate["collision_rate"] > 0 else
                   "success" if rate["success_rate"] >= 0.5 else
                   "stall" if rate["stall_rate"] >= 0.5 else "timeout")
        out[key] = (outcome, float(np.mean(times)) if times else math.nan)
    return out


def plot_task_map(rows: list[dict[str, Any]], path: Path, title: str | None = None) -> Path:
    """Policy x task map of the outcomes (:func:`task_outcomes`).

    Policies as in :func:`plot_summary` (most tasks reached on top); tasks from the one
    most policies reach (and fastest) to the one fewest do. A success is green, darker
    the sooner it reached the target.
    """
    plt = _pyplot()
    from matplotlib.colors import ListedColormap, Normalize
    from matplotlib.patches import Patch

    outcomes = task_outcomes(rows)
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    tasks = list(dict.fromkeys(r["scenario"] for r in rows))
    reached = {p: sum(outcomes.get((p, t), ("",))[0] == "success" for t in tasks)
               for p in policies}
    policies.sort(key=lambda p: -reached[p])

    def difficulty(task: str) -> tuple[float, float]:
        cells = [outcomes[(p, task)] for p in policies if (p, task) in outcomes]
        times = [t for o, t in cells if o == "success"]
        return (-sum(o == "success" for o, _ in cells) / max(len(cells), 1),
                float(np.mean(times)) if times else math.inf)

    tasks.sort(key=difficulty)
    finite = [t for o, t in outcomes.values() if o == "success" and np.isfinite(t)]
    norm = Normalize(0.0, max(finite) if finite else 1.0)
    greens = plt.get_cmap("Greens_r")
    image = np.ones((len(policies), len(tasks), 3))
    for i, p in enumerate(policies):
        for j, t in enumerate(tasks):
            if (p, t) not in outcomes:
                continue  # the policy does not act for that task (its team size)
            outcome, seconds = outcomes[(p, t)]
            if outcome == "success":  # 0.1-0.75 of the map: dark (fast) to light green
                shade = 0.1 + 0.65 * norm(seconds) if np.isfinite(seconds) else 0.4
                image[i, j] = greens(shade)[:3]
            else:
                image[i, j] = [int(OUTCOME_COLOURS[outcome][c:c + 2], 16) / 255
                               for c in (1, 3, 5)]
    labels = 0.07 * max(map(len, policies)) + 0.3  # inches of policy names at 9 pt
    width = min(max(7.0, labels + 1.3 + 0.2 * len(tasks)), 11.0)
    fig, ax = plt.subplots(figsize=(width, 1.8 + 0.3 * len(policies)))
    ax.imshow(image, aspect="auto", interpolation="nearest")
    ax.set_yticks(range(len(policies)), policies, fontsize=9)
    step = max(1, math.ceil(len(tasks) / 60))
    ax.set_xticks(range(0, len(tasks), step), tasks[::step], rotation=90, fontsize=8)
    ax.set_xticks(np.arange(-0.5, len(tasks)), minor=True)
    ax.set_yticks(np.arange(-0.5, len(policies)), minor=True)
    ax.grid(which="minor", color="white", lw=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel("task (most often reached first)", fontsize=9)
    shades = ListedColormap(greens(np.linspace(0.1, 0.75, 256)))
    bar = fig.colorbar(plt.cm.ScalarMappable(norm, shades), ax=ax, pad=0.01,
                       fraction=0.15 / width, aspect=max(8, 2 * len(policies)))
    bar.set_label("time to target (s)", fontsize=9)
    bar.ax.tick_params(labelsize=8)
    handles = [Patch(color=greens(0.3), label="success"),
               *(Patch(color=c, label=o) for o, c in OUTCOME_COLOURS.items())]
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=9, frameon=False)
    if title:
        ax.set_title(title, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.4 / (1.8 + 0.3 * len(policies))))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_learning_curves(run_dirs: list[Path], path: Path) -> Path | None:
    """Episode reward, training success rate and safety violations against steps.

    Read from the runs' TensorBoard logs, one line per run (experiment name and seed).
    """
    plt = _pyplot()
    panels = {"rollout/ep_rew_mean": "mean episode reward",
              "rollout/success_rate": "success rate of the training episodes",
              "safety/violations": "safety violations during training (sum of cost)"}
    fig, axes = plt.subplots(1, len(panels), figsize=(15, 4.5))
    found = False
    colours: dict[str, str] = {}  # one colour per recipe, one line style per seed
    styles = ("-", "--", ":", "-.")
    lowest = 0.0
    for run in run_dirs:
        parts = run_parts(Path(run).name)
        recipe, seed = parts if parts else (Path(run).name, "")
        label = f"{recipe} s{seed}" if parts else recipe
        colour = colours.setdefault(recipe, f"C{len(colours) % 10}")
        style = styles[int(seed) % len(styles)] if seed.isdigit() else "-"
        for events in sorted(Path(run).glob("tb/*")):
            logged = tensorboard_scalars(events, panels)
            for ax, tag in zip(axes, panels, strict=True):
                if tag in logged:
                    steps, values = logged[tag]
                    ax.plot(steps, values, label=label, color=colour, ls=style, lw=1.2)
                    lowest = min(lowest, float(values.min()))
                    found = True
    if not found:
        plt.close(fig)
        return None

    for ax, title in zip(axes, panels.values(), strict=True):
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.legend(fontsize=7)
    if lowest < -100.0:  # unshielded runs reach -1e3 and below
        axes[0].set_yscale("symlog", linthresh=10.0)
        axes[0].set_title("mean episode reward (symlog)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def tensorboard_scalars(events: Path, tags: Any) -> dict[str, tuple[NDArray[np.float64],
                                                                    NDArray[np.float64]]]:
    """Steps and values of those of ``tags`` that one TensorBoard log folder holds."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events))
    acc.Reload()
    logged = set(acc.Tags().get("scalars", []))
    return {tag: (np.array([v.step for v in acc.Scalars(tag)], float),
                  np.array([v.value for v in acc.Scalars(tag)], float))
            for tag in tags if tag in logged}
