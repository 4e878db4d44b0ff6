"""The shield against constrained RL: train every method over seeds, evaluate, tabulate.

    python agents/constrained.py --total-timesteps 200000 --jobs 2 --out docs/constrained

Trains each method of ``dbb_gym.analysis.constrained.METHODS`` (shield-trained,
PPO-Lagrangian with cost limits 0 and 25, PPO-Lagrangian + shield, unconstrained; all PPO
correcting the fast nominal controller) for each ``--seeds`` with ``agents/train.py``
into ``--runs`` (a finished run of the same method, seed and budget there is reused),
evaluates each model as it was trained on ``--num-random`` held-out random tasks, and
writes into ``--out`` (``--from-study`` an earlier run's JSON: its table and figure
again, nothing trained or run): ``constrained.md`` (the table), ``constrained.json`` (table,
evaluation rows, the runs and the command) and ``curves.png`` (success, episode cost and
multiplier against steps; the same scalars are in each run's TensorBoard log).
"""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import torch

from dbb_gym._arguments import int_at_least, job_count, output_dir
from dbb_gym.analysis import write_table_study
from dbb_gym.analysis.constrained import METHODS, comparison, plot_curves, to_markdown
from dbb_gym.evaluation import PolicySpec, evaluate, evaluation_scenarios
from dbb_gym.training import command_line, parse_args

TRAIN = Path(__file__).parent / "train.py"


@dataclass
class Args:
    total_timesteps: int = field(default=200_000, metadata={
        "type": int_at_least(1), "help": "steps per run"})
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2],
                             metadata={"help": "training seeds"})
    methods: list[str] = field(default_factory=list, metadata={
        "help": "methods to run (METHODS' names); default: all"})
    num_random: int = field(default=32, metadata={
        "type": int_at_least(1), "help": "held-out random tasks"})
    horizon: float = field(default=60.0, metadata={"help": "also success within (s)"})
    runs: str = field(default="runs/constrained", metadata={
        "type": output_dir, "help": "training runs folder"})
    out: str = field(default="out/constrained", metadata={
        "type": output_dir, "help": "output folder"})
    jobs: int = field(default=1, metadata={
        "type": job_count, "help": "training runs / evaluation processes"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    from_study: str = field(default="", metadata={
        "help": "write the table and figure of an earlier run's constrained.json (its runs "
                "and evaluation rows) instead of training and evaluating"})


def finished_run(runs: Path, exp: str, seed: int, steps: int) -> Path | None:
    """A run of ``exp`` and ``seed`` with ``steps`` in ``runs`` that wrote its summary."""
    for run in sorted(runs.glob(f"*__{exp}_*__{seed}__*")):
        summary = run / "summary.json"
        if summary.exists() and (run / "model.zip").exists() and \
                json.loads(summary.read_text())["args"]["total_timesteps"] == steps:
            return run
    return None


def train(args: Args, exp: str, extra: tuple[str, ...], seed: int) -> Path:
    """The run of one method and seed: an earlier finished one, or a new one."""
    runs = Path(args.runs)
    run = finished_run(runs, exp, seed, args.total_timesteps)
    if run is None:
        out = subprocess.run(
            [sys.executable, str(TRAIN), *extra, "--total-timesteps", str(args.total_timesteps),
             "--seed", str(seed), "--exp-name", exp, "--out", str(runs), "--no-progress"],
            capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"training {exp} seed {seed} failed:\n{out.stderr[-3000:]}")
        run = finished_run(runs, exp, seed, args.total_timesteps)
        assert run is not None, f"{exp} seed {seed}: the run wrote no summary"
    print(f"{exp} seed {seed}: {run}", flush=True)
    return run


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(Args, argv, __doc__ or "")
    torch.set_num_threads(1)
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; the methods are {list(METHODS)}")
    methods = {m: METHODS[m] for m in (args.methods or METHODS)}
    if args.from_study:
        earlier = json.loads(Path(args.from_study).read_text())
        runs = {m: [Path(d) for d in dirs] for m, dirs in earlier["runs"].items()}
        meta = {k: earlier[k] for k in ("command", "total_timesteps", "seeds")}
        return write(Path(args.out), runs, earlier["rows"], meta)
    jobs = [(m, seed) for m in methods for seed in args.seeds]
    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:  # each run its own process
        done = list(pool.map(lambda job: train(args, methods[job[0]][0], methods[job[0]][1],
                                                job[1]), jobs))
    runs: dict[str, list[Path]] = {m: [] for m in methods}
    for (method, _), run in zip(jobs, done, strict=True):
        runs[method].append(run)
    specs = [PolicySpec("model", methods[m][2], str(run / "model.zip"), label=m)
             for m, dirs in runs.items() for run in dirs]
    rows = evaluate(specs, evaluation_scenarios(args.num_random, presets=False),
                    horizon=args.horizon, jobs=args.jobs, progress=args.progress)
    method = {spec.name: spec.label for spec in specs}  # the shielded ones say +shield
    for row in rows:
        row["policy"] = method[row["policy"]]
    meta = {"command": command_line("agents/constrained.py", argv),
            "total_timesteps": args.total_timesteps, "seeds": args.seeds}
    return write(Path(args.out), runs, rows, meta)


def write(out: Path, runs: dict[str, list[Path]], rows: list[dict], meta: dict) -> list[dict]:
    """The table, the study's JSON (``meta``, runs, table, rows) and the curves into ``out``."""
    table = comparison(runs, rows)
    markdown = to_markdown(table)
    study = {**meta, "runs": {m: [str(d) for d in dirs] for m, dirs in runs.items()},
             "table": table, "rows": rows}
    paths = write_table_study(study, out, "constrained", markdown)
    paths.append(plot_curves(runs, out / "curves.png"))
    print(markdown)
    for path in paths:
        print(f"wrote {path}")
    return table


if __name__ == "__main__":
    main()
