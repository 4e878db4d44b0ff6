"""``dbb-gym deadlocks``: the deadlock resolution measured on held-out random tasks.

Each controller (the paper's gains and the fast translation gains, both shielded) runs
once on every task with and without :class:`~dbb_gym.control.deadlock.DeadlockResolver`;
the table counts, per row, the tasks that end stalled (no progress while far from the
target, :class:`~dbb_gym.control.deadlock.StallRule`), stalls longer than a minute,
successes and collisions. The tasks are :func:`~dbb_gym.evaluation.evaluation_scenarios`'
random ones (the evaluation's held-out set by default).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dbb_gym.analysis import write_table_study
from dbb_gym.evaluation import PolicySpec, evaluate, evaluation_scenarios

#: The controllers compared (``PolicySpec.kind``).
CONTROLLERS = ("nominal", "fast-nominal")
#: A stall this long (s) counts as a long stall in the table.
LONG_STALL = 60.0


def deadlock_study(num_random: int = 32, scenario_seed: int = 1234, jobs: int = 1,
                   progress: bool = True) -> dict[str, Any]:
    """Run the study; returns ``{"rows": [...], "table": [...], "tasks": n, ...}``."""
    scenarios = evaluation_scenarios(num_random, scenario_seed, presets=False)
    specs = [PolicySpec(kind, shield=True, deadlock=deadlock)
             for kind in CONTROLLERS for deadlock in (False, True)]
    rows = evaluate(specs, scenarios, progress=progress, jobs=jobs)
    table = []
    for spec in specs:
        mine = [r for r in rows if r["policy"] == spec.name]
        table.append({
            "policy": spec.name, "deadlock_resolution": spec.deadlock, "tasks": len(mine),
            "stalled_at_end": int(round(sum(r["stall_rate"] for r in mine))),
            "long_stalls": sum(r["longest_stall"] >= LONG_STALL for r in mine),
            "successes": int(round(sum(r["success_rate"] for r in mine))),
            "collisions": int(round(sum(r["collision_rate"] for r in mine))),
            "mean_error_center": sum(r["error_center"] for r in mine) / max(len(mine), 1),
            "stalled_tasks": [r["scenario"] for r in mine if r["stall_rate"] > 0],
            "failed_tasks": [r["scenario"] for r in mine if r["success_rate"] < 1],
        })
    return {"tasks": len(scenarios), "scenario_seed": scenario_seed, "table": table,
            "rows": rows}


def to_markdown(study: dict[str, Any]) -> str:
    """The study's table as markdown."""
    lines = [f"Held-out random tasks: {study['tasks']} (scenario seed "
             f"{study['scenario_seed']}).", "",
             "| policy | stalled at the end | stalls > 60 s | successes | collisions "
             "| mean e_c (m) |", "|---|---|---|---|---|---|"]
    for row in study["table"]:
        n = row["tasks"]
        lines.append(f"| {row['policy']} | {row['stalled_at_end']}/{n} | "
                     f"{row['long_stalls']}/{n} | {row['successes']}/{n} | "
                     f"{row['collisions']}/{n} | {row['mean_error_center']:.2f} |")
    return "\n".join(lines) + "\n"


def write_study(study: dict[str, Any], out: Path) -> list[Path]:
    """Write ``deadlocks.json`` and ``deadlocks.md`` into ``out``."""
    return write_table_study(study, out, "deadlocks", to_markdown(study))
