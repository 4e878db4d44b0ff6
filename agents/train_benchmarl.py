"""BenchMARL's MAPPO or IPPO on the transport team (``dbb_gym.benchmarl``), in its own venv.

    make benchmarl-setup
    .venv-benchmarl/bin/python agents/train_benchmarl.py --algorithm mappo --seed 0

By default the residual recipe of ``agents/train_marl.py --recipe residual``: each
gripper's action corrects the decentralised fast nominal controller (scale 0.5, faded out
within 1 m of the target) under the centralised shield, on the random tasks. MAPPO's critic
reads every gripper's observation (centralised), IPPO's its own. Writes, in
``{out}/{run}/``: BenchMARL's TensorBoard and CSV logs, ``actor.pt2`` (the deterministic
actor as a torch.export program: ``agents/evaluate.py --marl-models .../actor.pt2``
evaluates it with torch alone) and ``summary.json`` (the options, the safety violations of
training counted once per task step, the wall time). ``--table runs/benchmarl`` prints the
runs' training table.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from dbb_gym._arguments import existing_dir, float_in, int_at_least, output_dir
from dbb_gym.engine.config import SENSING
from dbb_gym.training import command_line, parse_args, run_name, write_summary


@dataclass
class Args:
    algorithm: str = field(default="mappo", metadata={
        "help": "BenchMARL's on-policy algorithm", "choices": ("mappo", "ippo")})
    task: str = field(default="random", metadata={
        "help": "the random tasks or the paper's static scenario",
        "choices": ("random", "static")})
    shield: str = field(default="centralised", metadata={
        "help": "the shield training runs under",
        "choices": ("none", "centralised", "decentralised")})
    residual: str = field(default="fast", metadata={
        "help": "none, or the decentralised nominal gains each gripper corrects",
        "choices": ("none", "fast", "paper")})
    residual_scale: float = field(default=0.5, metadata={"help": "the correction's weight"})
    residual_fade: float = field(default=1.0, metadata={
        "help": "no correction within this centre error (m), full from twice it"})
    residual_space: str = field(default="action", metadata={
        "help": "the gripper corrects its own action or its row's box input",
        "choices": ("action", "box")})
    agent_sensing: str = field(default="own", metadata={
        "help": "each gripper's obstacle slots from its own sensing range or the team's "
                "broadcast detections (TaskConfig.agent_sensing)", "choices": SENSING})
    difficulty: float = field(default=0.5, metadata={
        "type": float_in(0.0, 1.0), "help": "random tasks' difficulty"})
    frames: int = field(default=1_000_000, metadata={
        "type": int_at_least(1), "help": "task steps of training"})
    num_tasks: int = field(default=8, metadata={
        "type": int_at_least(1), "help": "tasks stepped as one batch"})
    frames_per_batch: int = field(default=4096, metadata={
        "type": int_at_least(1), "help": "task steps per update"})
    minibatch_size: int = field(default=512, metadata={"help": "task steps per minibatch"})
    epochs: int = field(default=10, metadata={"help": "passes over each batch"})
    learning_rate: float = field(default=1e-4, metadata={"help": "Adam's step size"})
    gamma: float = field(default=0.995, metadata={"help": "discount factor"})
    initial_scale: float = field(default=0.6, metadata={
        "help": "the Gaussian's initial scale before the tanh (exploration)"})
    seed: int = field(default=0, metadata={"help": "seed of everything"})
    out: str = field(default="runs/benchmarl", metadata={
        "type": output_dir, "help": "output folder"})
    exp_name: str = field(default="bm", metadata={"help": "experiment name in the run name"})
    table: str = field(default="", metadata={
        "type": existing_dir,
        "help": "print the training table of the runs under this folder (no training)"})


def experiment(args: Args, run_dir: Path, callbacks: list) -> object:
    """The BenchMARL experiment of ``args`` logging to ``run_dir``."""
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from dbb_gym.benchmarl import DBBTask

    task = getattr(DBBTask, args.task.upper()).get_task(config={
        "shield": args.shield, "residual": args.residual,
        "residual_scale": args.residual_scale, "residual_fade": args.residual_fade,
        "residual_space": args.residual_space, "agent_sensing": args.agent_sensing,
        "difficulty": args.difficulty})
    algorithm = {"mappo": MappoConfig, "ippo": IppoConfig}[args.algorithm].get_from_yaml()
    algorithm.scale_mapping = f"biased_softplus_{args.initial_scale:g}"
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = args.frames
    config.on_policy_collected_frames_per_batch = args.frames_per_batch
    config.on_policy_n_envs_per_worker = args.num_tasks
    config.on_policy_minibatch_size = args.minibatch_size
    config.on_policy_n_minibatch_iters = args.epochs
    config.lr, config.gamma = args.learning_rate, args.gamma
    config.evaluation = False  # the held-out evaluation is agents/evaluate.py's
    config.render = False
    config.loggers = ["csv", "tensorboard"]
    config.create_json = False
    config.save_folder = str(run_dir)
    config.checkpoint_at_end = True
    run_dir.mkdir(parents=True, exist_ok=True)
    return Experiment(task=task, algorithm_config=algorithm,
                      model_config=MlpConfig.get_from_yaml(),
                      critic_model_config=MlpConfig.get_from_yaml(), seed=args.seed,
                      config=config, callbacks=callbacks)


def training_table(folder: Path) -> str:
    """The runs under ``folder`` as a markdown table: budget, violations, interventions, time."""
    rows = ["| run | algorithm | seed | task steps | violations (steps) | violating episodes "
            "| episodes | interventions/step | wall time (min) |", "|---" * 9 + "|"]
    for path in sorted(Path(folder).glob("*/summary.json")):
        s = json.loads(path.read_text())
        rows.append(f"| {s['run']} | {s['args']['algorithm']} | {s['args']['seed']} | "
                    f"{s['task_steps']} | {s['safety_violations']} | "
                    f"{s['violating_episodes']} | {s['episodes']} | "
                    f"{s['shield_interventions']:.3f} | {s['wall_time_s'] / 60:.1f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(Args, argv, __doc__ or "")
    if args.table:
        print(training_table(Path(args.table)))
        return {}
    torch.set_num_threads(1)
    from dbb_gym.benchmarl import SafetyCounter, export_policy, task_config

    name = run_name("DeformableTransport-parallel", f"{args.exp_name}_{args.algorithm}"
                    f"{'' if args.shield == 'none' else '_shield'}", args.seed)
    run_dir = Path(args.out) / name
    counter = SafetyCounter()
    run = experiment(args, run_dir, [counter])
    start = time.time()
    run.run()
    wall = time.time() - start
    actor = export_policy(run, run_dir / "actor.pt2")
    team, task = run.test_env.base_env, task_config(run.task.config)
    summary = {
        # the evaluation's PolicySpec reads these (name, team size, residual, observation)
        "args": {**asdict(args), "algo": args.algorithm, "policies": "shared",
                 "shield": args.shield != "none", "shield_mode": args.shield,
                 "total_timesteps": args.frames * team.num_agents,
                 "num_grippers": team.num_agents, "observe_correction": False,
                 **{key: task[key] for key in ("agent_id", "control_dt", "time_feature",
                                               "agent_sensing")}},
        "command": command_line("agents/train_benchmarl.py", argv), "run": name,
        "model": str(actor), **counter.summary(), "wall_time_s": wall}
    write_summary(run_dir / "summary.json", summary)
    print(f"{name}: {counter.steps} task steps, safety violations {counter.violations}, "
          f"wrote {run_dir}")
    return summary


if __name__ == "__main__":
    main()
