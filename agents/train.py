"""Train a stable-baselines3 policy on dbb_gym/DeformableTransport-v0, with or without the
CBF shield. Reads top to bottom: arguments, environment, model, training, summary.

    python agents/train.py --total-timesteps 200000 --shield --action-mode dbb

Outputs in ``{out}/{run}/``: TensorBoard logs (``tb/``), checkpoints, ``model.zip``
(``vecnormalize.pkl`` with ``--vec-normalize``) and ``summary.json`` (arguments, the exact
command, safety violations = sum of ``info["cost"]`` during training, shield
interventions, wall time). ``--residual fast`` trains a correction of the fast nominal
controller (``dbb_gym.envs.residual``); ``--lagrangian --cost-limit D`` trains
PPO-Lagrangian (``dbb_gym.lagrangian``: a cost critic and a multiplier on the episode
cost, logged under ``lagrangian/``).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from dbb_gym._arguments import float_in, int_at_least, output_dir, scenario_name
from dbb_gym.training import (
    TRAPS_HELP,
    LagrangianOptions,
    LearnerOptions,
    ResidualOptions,
    TaskOptions,
    command_line,
    cost_callback,
    parse_args,
    run_name,
    trap_share,
    write_summary,
)


@dataclass
class Args(TaskOptions, LearnerOptions, ResidualOptions, LagrangianOptions):
    algo: str = field(default="ppo", metadata={"help": "algorithm", "choices": ("ppo", "sac")})
    scenario: str = field(default="random", metadata={
        "type": scenario_name, "help": "preset, 'random' or a file"})
    action_mode: str = field(default="dbb", metadata={"help": "action mode",
                                                      "choices": ("dbb", "grippers")})
    shield: bool = field(default=False, metadata={"help": "filter actions with the CBF-QP"})
    deadlock: bool = field(default=False, metadata={
        "help": "with --shield, the shield's deadlock resolver (dbb_gym.control.deadlock)"})
    difficulty: float = field(default=0.5, metadata={
        "type": float_in(0.0, 1.0), "help": "random scenario difficulty"})
    traps: str = field(default="default", metadata={"help": TRAPS_HELP})
    held_targets: bool = field(default=False, metadata={
        "help": "random targets the grasp can hold (RandomScenarioGenerator.held_targets)"})
    num_envs: int = field(default=16, metadata={
        "type": int_at_least(1), "help": "parallel environments (one batch)"})
    total_timesteps: int = field(default=200_000, metadata={
        "type": int_at_least(1), "help": "environment steps"})
    learning_rate: float = field(default=3e-4, metadata={"help": "optimiser step size"})
    seed: int = field(default=0, metadata={"help": "seed of everything"})
    checkpoint_every: int = field(default=50_000, metadata={
        "type": int_at_least(1), "help": "steps between checkpoints"})
    out: str = field(default="runs", metadata={"type": output_dir, "help": "output folder"})
    exp_name: str = field(default="train", metadata={"help": "experiment name in the run name"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


def make_env(args: Args):  # noqa: ANN201 - returns an SB3 VecEnv
    """The wrapper stack: native vector env -> (CBF shield) -> SB3 adapter -> VecMonitor."""
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.envs.sb3 import SB3VecEnv
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    scenario = (RandomScenarioGenerator(difficulty=args.difficulty,
                                        traps=trap_share(args.traps),
                                        held_targets=args.held_targets)
                if args.scenario == "random" else args.scenario)
    venv = DeformableTransportVectorEnv(
        args.num_envs, scenario=scenario, action_mode=args.action_mode,
        **args.task_kwargs())
    if args.deadlock and not args.shield:
        raise SystemExit("--deadlock is the shield's resolver: it needs --shield")
    if args.shield:
        venv = CBFSafetyVectorFilter(venv, deadlock=args.deadlock)
    from stable_baselines3.common.vec_env import VecMonitor

    # VecMonitor: episode returns for the logs
    return args.normalised(VecMonitor(args.residual_env(SB3VecEnv(venv, seed=args.seed))))


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(Args, argv, __doc__ or "")
    if args.train_on_applied and args.algo != "ppo":
        raise SystemExit("--train-on-applied is a PPO option (the rollout's log-probabilities)")
    if args.lagrangian and args.algo != "ppo":
        raise SystemExit("--lagrangian is PPO-Lagrangian: it needs --algo ppo")
    if args.agent_sensing != "own":
        raise SystemExit("--agent-sensing is the per-gripper agents' option "
                         "(agents/train_marl.py): the centralised observation holds what "
                         "any gripper senses")
    torch.set_num_threads(1)  # on 2 shared cores more threads made PPO 10-25x slower
    torch.manual_seed(args.seed)  # SB3 seeds numpy, torch and the env from args.seed too
    algo_name = "ppolag" if args.lagrangian else args.algo
    name = run_name("DeformableTransport-v0", f"{args.exp_name}_{algo_name}_{args.action_mode}"
                    f"{'_shield' if args.shield else ''}", args.seed)
    run_dir = Path(args.out) / name
    env = make_env(args)

    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    algo: type = {"ppo": PPO, "sac": SAC}[args.algo]
    extra = args.ppo_kwargs(args.num_envs) if args.algo == "ppo" else {
        "learning_starts": 1000, "gamma": args.gamma, "batch_size": args.batch_size}
    if args.lagrangian:
        from dbb_gym.lagrangian import PPOLagrangian

        algo, extra = PPOLagrangian, {**extra, **args.lagrangian_kwargs()}
    model = algo("MlpPolicy", env, learning_rate=args.learning_rate, seed=args.seed,
                 tensorboard_log=str(run_dir / "tb"), verbose=0, **extra)
    costs = cost_callback()
    checkpoints = CheckpointCallback(max(args.checkpoint_every // args.num_envs, 1),
                                     str(run_dir / "checkpoints"), name_prefix="model")
    start = time.time()
    model.learn(args.total_timesteps,
                callback=CallbackList([*args.callbacks(), costs, checkpoints]),
                progress_bar=args.progress, tb_log_name="run")
    model.save(run_dir / "model")
    args.save_normalisation(env, run_dir)
    summary = {"args": asdict(args), "command": command_line("agents/train.py", argv),
               "run": name, "model": str(run_dir / "model.zip"),
               "safety_violations": costs.violations,
               "violating_episodes": costs.violating_episodes, "episodes": costs.episodes,
               "multiplier": getattr(model, "multiplier", None),
               "steps_inside_safety_distance": costs.inside_safety_distance, "steps": costs.steps,
               "shield_interventions": costs.interventions / max(costs.steps, 1),
               "wall_time_s": time.time() - start}
    write_summary(run_dir / "summary.json", summary)
    print(f"{name}: {costs.steps} steps, safety violations {costs.violations:.0f}, "
          f"wrote {run_dir}")
    return summary


if __name__ == "__main__":
    main()
