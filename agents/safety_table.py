"""The shield's safety table: training runs and stress soaks, violations and time inside D.

    python agents/safety_table.py --runs runs/safety --out docs/safety --jobs 2

Two parts, written to ``{out}/safety.json`` and ``{out}/safety.md`` (also printed):

* every training run under ``--runs`` (their ``summary.json``): steps, violations (a mesh
  node inside an obstacle's radius), steps with the mesh inside a safety distance D;
* soaks (``dbb_gym.analysis.stress.soak``) of the random and the obstacle-seeking policy on
  random tasks of each ``--difficulties``, both action modes, with and without the
  shield, ``--num-envs`` tasks for ``--steps`` steps each; ``--traps`` makes that share of
  the tasks traps (``RandomScenarioGenerator.traps``: closing gaps, chasers, crossings).

    python agents/safety_table.py --traps 1 --difficulties 1 --steps 2400 \
        --episode-seconds 120 --out docs/safety/traps
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path

from tqdm import tqdm

import dbb_gym
from dbb_gym._arguments import existing_dir, int_at_least, job_count, output_dir
from dbb_gym.analysis.stress import soak
from dbb_gym.training import command_line, parse_args


@dataclass
class Args:
    runs: list[str] = field(default_factory=list, metadata={
        "type": existing_dir, "help": "folders of training runs"})
    out: str = field(default="docs/safety", metadata={"type": output_dir, "help": "output folder"})
    difficulties: list[str] = field(default_factory=lambda: ["0", "0.5", "1"],
                                    metadata={"help": "random-task difficulties"})
    policies: list[str] = field(default_factory=lambda: ["random", "seeking"],
                                metadata={"help": "stress policies"})
    num_envs: int = field(default=16, metadata={"type": int_at_least(1), "help": "tasks per soak"})
    steps: int = field(default=1200, metadata={"help": "steps per soak (60 s at 50 ms)"})
    seed: int = field(default=0, metadata={"help": "seed of the soaks"})
    traps: float = field(default=0.0, metadata={"help": "share of the soaks' tasks that are traps"})
    episode_seconds: float = field(default=60.0, metadata={"help": "episode cap of the soaks (s)"})
    jobs: int = field(default=2, metadata={"type": job_count, "help": "processes running soaks"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


def training_rows(folders: list[str]) -> list[dict]:
    rows = []
    for folder in folders:
        for path in sorted(Path(folder).glob("*/summary.json")):
            s = json.loads(path.read_text())
            a = s["args"]
            rows.append({
                "run": s["run"], "command": s["command"],
                "kind": "shared-parameter PPO" if "slot_steps" in s else
                f"{a.get('algo', 'ppo').upper()} {a.get('action_mode', 'dbb')}",
                "shield": a["shield"], "seed": a["seed"],
                "steps": s.get("steps", s.get("slot_steps")),
                "violations": s["safety_violations"],
                "inside_safety_distance": s.get("steps_inside_safety_distance"),
                "wall_time_s": s["wall_time_s"]})
    return rows


def _soak(job: tuple) -> dict:
    import torch

    torch.set_num_threads(1)
    policy, mode, difficulty, shield, num_envs, steps, seed, episode_seconds, traps = job
    return soak(policy, mode, difficulty, shield, num_envs, steps, seed,
                episode_seconds=episode_seconds, traps=traps)


def to_markdown(train: list[dict], soaks: list[dict]) -> str:
    lines = ["| training run | shield | seed | steps | violations (radius) | steps inside D |",
             "|---|---|---|---|---|---|"]
    for r in train:
        lines.append(f"| {r['kind']} | {'yes' if r['shield'] else 'no'} | {r['seed']} | "
                     f"{r['steps']:,} | {r['violations']:.0f} | "
                     f"{r['inside_safety_distance'] or 0:.0f} |")
    lines += ["", "| soak | mode | difficulty | traps | shield | env-steps | violation steps | "
              "steps inside D | worst clearance (m) | worst margin to D (m) | relaxed |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in soaks:
        lines.append(f"| {r['policy']} | {r['action_mode']} | {r['difficulty']:g} | "
                     f"{r['traps']:g} | "
                     f"{'yes' if r['shield'] else 'no'} | {r['env_steps']:,} | "
                     f"{r['violation_steps']} | {r['inside_safety_distance_steps']} | "
                     f"{r['worst_clearance']:+.3f} | {r['worst_safety_margin']:+.3f} | "
                     f"{r['relaxed']:.1%} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(Args, argv, __doc__ or "")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)  # fail before the long work if unwritable
    jobs = [(p, m, float(d), shield, args.num_envs, args.steps, args.seed,
             args.episode_seconds, args.traps)
            for p, m, d, shield in product(args.policies, ("dbb", "grippers"),
                                           args.difficulties, (True, False))]
    with ProcessPoolExecutor(args.jobs, initializer=dbb_gym.set_num_threads,
                             initargs=(1,)) as pool:  # the workers fill the cores
        soaks = list(tqdm(pool.map(_soak, jobs), total=len(jobs), desc="soaks",
                          disable=not args.progress))
    record = {"command": command_line("agents/safety_table.py", argv),
              "training": training_rows(args.runs), "soaks": soaks}
    (out / "safety.json").write_text(json.dumps(record, indent=2))
    table = to_markdown(record["training"], soaks)
    (out / "safety.md").write_text(f"`{record['command']}`\n\n{table}")
    print(table)
    return record


if __name__ == "__main__":
    main()
