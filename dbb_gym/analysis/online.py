"""``dbb-gym online-id``: online identification of J against the offline O1 model.

Each task runs the paper's method (:func:`~dbb_gym.analysis.reproduce.run_scenario`) twice
from the same offline model — J identified once (O1, S = 7) for the *base* sheet and
corner grasp — with J fixed, and with J re-estimated every step by recursive least
squares (:class:`~dbb_gym.model.online.RecursiveLeastSquares`). The tasks are the three
presets and random tasks whose material (stiffness 15-200 N/m, nodal mass +-30 %) and
grasp (each corner node moved up to two nodes along the edges) the offline model was not
identified for. Reported per task and model: the RMS error of the predicted box
accelerations over the run's second half, collisions, the worst clearance and the final
errors.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym.analysis import write_table_study
from dbb_gym.analysis.reproduce import metrics, run_scenario
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.model.identification import identify_model
from dbb_gym.scenarios import PRESET_NAMES, preset


def online_study(num_random: int = 8, seed: int = 0, presets: bool = True,
                 progress: bool = True) -> dict[str, Any]:
    """Run the study; returns ``{"rows": [...], ...}`` (one row per task and model)."""
    from tqdm.auto import tqdm

    rng = np.random.default_rng(seed)
    generator = RandomScenarioGenerator(random_material=True, random_grasp=True)
    tasks = [(name, preset(name)) for name in PRESET_NAMES] if presets else []
    tasks += [(f"random-{k}", generator(rng)) for k in range(num_random)]
    base = preset(generator.base)
    offline = {}
    rows = []
    for name, scenario in tqdm(tasks, desc="online-id", disable=not progress):
        # The preset's own offline model; for random tasks the base sheet's.
        key = scenario.name if name in PRESET_NAMES else base.name
        if key not in offline:
            source = scenario if name in PRESET_NAMES else base
            offline[key] = identify_model(source.sheet, source.grasp_layout(), 7,
                                          rng=np.random.default_rng(source.seed)).model
        for online in (False, True):
            m = metrics(run_scenario(scenario, model=offline[key], online=online))
            rows.append(_row(name, scenario, online, m))
    # The offline model's prediction error, on the online run's own measurements (the
    # offline run does not record them): both models judged on the same data.
    for off, on in zip(rows[0::2], rows[1::2], strict=True):
        off["rms_error"] = on.pop("rms_error_offline_model")
    return {"seed": seed, "rows": rows}


def _row(name: str, scenario: Any, online: bool, m: dict[str, Any]) -> dict[str, Any]:
    row = {"task": name, "model": "online" if online else "offline",
           "stiffness": scenario.sheet.stiffness, "grasp": scenario.grasp,
           "collided": m["collided"], "min_clearance": m["min_clearance"],
           "final_errors": m["final_errors"],
           "relaxed": sum(v for k, v in m["qp_status_counts"].items() if k != "optimal")}
    if online:
        row["rms_error"] = m["online"]["rms_error_online_second_half"]
        row["rms_error_offline_model"] = m["online"]["rms_error_offline_second_half"]
        row["J_final"] = m["online"]["J_final"]
    return row


def to_markdown(study: dict[str, Any]) -> str:
    """Per task: RMS prediction error of d_x'', d_y'' and the run's outcome, both models."""
    lines = ["| task | stiffness (N/m) | model | RMS error d_x'', d_y'' (m/s²) | collided "
             "| min clearance (m) | e_c (m) | e_d (m) | relaxed QPs |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in study["rows"]:
        err = row["rms_error"]
        e = row["final_errors"]
        clearance = row["min_clearance"]
        lines.append(f"| {row['task']} | {row['stiffness']:g} | {row['model']} | "
                     f"{err[0]:.4f}, {err[1]:.4f} | {'yes' if row['collided'] else 'no'} | "
                     f"{'—' if clearance is None else f'{clearance:+.3f}'} | "
                     f"{e['center']:.3f} | {e['dims']:.3f} | {row['relaxed']} |")
    return "\n".join(lines) + "\n"


def write_study(study: dict[str, Any], out: Path) -> list[Path]:
    """Write ``online.json`` and ``online.md`` into ``out``."""
    return write_table_study(study, out, "online", to_markdown(study))
