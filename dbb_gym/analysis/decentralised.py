"""``dbb-gym decentralised``: the per-gripper shield against the centralised one.

Held-out random tasks (:func:`~dbb_gym.evaluation.evaluation_scenarios`) with 3, 4 and 5
grippers (the random tasks' teams, :data:`~dbb_gym.engine.generator.TEAM_GRASPS`), each
run by a random policy and by the decentralised nominal controller (and, with
``--models``, shared-parameter models) through the PettingZoo env, shielded by one CBF-QP
for the box (``+shield``) or by one QP per gripper (``+dshield``,
:class:`~dbb_gym.safety.DecentralisedCBFSafetyFilter`, shares following the CBF-QP every
gripper solves from the broadcast proposals, its own detections); the nominal controller
also under fixed shares (``+dshield(fixed)``, nothing broadcast but the state) and with
the detections broadcast too (``+dshield(shared)``). The table: collisions (episodes and
steps), worst clearance, interventions per step, successes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dbb_gym.analysis import write_table_study
from dbb_gym.engine.generator import TEAM_GRASPS
from dbb_gym.engine.shield import SHIELD_MODES
from dbb_gym.evaluation import PolicySpec, evaluate, evaluation_scenarios

#: Grasp layouts compared: the random tasks' teams of 3, 4 and 5
#: (:data:`~dbb_gym.engine.generator.TEAM_GRASPS`; the paper's three hangs the sheet
#: beyond the shield's d_z^max, so the shield refuses it).
GRASPS = {grasp: n for n, grasp in TEAM_GRASPS.items()}


def decentralised_study(num_random: int = 16, scenario_seed: int = 1234,
                        models: tuple[str, ...] = (), jobs: int = 1,
                        progress: bool = True) -> dict[str, Any]:
    """Run the study; returns ``{"table": [...], "rows": [...], ...}``."""
    table, all_rows = [], []
    for n in GRASPS.values():
        scenarios = evaluation_scenarios(num_random, scenario_seed, presets=False,
                                         team_sizes=(n,))
        kinds: list[tuple[str, str | None]] = [("decentralised-random", None),
                                               ("decentralised-nominal", None)]
        if n == 4:  # the shipped / given models act for four grippers
            kinds += [("marl-model", path) for path in models]
        specs = [PolicySpec(kind, True, path, shield_mode=mode)
                 for kind, path in kinds for mode in SHIELD_MODES]
        specs[4:4] = [PolicySpec("decentralised-nominal", True, shield_mode="decentralised",
                                 shares=shares, sensing=sensing)
                      for shares, sensing in (("fixed", "own"), ("agreed", "shared"))]
        rows = evaluate(specs, scenarios, progress=progress, jobs=jobs)
        for spec in specs:
            mine = [r for r in rows if r["policy"] == spec.name]
            table.append({
                "grippers": n, "policy": spec.name,
                "shield": spec.shield_mode + _variant(spec),
                "tasks": len(mine),
                "collided_episodes": int(round(sum(r["collision_rate"] for r in mine))),
                "worst_clearance": min(r["worst_clearance"] for r in mine
                                       if r["worst_clearance"] is not None),
                "interventions_per_step": sum(r["interventions_per_step"] for r in mine)
                / max(len(mine), 1),
                "successes": int(round(sum(r["success_rate"] for r in mine))),
                "relaxed_steps": sum(r["qp_status_counts"].get("relaxed", 0) for r in mine),
            })
        all_rows += rows
    return {"tasks": num_random, "scenario_seed": scenario_seed, "table": table,
            "rows": all_rows}


def _variant(spec: PolicySpec) -> str:
    """The decentralised shield's options in the table: `` (fixed)``, `` (shared)``."""
    if spec.shield_mode != "decentralised":
        return ""
    return (" (fixed)" if spec.shares == "fixed" else "") + (
        " (shared)" if spec.sensing == "shared" else "")


def to_markdown(study: dict[str, Any]) -> str:
    """The study's table as markdown."""
    lines = [f"Held-out random tasks: {study['tasks']} (scenario seed {study['scenario_seed']})"
             ", each with 3, 4 and 5 grippers.", "",
             "| grippers | policy | shield | collided episodes | worst clearance (m) "
             "| interventions/step | relaxed steps | successes |",
             "|---|---|---|---|---|---|---|---|"]
    for row in study["table"]:
        n = row["tasks"]
        lines.append(f"| {row['grippers']} | {row['policy']} | {row['shield']} | "
                     f"{row['collided_episodes']}/{n} | {row['worst_clearance']:+.3f} | "
                     f"{row['interventions_per_step']:.3f} | {row['relaxed_steps']} | "
                     f"{row['successes']}/{n} |")
    return "\n".join(lines) + "\n"


def write_study(study: dict[str, Any], out: Path) -> list[Path]:
    """Write ``decentralised.json``, ``decentralised.md`` and the figures into ``out``.

    ``summary.png`` and the task map ``results.png`` (:mod:`dbb_gym.figures`) name each
    policy with its team size.
    """
    from dbb_gym.figures import write_figures

    paths = write_table_study(study, out, "decentralised", to_markdown(study))
    rows = [{**r, "policy": f"{r['policy']}, {r['grippers']} grippers"}
            for r in study["rows"]]
    return [*paths, *write_figures(rows, out)]
