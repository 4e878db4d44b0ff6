"""The ``dbb-gym`` command line.

Subcommands:

``identify``       identify the DBB model of one Section V-A configuration (JSON + summary)
``observability``  reproduce Figures 2 and 3 of Section V-A (PNG + data)
``reproduce``      the paper's method on a Section V scenario (metrics.json + figures)
``deadlocks``      the deadlock resolution on held-out random tasks (table)
``decentralised``  the per-gripper shield against the centralised one (table)
``online-id``      online identification of J against the offline model (table)
``yaw-study``      compare the bounding-box yaw estimators on the simulated sheet
``gif``            a GIF of one episode of the paper's method through ``gym.make``
``falsify``        search trap tasks for a leak of the shield (report + violating cases)
``bench``          speed of the hot paths (medians)
``warmup``         compile the kernels into numba's cache (``make setup`` runs it)
``evaluate``       the main job (:mod:`dbb_gym.main_job`; ``agents/evaluate.py`` too)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from dbb_gym._arguments import (
    JOBS_HELP,
    HelpFormatter,
    description,
    existing_dir,
    existing_file,
    int_at_least,
    job_count,
    model_file,
    non_negative_float,
    output_dir,
    output_file,
    positive_float,
    scenario_name,
)
from dbb_gym._extras import require
from dbb_gym.engine.config import FORMATION_GAIN

# ---------------------------------------------------------------- argument types
# Each raises argparse.ArgumentTypeError, which argparse turns into a usage error (exit 2).


def _held_out_tasks(p: argparse.ArgumentParser, default: int, help_text: str) -> None:
    """``--num-random`` and ``--scenario-seed`` of a study on the held-out random tasks."""
    p.add_argument("--num-random", type=int_at_least(1), default=default, help=help_text)
    p.add_argument("--scenario-seed", type=int, default=1234,
                   help="seed of the tasks (1234: the evaluation's held-out set)")


def _identify(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.observability import format_identification, identify

    record = identify(
        configuration=args.configuration, samples=args.samples, index=args.index,
        pool_size=args.pool, validation_size=args.validation, seed=args.seed,
        tolerance=args.tolerance,
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(record, indent=2))
    print(format_identification(record))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _report(table: str, paths: list[Path]) -> int:
    """Print a study's table and the files it wrote; the command's exit code."""
    print(table)
    for path in paths:
        print(f"wrote {path}")
    return 0


def _deadlocks(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.deadlocks import deadlock_study, to_markdown, write_study

    study = deadlock_study(args.num_random, args.scenario_seed, args.jobs,
                           progress=not args.quiet)
    return _report(to_markdown(study), write_study(study, Path(args.out)))


def _decentralised(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.decentralised import decentralised_study, to_markdown, write_study

    if args.from_results:
        study = json.loads(Path(args.from_results).read_text())
    else:
        study = decentralised_study(args.num_random, args.scenario_seed, tuple(args.models),
                                    args.jobs, progress=not args.quiet)
    return _report(to_markdown(study), write_study(study, Path(args.out)))


def _online_id(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.online import online_study, to_markdown, write_study

    study = online_study(args.num_random, args.seed, presets=not args.no_presets,
                         progress=not args.quiet)
    return _report(to_markdown(study), write_study(study, Path(args.out)))


def _observability(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.observability import (
        StudySettings,
        observability_study,
        summarize_study,
        write_study,
    )

    settings = StudySettings(
        configurations=tuple(args.configurations), pool_size=args.pool,
        sizes=tuple(range(3, args.max_size + 1)), restarts=args.restarts, seed=args.seed,
        deformation_max=args.deformation_max, rotation_max=args.rotation_max,
    )
    result = observability_study(settings, progress=not args.quiet)
    return _report(summarize_study(result), write_study(result, Path(args.out)))


def _reproduce(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.reproduce import reproduce

    if (args.resolve_deadlocks or args.online) and args.no_shield:
        raise ValueError("--resolve-deadlocks and --online need the shield (drop --no-shield)")
    record = reproduce(args.scenario, Path(args.out), shield=not args.no_shield,
                       progress=not args.quiet, formation_gain=args.formation_gain,
                       deadlock=args.resolve_deadlocks, spread_runs=args.spread,
                       online=args.online)
    errors = record["final_errors"]
    print(f"{args.scenario} ({'nominal only' if args.no_shield else 'nominal + CBF-QP'}): "
          f"min clearance {record['min_clearance']:+.3f} m, collided {record['collided']}, "
          f"diverged {record['diverged']}")
    print(f"final errors: centre {errors['center']:.3f} m, dims {errors['dims']:.3f} m, "
          f"yaw {errors['yaw']:.4f} rad, dz {errors['dz']:.3f} m (not steered)")
    if record["qp_time_median"] is not None:
        print(f"QP time median {1e3 * record['qp_time_median']:.3f} ms, p99 "
              f"{1e3 * record['qp_time_p99']:.3f} ms; statuses {record['qp_status_counts']}")
    shape, stall = record["formation"], record["stall"]
    print(f"formation: shape residual max {shape['shape_residual_max']:.3f} m (tolerance "
          f"{shape['tolerance']:.3f} m, kept {shape['kept']}); longest stall "
          f"{stall['longest']:.1f} s, stalled at the end {stall['at_end']}")
    if "spread" in record:
        print("spread over starts 1 um away [min, median, max]: " + ", ".join(
            f"{k} {v}" for k, v in record["spread"].items() if isinstance(v, list)))
    print(f"wrote {args.out}/metrics.json and " + ", ".join(record["figures"]))
    return 0


def _yaw_study(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.yaw_study import format_yaw_study, plot_yaw_study, yaw_study

    result = yaw_study()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "yaw_study.json").write_text(json.dumps(result, indent=1))
    (out / "yaw_study.md").write_text(format_yaw_study(result) + "\n")
    plot_yaw_study(result, str(out / "yaw_study.png"))
    print(format_yaw_study(result))
    print(f"wrote {out}/yaw_study.{{json,md,png}}")
    return 0


def _gif(args: argparse.Namespace) -> int:
    import gymnasium as gym
    require("imageio", "viz", "dbb-gym gif")
    import imageio.v2 as imageio

    import dbb_gym
    from dbb_gym.policies import NominalPolicy
    from dbb_gym.safety import CBFSafetyFilter

    env = gym.make(dbb_gym.ENV_ID, scenario=args.scenario, render_mode="rgb_array")
    env = CBFSafetyFilter(env) if not args.no_shield else env
    policy = NominalPolicy(env)
    obs, _ = env.reset(seed=args.seed)
    task: Any = env.unwrapped.task  # type: ignore[attr-defined]
    every = max(1, int(round(args.every / task.core.dt)))
    frames: list[Any] = [env.render()]
    step = 0
    from tqdm.auto import tqdm

    steps = int(round(task.core.scenarios[0].duration / task.core.dt))
    with tqdm(total=steps, desc="episode", unit="step", disable=args.quiet) as bar:
        while True:
            obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
            step += 1
            bar.update()
            if step % every == 0 or terminated or truncated:
                frames.append(env.render())
            if terminated or truncated:
                break
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(args.out, frames, duration=0.1, loop=0)
    print(f"{len(frames)} frames, {step} steps, success {info['is_success']}: wrote {args.out}")
    return 0


def _falsify(args: argparse.Namespace) -> int:
    from dbb_gym.analysis.falsify import error_table, falsify, replay, to_markdown
    from dbb_gym.engine.generator import TRAP_KINDS

    if args.table is not None:
        reports = [json.loads(p.read_text()) for p in sorted(Path(args.table).rglob(
            "report.json"))]
        from dbb_gym.analysis.rl_adversary import to_markdown as rl_table

        scripted = [r for r in reports if r.get("adversary") != "rl"]
        learned = [r for r in reports if r.get("adversary") == "rl"]
        errors = [r for r in scripted if r.get("model_error")]
        print("\n\n".join(t for t in (scripted and to_markdown(scripted),
                                       learned and rl_table(learned),
                                       errors and error_table(errors)) if t))
        return 0
    if args.replay is not None:
        result = replay(args.replay, model_path=args.model)
        print(json.dumps({k: v for k, v in result.items() if k != "params"}, indent=1))
        return 0
    if args.adversary == "rl":
        from dbb_gym.analysis.rl_adversary import to_markdown as rl_table
        from dbb_gym.analysis.rl_adversary import train_adversary

        out = Path(args.out) / f"rl-{args.action_mode}-{args.seed}"
        report = train_adversary(args.seed, args.total_timesteps, args.action_mode,
                                 kinds=tuple(args.kinds), episode_seconds=args.episode_seconds,
                                 census=args.population * args.generations, out=out,
                                 progress=not args.quiet)
        return _report(rl_table([report]), [out / "report.json", out / "model.zip"])
    if args.face != "vector" and (args.policy == "model" or args.action_mode != "grippers"):
        raise ValueError(f"--face {args.face}: the PettingZoo shields take the scripted "
                         "policies in --action-mode grippers")
    face = "" if args.face == "vector" else f"-{args.face}"
    kinds = "" if set(args.kinds) <= set(TRAP_KINDS) else "-" + "-".join(sorted(args.kinds))
    material = "" if args.material == "paper" else f"-{args.material}"
    name = f"{args.policy}-{args.action_mode}-{args.method}{face}{kinds}{material}" + (
        "-plain" if args.no_shield else "-online" if args.online else "")
    out = Path(args.out) / name
    report = falsify(args.policy, args.action_mode, args.generations, args.population,
                     args.elite, args.seed, args.episode_seconds, tuple(args.kinds),
                     args.model, out, progress=not args.quiet, shield=not args.no_shield,
                     method=args.method, shield_model="online" if args.online else "offline",
                     face=args.face, material=args.material)
    paths = [out / "report.json", out / "cases.json"] + [out / c["file"]
                                                         for c in report["cases"]]
    return _report(to_markdown([report]), paths)


def _bench(args: argparse.Namespace) -> int:
    from dbb_gym.bench import format_rows, plot_throughput, run_benchmarks

    rows = run_benchmarks(repeats=args.repeats, only=tuple(args.only), anchors=args.anchors)
    print(format_rows(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    if args.plot:
        print(f"wrote {plot_throughput(rows, Path(args.plot))}")
    return 0


def _warmup(args: argparse.Namespace) -> int:
    from dbb_gym.warmup import warmup

    start = time.perf_counter()
    print(f"compiling dbb_gym's kernels into numba's cache ({', '.join(args.faces)}; "
          "about a minute on 2 cores, once per install and machine)", flush=True)
    warmup(tuple(args.faces), args.jobs, report=lambda line: print(line, flush=True))
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``dbb-gym``."""
    parser = argparse.ArgumentParser(prog="dbb-gym", description=description(__doc__ or ""),
                                     formatter_class=HelpFormatter)

    from dbb_gym import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help_text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help_text, description=help_text,
                              formatter_class=HelpFormatter)

    p = command("evaluate", "the main job: every baseline on the held-out tasks; its "
                "options: dbb-gym evaluate --help")
    p.set_defaults(func=lambda _: _evaluate([]))

    p = command("identify", "identify J for a Section V-A configuration")
    p.add_argument("--configuration", type=int, choices=(1, 2, 3, 4), default=1,
                   help="1: 4 corners; 2: 3 grippers; 3: 5 grippers; 4: 4 corners, 200 N/m")
    p.add_argument("--samples", type=int_at_least(3), default=7, help="experiment size S")
    p.add_argument("--index", choices=("O1", "O2", "O3", "O4", "O5"), default="O1",
                   help="observability index maximised by Algorithm 1")
    p.add_argument("--pool", type=int_at_least(3), default=2500,
                   help="candidate inputs in the pool (>= S)")
    p.add_argument("--validation", type=int_at_least(0), default=256,
                   help="held-out random inputs measured for a validation MSE (0: none)")
    p.add_argument("--tolerance", type=positive_float, default=1e-3,
                   help="Algorithm 1 tolerance")
    p.add_argument("--seed", type=int, default=0, help="seed of the pool and measurements")
    p.add_argument("--json", metavar="FILE", type=output_file,
                   help="write the result as JSON")
    p.set_defaults(func=_identify)

    p = command("observability", "reproduce Figures 2 and 3 (Section V-A)")
    p.add_argument("--out", default="out/observability", type=output_dir,
                   help="output folder")
    p.add_argument("--configurations", type=int, nargs="+", default=[1, 2, 3, 4],
                   choices=(1, 2, 3, 4), help="Section V-A configurations")
    p.add_argument("--pool", type=int_at_least(3), default=2500,
                   help="candidates per configuration (>= --max-size)")
    p.add_argument("--max-size", type=int_at_least(3), default=50,
                   help="largest experiment size S")
    p.add_argument("--restarts", type=int_at_least(1), default=20,
                   help="designs per (index, S)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pools")
    p.add_argument("--deformation-max", type=positive_float, default=0.4,
                   help="bound G on the candidates' |G_x''|, |G_y''| (m/s^2; the paper's is "
                        "not given; 0.89 with --rotation-max 0.67 gives the paper's O1 "
                        "peak value, 0.81)")
    p.add_argument("--rotation-max", type=positive_float, default=0.3,
                   help="bound Phi on the candidates' |phi''| (rad/s^2)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_observability)

    p = command("reproduce", "run the paper's method on a Section V scenario")
    p.add_argument("scenario", choices=("static", "dynamic", "realistic"), help="preset")
    p.add_argument("--out", required=True, type=output_dir, help="output folder")
    p.add_argument("--no-shield", action="store_true", help="nominal controllers alone")
    p.add_argument("--formation-gain", type=non_negative_float, default=FORMATION_GAIN,
                   help="the robots' formation keeping (1/s^2; 0: the paper's robots as "
                        "printed, whose sheet shears)")
    p.add_argument("--resolve-deadlocks", action="store_true",
                   help="resolve stalls behind obstacles (dbb_gym.control.deadlock; not in "
                        "the paper)")
    p.add_argument("--online", action="store_true",
                   help="re-estimate J online (recursive least squares from the offline J; "
                        "metrics.json['online'] compares both models' prediction errors)")
    p.add_argument("--spread", type=int_at_least(0), default=0, metavar="RUNS",
                   help="also rerun from RUNS starts 1 um away and report [min, median, max] "
                        "of the figures (metrics.json['spread']: the chaos a machine's last "
                        "bits feed)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_reproduce)

    p = command("deadlocks", "the deadlock resolution on held-out random tasks")
    p.add_argument("--out", default="out/deadlocks", type=output_dir, help="output folder")
    _held_out_tasks(p, 32, "held-out random tasks (dbb_gym.evaluation.evaluation_scenarios)")
    p.add_argument("--jobs", type=job_count, default=1, help=JOBS_HELP)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_deadlocks)

    p = command("decentralised", "the per-gripper shield against the centralised one")
    p.add_argument("--out", default="out/decentralised", type=output_dir,
                   help="output folder")
    _held_out_tasks(p, 16, "held-out random tasks, each run with 3, 4 and 5 grippers")
    p.add_argument("--models", nargs="*", default=[], type=model_file,
                   help="shared-parameter SB3 models to add (four grippers; train extra)")
    p.add_argument("--jobs", type=job_count, default=1, help=JOBS_HELP)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--from-results", default="", type=existing_file, metavar="JSON",
                   help="write the table and figures of an earlier run's decentralised.json "
                        "instead of running episodes")
    p.set_defaults(func=_decentralised)

    p = command("online-id", "online identification of J against the offline model")
    p.add_argument("--out", default="out/online", type=output_dir, help="output folder")
    p.add_argument("--num-random", type=int_at_least(0), default=8,
                   help="random tasks of random material and grasp")
    p.add_argument("--seed", type=int, default=0, help="seed of the random tasks")
    p.add_argument("--no-presets", action="store_true", help="random tasks only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_online_id)

    p = command("yaw-study", "compare the yaw estimators (docs/design.md §3, §11)")
    p.add_argument("--out", default="out/yaw", type=output_dir, help="output folder")
    p.set_defaults(func=_yaw_study)

    p = command("gif", "GIF of an episode of nominal + shield via gym.make")
    p.add_argument("--scenario", default="dynamic", type=scenario_name,
                   help="preset or scenario file")
    p.add_argument("--out", default="episode.gif", type=output_file, help="GIF file")
    p.add_argument("--every", type=positive_float, default=4.0,
                   help="simulated seconds per frame")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--no-shield", action="store_true", help="nominal controllers alone")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_gif)

    from dbb_gym.analysis.falsify import FACES as SHIELD_FACES
    from dbb_gym.analysis.falsify import FALSIFY_POLICIES, MATERIALS, SEARCH_METHODS
    from dbb_gym.engine.generator import TASK_KINDS, TRAP_KINDS

    p = command("falsify", "search trap tasks for a leak of the shield (cross-entropy)")
    p.add_argument("--policy", choices=FALSIFY_POLICIES, default="seeking",
                   help="the policy under the shield")
    p.add_argument("--adversary", choices=("scripted", "rl"), default="scripted",
                   help="scripted: search the tasks with --policy; rl: train PPO under the "
                        "shield to bring the sheet close (--total-timesteps), then run it on "
                        "--generations x --population tasks (the train extra)")
    p.add_argument("--total-timesteps", type=int_at_least(1), default=200_000,
                   help="the rl adversary's training steps")
    p.add_argument("--action-mode", choices=("dbb", "grippers"), default="dbb",
                   help="action mode (a model's own is read from its summary.json)")
    p.add_argument("--method", choices=SEARCH_METHODS, default="cem",
                   help="cem: cross-entropy search; uniform: a census of the generator's "
                        "traps")
    p.add_argument("--generations", type=int_at_least(1), default=8, help="search steps")
    p.add_argument("--population", type=int_at_least(2), default=32,
                   help="candidates per generation, run side by side in one vector env")
    p.add_argument("--elite", type=positive_float, default=0.25,
                   help="share of a generation that refits the search distribution")
    p.add_argument("--seed", type=int, default=0, help="seed of the search and episodes")
    p.add_argument("--episode-seconds", type=positive_float, default=60.0,
                   help="length of each episode (s)")
    p.add_argument("--kinds", nargs="+", choices=TASK_KINDS, default=list(TRAP_KINDS),
                   help="task kinds searched (on_route: one obstacle on the route, the "
                        "grasp adversary's task; default: the generator's traps)")
    p.add_argument("--material", choices=MATERIALS, default="paper",
                   help="the tasks' sheets (soft: 15 N/m; heavy: also 1.3 x the mass; "
                        "random: each drawn from the generator's range)")
    p.add_argument("--face", choices=SHIELD_FACES, default="vector",
                   help="the shield: the vector env's, or a PettingZoo face's (parallel: "
                        "centralised; decentralised: one QP per gripper)")
    p.add_argument("--model", metavar="ZIP", type=model_file,
                   help="the SB3 model of --policy model")
    p.add_argument("--no-shield", action="store_true",
                   help="the policy alone (for comparison)")
    p.add_argument("--online", action="store_true",
                   help="the shield with J re-estimated online (model='online')")
    p.add_argument("--table", metavar="DIR", type=existing_dir,
                   help="print the table of every report.json under DIR and exit")
    p.add_argument("--out", default="out/falsify", type=output_dir,
                   help="output folder (a subfolder per policy and action mode)")
    p.add_argument("--replay", metavar="CASE", type=existing_file,
                   help="replay a saved case JSON and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_falsify)

    from dbb_gym.bench import BENCH_GROUPS

    p = command("bench", "benchmark the hot paths")
    p.add_argument("--only", nargs="+", choices=BENCH_GROUPS, default=list(BENCH_GROUPS),
                   help="groups of rows to run")
    p.add_argument("--repeats", type=int_at_least(1), default=5,
                   help="timed repeats per row (medians)")
    p.add_argument("--json", metavar="FILE", type=output_file,
                   help="also write the rows as JSON")
    p.add_argument("--plot", metavar="FILE", type=output_file,
                   help="also plot throughput against B (PNG)")
    p.add_argument("--anchors", action="store_true",
                   help="also run VMAS's transport beside ours and print the ratios (the "
                        "anchors extra: pip install -e '.[anchors]')")
    p.set_defaults(func=_bench)

    from dbb_gym.warmup import FACES

    p = command("warmup", "compile the kernels into numba's cache before the first run")
    p.add_argument("--faces", nargs="+", choices=tuple(FACES), default=list(FACES),
                   help="the faces to step once (each in its own process)")
    p.add_argument("--jobs", type=job_count, default="0",
                   help="processes at once (0, the default: one per available core)")
    p.set_defaults(func=_warmup)
    return parser


def _evaluate(argv: list[str]) -> int:
    from dbb_gym.main_job import main as main_job

    main_job(argv, prog="dbb-gym evaluate")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dbb-gym`` console script.

    Bad arguments exit with status 2 and a one-line usage error, as argparse's own: those
    argparse checks, and the ``ValueError`` the library raises for a value it refuses.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["evaluate"]:  # its own options (dbb_gym.main_job.Args)
        return _evaluate(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "identify" and args.pool < args.samples:
        parser.error(f"identify: --pool ({args.pool}) must be >= --samples ({args.samples})")
    if args.command == "observability" and args.pool < args.max_size:
        parser.error(f"observability: --pool ({args.pool}) must be >= --max-size "
                     f"({args.max_size})")
    try:
        return int(args.func(args))
    except ValueError as err:
        parser.exit(2, f"dbb-gym {args.command}: error: {err}\n")


if __name__ == "__main__":
    sys.exit(main())
