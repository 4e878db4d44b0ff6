"""Decentralised training with shared parameters: one PPO policy for every gripper.

Each slot of the SB3 VecEnv is one (task, agent) pair of the PettingZoo variant
(``dbb_gym.envs.shared_vec_env.SharedParameterVecEnv``): the policy sees that gripper's own
observation (with its one-hot) and outputs its acceleration; the team reward is shared.

    python agents/train_marl.py --total-timesteps 200000 --shield

Outputs as ``agents/train.py`` (TensorBoard, checkpoints, ``model.zip``, ``summary.json``
with the safety violations, counted once per task step), and per-agent and team metrics
(``dbb_gym.training.team_metrics_callback``): TensorBoard ``agents/<i>/...`` and
``team/...``, and ``summary.json``'s ``agents`` and ``team``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from dbb_gym._arguments import float_in, int_at_least, output_dir, scenario_name
from dbb_gym.training import (
    TRAPS_HELP,
    LearnerOptions,
    ResidualOptions,
    TaskOptions,
    command_line,
    cost_callback,
    parse_args,
    run_name,
    team_metrics_callback,
    trap_share,
    write_summary,
)


@dataclass
class Args(TaskOptions, LearnerOptions, ResidualOptions):
    scenario: str = field(default="random", metadata={
        "type": scenario_name, "help": "preset, 'random' or a file"})
    shield: bool = field(default=False, metadata={"help": "filter the joint action (CBF-QP)"})
    difficulty: float = field(default=0.5, metadata={
        "type": float_in(0.0, 1.0), "help": "random scenario difficulty"})
    traps: str = field(default="default", metadata={"help": TRAPS_HELP})
    num_tasks: int = field(default=4, metadata={
        "type": int_at_least(1), "help": "tasks per batch (slots = tasks x N)"})
    total_timesteps: int = field(default=200_000, metadata={
        "type": int_at_least(1), "help": "slot steps"})
    agent_id: bool = field(default=True, metadata={"help": "one-hot agent identity feature"})
    learning_rate: float = field(default=3e-4, metadata={"help": "optimiser step size"})
    seed: int = field(default=0, metadata={"help": "seed of everything"})
    checkpoint_every: int = field(default=50_000, metadata={
        "type": int_at_least(1), "help": "steps between checkpoints"})
    out: str = field(default="runs", metadata={"type": output_dir, "help": "output folder"})
    exp_name: str = field(default="marl", metadata={"help": "experiment name in the run name"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


def make_env(args: Args):  # noqa: ANN201 - returns an SB3 VecEnv
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    scenario = (RandomScenarioGenerator(difficulty=args.difficulty,
                                        traps=trap_share(args.traps))
                if args.scenario == "random" else args.scenario)
    from stable_baselines3.common.vec_env import VecMonitor

    slots = SharedParameterVecEnv(args.num_tasks, seed=args.seed, shield=args.shield,
                                  agent_id=args.agent_id, scenario=scenario,
                                  **args.task_kwargs())
    # VecMonitor: episode returns for the logs
    return args.normalised(VecMonitor(args.residual_env(slots)))


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(Args, argv, __doc__ or "")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)  # SB3 seeds numpy, torch and the env from args.seed too
    name = run_name("DeformableTransport-parallel", f"{args.exp_name}_ppo_shared"
                    f"{'_shield' if args.shield else ''}", args.seed)
    run_dir = Path(args.out) / name
    env = make_env(args)

    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    model = PPO("MlpPolicy", env, learning_rate=args.learning_rate, seed=args.seed,
                tensorboard_log=str(run_dir / "tb"), verbose=0,
                **args.ppo_kwargs(env.num_envs))
    agents = env.num_envs // args.num_tasks
    costs = cost_callback(slots_per_task=agents)
    team = team_metrics_callback(agents)
    checkpoints = CheckpointCallback(max(args.checkpoint_every // env.num_envs, 1),
                                     str(run_dir / "checkpoints"), name_prefix="model")
    start = time.time()
    model.learn(args.total_timesteps,
                callback=CallbackList([*args.callbacks(), costs, team, checkpoints]),
                progress_bar=args.progress, tb_log_name="run")
    model.save(run_dir / "model")
    args.save_normalisation(env, run_dir)
    violations = costs.violations  # counted once per task step
    summary = {"args": asdict(args), "command": command_line("agents/train_marl.py", argv),
               "run": name, "model": str(run_dir / "model.zip"),
               "safety_violations": violations, "slot_steps": costs.steps,
               "steps_inside_safety_distance": costs.inside_safety_distance,
               "shield_interventions": costs.interventions / max(costs.steps, 1),
               **team.summary(), "wall_time_s": time.time() - start}
    write_summary(run_dir / "summary.json", summary)
    print(f"{name}: {costs.steps} slot steps, safety violations {violations:.0f}, "
          f"wrote {run_dir}")
    return summary


if __name__ == "__main__":
    main()
