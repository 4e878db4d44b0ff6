"""Section V-A of the paper: observability indices and model accuracy vs experiment size.

:func:`identify` is the ``dbb-gym identify`` job: choose an experiment design of S inputs
by maximising an index over a candidate pool (Algorithm 1), run only those S experiments
in the simulator, fit J by least squares and report the indices and the MSE (eq. 36).

:func:`observability_study` reproduces Figures 2 and 3: every candidate of each
configuration's pool is measured once, then designs are drawn from the pool (their
measurements looked up) for 3 <= S <= 50, each index and 20 restarts.

Two MSEs are reported for every design: ``mse`` is eq. (36) as printed, over the design's
own S measurements (in-sample); ``mse_pool`` applies the same formula to every measured
candidate of the pool, i.e. the model's error on data it was not fitted to.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.model.configurations import CONFIGURATION_NAMES, paper_configuration
from dbb_gym.model.identification import (
    INDEX_NAMES,
    MeasurementProtocol,
    candidate_pool,
    identify_model,
    least_squares,
    maximize_index,
    measure_responses,
    model_mse,
    o1_upper_bound,
    observability_indices,
)


def identify(
    configuration: int = 1,
    samples: int = 7,
    index: str = "O1",
    pool_size: int = 2500,
    validation_size: int = 256,
    seed: int = 0,
    tolerance: float = 1e-3,
    protocol: MeasurementProtocol | None = None,
) -> dict[str, Any]:
    """Identify J for one configuration from an index-maximising design of S inputs.

    Returns the JSON record of ``dbb-gym identify``: ``J`` (4 x 3 list), ``indices``
    (O1..O5 of the design), ``mse`` (eq. 36 on the design), ``samples``,
    ``configuration``, plus ``mse_validation`` (eq. 36 on ``validation_size`` fresh
    random inputs), the design's inputs and the settings used.
    """
    samples = check.integer_at_least("samples", samples, 3)
    protocol = protocol or MeasurementProtocol()
    sheet, grasp = paper_configuration(configuration)
    rng = np.random.default_rng(seed)
    found = identify_model(sheet, grasp, samples, index, rng, pool_size, tolerance=tolerance,
                           protocol=protocol)
    model, inputs, responses, design = found.model, found.inputs, found.responses, found.design
    record: dict[str, Any] = {
        "J": model.to_list(),
        "indices": observability_indices(inputs),
        "mse": model_mse(model, inputs, responses),
        "samples": samples,
        "configuration": configuration,
        "index": index,
        "design_inputs": inputs.tolist(),
        "design_responses": responses.tolist(),
        "index_history": design.history,
        "pool_size": pool_size,
        "seed": seed,
        "protocol": asdict(protocol),
    }
    if validation_size > 0:
        held_out = candidate_pool(validation_size, rng)
        record["mse_validation"] = model_mse(
            model, held_out, measure_responses(sheet, grasp, held_out, protocol))
        record["validation_size"] = validation_size
    return record


def format_identification(record: dict[str, Any]) -> str:
    """Readable summary of an :func:`identify` record."""
    J = np.asarray(record["J"])
    lines = [
        f"configuration {record['configuration']} ({CONFIGURATION_NAMES[record['configuration']]}),"
        f" S = {record['samples']}, design maximising {record['index']}",
        "J (rows d_x'', d_y'', d_z'', theta''; columns G_x'', G_y'', phi''):",
        *("  [" + "  ".join(f"{v:+.4f}" for v in row) + "]" for row in J),
        "indices: " + "  ".join(f"{k} = {v:.4g}" for k, v in record["indices"].items()),
        f"MSE (eq. 36, design) = {record['mse']:.4g}",
    ]
    if "mse_validation" in record:
        lines.append(f"MSE (eq. 36, {record['validation_size']} held-out inputs) = "
                     f"{record['mse_validation']:.4g}")
    return "\n".join(lines)


@dataclass(frozen=True)
class StudySettings:
    """Settings of the Section V-A study (paper values by default).

    ``deformation_max`` G (m/s^2) and ``rotation_max`` Phi (rad/s^2) bound the candidate
    inputs; the paper does not give them. O1 cannot exceed ``G^(8/9) Phi^(1/9)``
    (:func:`~dbb_gym.model.identification.o1_upper_bound`): 0.387 for the default box,
    0.862 for ``PAPER_SCALE_BOX``, whose O1 peak is the paper's 0.81.
    """

    configurations: tuple[int, ...] = (1, 2, 3, 4)
    pool_size: int = 2500
    sizes: tuple[int, ...] = tuple(range(3, 51))
    restarts: int = 20
    fig3_size: int = 7
    seed: int = 0
    tolerance: float = 1e-3
    deformation_max: float = 0.4
    rotation_max: float = 0.3

    def __post_init__(self) -> None:
        check.positive("deformation_max", self.deformation_max)
        check.positive("rotation_max", self.rotation_max)


#: ``(G, Phi)``: the default input box scaled by 2.22, with which O1 peaks at the paper's
#: value (0.81); the peak's position stays at S = 4 (:func:`o1_upper_bound`).
PAPER_SCALE_BOX = (0.89, 0.67)


def _design_errors(
    pool: NDArray[np.float64], responses: NDArray[np.float64], rows: NDArray[np.intp]
) -> tuple[float, float]:
    model = least_squares(pool[rows], responses[rows])
    return model_mse(model, pool[rows], responses[rows]), model_mse(model, pool, responses)


def observability_study(settings: StudySettings, progress: bool = True) -> dict[str, Any]:
    """Data of Figures 2 and 3 for every configuration (see the module docstring)."""
    from tqdm.auto import tqdm

    root = np.random.default_rng(settings.seed)
    seeds = root.integers(0, 2**32, size=len(settings.configurations))
    result: dict[str, Any] = {"settings": asdict(settings), "configurations": {}}
    for number, cfg_seed in zip(settings.configurations, seeds, strict=True):
        rng = np.random.default_rng(int(cfg_seed))
        sheet, grasp = paper_configuration(number)
        pool = candidate_pool(settings.pool_size, rng, settings.deformation_max,
                              settings.rotation_max)
        responses = measure_responses(sheet, grasp, pool, progress=False)
        fig2: dict[str, dict[str, list[float]]] = {}
        bar = tqdm(total=len(INDEX_NAMES) * len(settings.sizes), disable=not progress,
                   desc=f"configuration {number}", unit="S")
        for name in INDEX_NAMES:
            value, mse, mse_pool = [], [], []
            for size in settings.sizes:
                runs = [maximize_index(pool, size, name, rng, settings.tolerance)
                        for _ in range(settings.restarts)]
                errors = np.array([_design_errors(pool, responses, r.rows) for r in runs])
                value.append(float(np.mean([r.value for r in runs])))
                mse.append(float(errors[:, 0].mean()))
                mse_pool.append(float(errors[:, 1].mean()))
                bar.update()
            fig2[name] = {"index": value, "mse": mse, "mse_pool": mse_pool}
        bar.close()
        fig3: dict[str, dict[str, list[float]]] = {}
        s = settings.fig3_size
        for kind in ("O1", "random"):
            rows_list = [
                maximize_index(pool, s, "O1", rng, settings.tolerance).rows if kind == "O1"
                else rng.choice(pool.shape[0], size=s, replace=False)
                for _ in range(settings.restarts)
            ]
            o1 = [observability_indices(pool[r])["O1"] for r in rows_list]
            errors = np.array([_design_errors(pool, responses, r) for r in rows_list])
            fig3[kind] = {"O1": o1, "mse": errors[:, 0].tolist(), "mse_pool": errors[:, 1].tolist()}
        full = least_squares(pool, responses)
        result["configurations"][str(number)] = {
            "name": CONFIGURATION_NAMES[number],
            "figure2": fig2,
            "figure3": fig3,
            "J_full_pool": full.to_list(),
            "mse_full_pool": model_mse(full, pool, responses),
        }
    return result


def plot_study(result: dict[str, Any], out_dir: Path) -> list[Path]:
    """Write ``figure2.png`` and ``figure3.png`` for a study result; returns the paths."""
    require("matplotlib", "viz", "the figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = result["settings"]["sizes"]
    configs = result["configurations"]
    markers = {"O1": "+", "O2": "*", "O3": "o", "O4": "s", "O5": "x"}
    fig, axes = plt.subplots(3, len(configs), figsize=(4.2 * len(configs), 9.5), squeeze=False,
                             sharex=True)
    for col, (number, data) in enumerate(configs.items()):
        for name, series in data["figure2"].items():
            kw = {"marker": markers[name], "markersize": 4, "linewidth": 1, "label": name}
            axes[0, col].plot(sizes, series["index"], **kw)
            axes[1, col].plot(sizes, series["mse"], **kw)
            axes[2, col].plot(sizes, series["mse_pool"], **kw)
        axes[0, col].set_title(f"config. {number}: {data['name']}", fontsize=9)
        axes[0, col].set_yscale("log")
        axes[1, col].set_yscale("log")
        axes[2, col].set_yscale("log")
        axes[2, col].set_xlabel("experiment size S")
    axes[0, 0].set_ylabel("mean index value")
    axes[1, 0].set_ylabel("mean MSE, eq. (36) on the design")
    axes[2, 0].set_ylabel("mean MSE, eq. (36) on the whole pool")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"Figure 2: index maximisation, mean of {result['settings']['restarts']} restarts")
    fig.tight_layout()
    paths = [out_dir / "figure2.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(2, len(configs), figsize=(4.2 * len(configs), 6.5), squeeze=False)
    for col, (number, data) in enumerate(configs.items()):
        for row, key in enumerate(("mse", "mse_pool")):
            ax = axes[row, col]
            twin = ax.twinx()
            for kind, style, width in (("O1", "-", 2.2), ("random", "--", 0.9)):
                series = data["figure3"][kind]
                order = np.argsort(series[key])
                ax.plot(np.asarray(series[key])[order], style, color="tab:blue", lw=width,
                        label=f"MSE, {kind} designs")
                twin.plot(np.asarray(series["O1"])[order], style, color="tab:orange", lw=width,
                          label=f"O1, {kind} designs")
            ax.set_yscale("log")
            ax.set_ylabel("MSE (design)" if key == "mse" else "MSE (whole pool)", color="tab:blue")
            twin.set_ylabel("O1", color="tab:orange")
            ax.set_xlabel("design, sorted by MSE")
            if row == 0:
                ax.set_title(f"config. {number}: {data['name']}", fontsize=9)
        if col == 0:
            axes[0, 0].legend(fontsize=7, loc="upper left")
    s = result["settings"]["fig3_size"]
    fig.suptitle(f"Figure 3: {result['settings']['restarts']} O1-maximised (thick) vs random "
                 f"(thin, dashed) designs, S = {s}")
    fig.tight_layout()
    paths.append(out_dir / "figure3.png")
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def summarize_study(result: dict[str, Any]) -> str:
    """Markdown table of the study's headline numbers (Figure 3 and the O1 peak)."""
    settings = result["settings"]
    sizes = settings["sizes"]
    box = (settings.get("deformation_max", 0.4), settings.get("rotation_max", 0.3))
    lines = [
        f"Input box |G''| <= {box[0]:g} m/s^2, |phi''| <= {box[1]:g} rad/s^2: O1 <= "
        f"{o1_upper_bound(*box):.3f} for every S.", "",
        "| config. | O1 peak (S) | S=7: O1 designs MSE design / pool (mean, std) "
        "| S=7: random designs MSE design / pool (mean, std) |",
        "|---|---|---|---|",
    ]
    for number, data in result["configurations"].items():
        o1 = data["figure2"]["O1"]["index"]
        peak = int(np.argmax(o1))
        cells = []
        for kind in ("O1", "random"):
            f3 = data["figure3"][kind]
            cells.append(
                f"{np.mean(f3['mse']):.2e} ({np.std(f3['mse']):.1e}) / "
                f"{np.mean(f3['mse_pool']):.2e} ({np.std(f3['mse_pool']):.1e})")
        lines.append(f"| {number} | {o1[peak]:.3f} ({sizes[peak]}) | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def write_study(result: dict[str, Any], out_dir: Path) -> list[Path]:
    """Save the study's data (``observability.json``), figures and summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    data_path = out_dir / "observability.json"
    data_path.write_text(json.dumps(result, indent=1))
    summary = out_dir / "summary.md"
    summary.write_text(summarize_study(result) + "\n")
    return [data_path, summary, *plot_study(result, out_dir)]
