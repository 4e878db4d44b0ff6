"""The main job: every baseline on one fixed, seeded set of scenarios; the summary.

    dbb-gym evaluate --out results --jobs 2     # the main job (agents/evaluate.py is the same)
    dbb-gym evaluate --models runs/*/model.zip --marl-models runs/*shared*/model.zip
    dbb-gym evaluate --rllib-models runs/*rllib*/checkpoint   # the rllib extra

The set: the three presets and ``--num-random`` (32) held-out random tasks
(``dbb_gym.evaluation.evaluation_scenarios``). Default policies: random + shield, nominal,
nominal + shield (the paper's method), fast nominal + shield (the fast translation gains),
decentralised nominal + shield, the nominal and the fast controller with the shield and
the deadlock resolver (``+deadlock``, the best scripted baselines), each ``--models`` /
``--marl-models`` / ``--rllib-models`` path with and (unless ``--no-unshielded``) without
the shield (a residual model with the nominal controller it corrects, a VecNormalize model
with its saved statistics), and the models shipped in ``agents/models/`` with the shield,
with and without the resolver (``--no-shipped`` leaves them out; ``--models-dir``: where
they are, by default the repository's ``agents/models``, which a wheel does not hold).
Writes ``results.json``
(one row per policy and scenario), ``results.csv``, ``results.md``, the task map
``results.png`` (each policy's outcome on each task), the per-policy ``summary.json`` /
``summary.md`` (rows of one name, e.g. the seeds of one recipe, pooled) and its figure
``summary.png`` (``dbb_gym.figures``) and, with ``--runs``, ``learning_curves.png`` from
the TensorBoard logs. Prints a progress bar, then the summary and the files written
(``--verbose``: the per-episode table too).
"""

from __future__ import annotations

import importlib.util
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from dbb_gym._arguments import (
    JOBS_HELP,
    existing_dir,
    existing_file,
    float_in,
    int_at_least,
    job_count,
    model_file,
    non_negative_float,
    output_dir,
)
from dbb_gym.evaluation import (
    PolicySpec,
    evaluate,
    evaluation_scenarios,
    summarise,
    summary_columns,
    to_markdown,
    with_horizon,
    write_results,
)
from dbb_gym.figures import plot_learning_curves, write_figures
from dbb_gym.training import parse_args, run_parts

#: The shipped models of a checkout (``agents/models``), else of the working directory.
SHIPPED = next((p for p in (Path(__file__).resolve().parents[1] / "agents" / "models",
                            Path("agents") / "models") if p.is_dir()),
               Path("agents") / "models")


@dataclass
class Args:
    """The main job's options (``--help``)."""

    out: str = field(default="results", metadata={"type": output_dir, "help": "output folder"})
    num_random: int = field(default=32, metadata={
        "type": int_at_least(0),
        "help": "held-out random tasks besides the presets (dbb_gym.evaluation.HELD_OUT_KEY)"})
    episodes: int = field(default=1, metadata={
        "type": int_at_least(1), "help": "episodes per policy and scenario"})
    seed: int = field(default=0, metadata={"help": "episode seed"})
    scenario_seed: int = field(default=1234, metadata={
        "help": "seed of the random tasks (1234: the held-out set; another: a validation set)"})
    presets: bool = field(default=True, metadata={"help": "include the three presets"})
    pool_seeds: bool = field(default=True, metadata={
        "help": "pool the models of one recipe in the summary (else one row per seed)"})
    max_seconds: float = field(default=0.0, metadata={
        "type": non_negative_float, "help": "cap episodes (s); 0: none"})
    horizon: float = field(default=60.0, metadata={
        "type": non_negative_float,
        "help": "also report success within this many seconds (the training episodes' "
                "60 s; with --from-results, derived for one-episode rows); 0: no"})
    models: list[str] = field(default_factory=list, metadata={
        "type": model_file, "help": "SB3 models (Gymnasium env)"})
    marl_models: list[str] = field(default_factory=list, metadata={
        "type": model_file,
        "help": "shared-parameter models (PettingZoo; SB3 .zip or BenchMARL actor.pt2)"})
    rllib_models: list[str] = field(default_factory=list, metadata={
        "type": existing_dir,
        "help": "RLlib checkpoint folders of agents/train_rllib.py (needs the rllib extra)"})
    runs: list[str] = field(default_factory=list, metadata={
        "type": existing_dir, "help": "run dirs for curves"})
    resolver: bool = field(default=False, metadata={
        "help": "also each --models / --marl-models path with the shield and the deadlock "
                "resolver (+deadlock)"})
    shipped: bool = field(default=True, metadata={"help": "include the shipped models"})
    models_dir: str = field(default="", metadata={
        "type": existing_dir,
        "help": "the shipped models' folder (default: the repository's agents/models)"})
    unshielded: bool = field(default=True, metadata={
        "help": "also evaluate each --models / --marl-models path without the shield"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    verbose: bool = field(default=False, metadata={
        "help": "also print the per-episode table (it is in results.md either way)"})
    jobs: int = field(default=1, metadata={"type": job_count, "help": JOBS_HELP})
    beyond: bool = field(default=False, metadata={
        "help": "also the options beyond the paper: the per-gripper shield (+dshield) and "
                "the online J (+online) for the nominal controllers and shipped models"})
    team_sizes: list[int] = field(default_factory=list, metadata={
        "choices": [3, 4, 5],
        "help": "the random tasks once per team size (e.g. 3 4 5), each in its layout "
                "(dbb_gym.engine.generator.TEAM_GRASPS); the summary gives success per size; "
                "trained models act for their own team only; default: the four corners"})
    difficulty: float = field(default=0.5, metadata={
        "type": float_in(0.0,
        1.0), "help": "the random tasks' difficulty in [0, 1] (RandomScenarioGenerator.difficulty; "
                "0.5: the held-out set)"})
    held_targets: bool = field(default=False, metadata={
        "help": "the random tasks' targets the grasp can hold (RandomScenarioGenerator."
                "held_targets); the same tasks otherwise"})
    policies: list[str] = field(default_factory=list, metadata={
        "help": "run only the policies of these names (as the table names them, e.g. "
                "nominal+shield); default: all"})
    from_results: str = field(default="", metadata={
        "type": existing_file,
        "help": "write the tables and figures of an earlier run's results.json instead of "
                "running episodes"})


def main(argv: list[str] | None = None, prog: str | None = None) -> list[dict]:
    """Run the main job with ``argv`` (``--help`` lists the options); its rows."""
    args = parse_args(Args, argv, __doc__ or "", prog=prog)
    if importlib.util.find_spec("torch") is not None:  # the models (train extra)
        import torch

        torch.set_num_threads(1)
    specs = [PolicySpec("random", shield=True), PolicySpec("nominal"),
             PolicySpec("nominal", shield=True), PolicySpec("fast-nominal", shield=True),
             PolicySpec("decentralised-nominal", shield=True),
             # the best scripted baselines: the controllers with the deadlock resolver
             PolicySpec("nominal", shield=True, deadlock=True),
             PolicySpec("fast-nominal", shield=True, deadlock=True)]
    models = list(args.models)
    marl_models = list(args.marl_models)
    shields = (False, True) if args.unshielded else (True,)
    def spec(kind: str, shield: bool, path: str, deadlock: bool = False) -> PolicySpec:
        if args.pool_seeds:
            return PolicySpec(kind, shield, path, deadlock=deadlock)
        run = run_parts(Path(path).parent.name)
        seed = f"s{run[1]}" if run else Path(path).parent.name
        return PolicySpec(kind, shield, path, deadlock=deadlock,
                          label=f"{PolicySpec(kind, False, path).name} {seed}")

    for kind, paths in (("model", models), ("marl-model", marl_models)):
        for path in paths:
            specs += [spec(kind, shield, path) for shield in shields]
            if args.resolver:
                specs.append(spec(kind, True, path, deadlock=True))
    for path in args.rllib_models:
        multi = PolicySpec("rllib", False, path).training_args().get("multi_agent", False)
        specs += [spec("rllib-marl" if multi else "rllib", shield, path) for shield in shields]
    shipped_dir = Path(args.models_dir) if args.models_dir else SHIPPED
    shipped = sorted(shipped_dir.glob("*/model.zip")) if args.shipped else []
    if args.shipped and not shipped and not args.from_results:
        print(f"no shipped models in {shipped_dir} (they come with the repository's "
              "agents/models; --models-dir): the baselines only", file=sys.stderr)
    for model in shipped:  # shielded only: keeps the main job to minutes
        kind = "marl-model" if "parallel" in model.parent.name else "model"
        specs += [PolicySpec(kind, True, str(model)),
                  PolicySpec(kind, True, str(model), deadlock=True)]
    if args.beyond:
        specs += [PolicySpec("decentralised-nominal", True, shield_mode="decentralised"),
                  PolicySpec("nominal", True, model="online"),
                  PolicySpec("fast-nominal", True, model="online")]
        for model in shipped:
            if "parallel" in model.parent.name:
                specs.append(PolicySpec("marl-model", True, str(model),
                                        shield_mode="decentralised"))
            else:
                specs.append(PolicySpec("model", True, str(model), model="online"))
    if args.policies:
        names = [s.name for s in specs]
        unknown = sorted(set(args.policies) - set(names))
        if unknown:
            raise SystemExit(f"--policies: unknown {unknown}; this run's policies are "
                             f"{names}")
        specs = [s for s in specs if s.name in args.policies]
    if args.from_results:
        rows = json.loads(Path(args.from_results).read_text())
        if args.horizon:
            rows = with_horizon(rows, args.horizon)
    else:
        scenarios = evaluation_scenarios(args.num_random, args.scenario_seed,
                                         difficulty=args.difficulty, presets=args.presets,
                                         team_sizes=tuple(args.team_sizes) or None,
                                         held_targets=args.held_targets)
        rows = evaluate(specs, scenarios, args.episodes, args.seed, args.max_seconds or None,
                        progress=args.progress, jobs=args.jobs, horizon=args.horizon or None)
    if args.verbose:
        print(to_markdown(rows))
        print()
    summary = summarise(rows)
    print(to_markdown(summary, summary_columns(summary)))
    out = Path(args.out)
    for written in [*write_results(rows, out), *write_figures(rows, out)]:
        print(f"wrote {written}")
    if args.runs:
        curves = plot_learning_curves([Path(r) for r in args.runs], out / "learning_curves.png")
        if curves is not None:
            print(f"wrote {curves}")
    return rows


if __name__ == "__main__":
    main()
