"""Train PPO with Ray RLlib on dbb_gym, one machine or a cluster. Reads top to bottom:
arguments, Ray, the algorithm's config, training, checkpoint and summary.

    python agents/train_rllib.py --shield --iterations 20 --env-runners 2
    python agents/train_rllib.py --multi-agent --policies shared --shield
    RAY_ADDRESS=auto python agents/train_rllib.py ...   # attach to a running cluster

Needs the ``rllib`` extra (``make rllib-setup``). Single-agent: PPO on the Gymnasium env
(``--action-mode``); ``--multi-agent``: PPO on the PettingZoo env, one agent per gripper,
with one policy for all grippers (``--policies shared``) or one each (``per-gripper``).
``--shield`` runs the CBF-QP inside every env runner. Outputs in ``{out}/{run}/``:
``checkpoint/`` (or ``--checkpoint-dir``; ``dbb_gym.rllib.restore`` and
``dbb_gym.rllib.RLlibPolicy`` load it back, ``agents/evaluate.py --rllib-models`` scores
it) and ``summary.json`` (arguments, the exact command, safety violations summed over
every runner, shield interventions, env steps, wall time and env steps per second; a copy
goes into the checkpoint folder).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dbb_gym._arguments import (
    float_in,
    int_at_least,
    optional_output_dir,
    output_dir,
    scenario_name,
)
from dbb_gym.rllib import POLICY_LAYOUTS
from dbb_gym.training import TaskOptions, command_line, parse_args, run_name, write_summary


@dataclass
class Args(TaskOptions):
    scenario: str = field(default="random", metadata={
        "type": scenario_name, "help": "preset, 'random' or a file"})
    difficulty: float = field(default=0.5, metadata={
        "type": float_in(0.0, 1.0), "help": "random scenario difficulty"})
    action_mode: str = field(default="dbb", metadata={
        "help": "action mode of the single-agent env", "choices": ("dbb", "grippers")})
    multi_agent: bool = field(default=False, metadata={
        "help": "the PettingZoo env: one agent per gripper"})
    policies: str = field(default="shared", metadata={
        "help": "multi-agent: one policy for all grippers or one each",
        "choices": POLICY_LAYOUTS})
    agent_id: bool = field(default=True, metadata={
        "help": "multi-agent: the agent's one-hot in its observation"})
    shield: bool = field(default=False, metadata={"help": "filter actions with the CBF-QP"})
    iterations: int = field(default=10, metadata={
        "type": int_at_least(1), "help": "training iterations"})
    train_batch_size: int = field(default=4000, metadata={
        "help": "env steps (agent steps, multi-agent) per iteration"})
    minibatch_size: int = field(default=256, metadata={"help": "SGD minibatch size"})
    num_epochs: int = field(default=10, metadata={"help": "SGD epochs per iteration"})
    learning_rate: float = field(default=3e-4, metadata={"help": "optimiser step size"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor"})
    env_runners: int = field(default=2, metadata={
        "help": "remote env runners (0: sample in the driver)"})
    envs_per_runner: int = field(default=1, metadata={
        "type": int_at_least(1), "help": "environments per env runner"})
    learners: int = field(default=0, metadata={"help": "remote learners (0: in the driver)"})
    address: str = field(default="", metadata={
        "help": "Ray cluster address ('' : $RAY_ADDRESS if set, else a local Ray)"})
    num_cpus: int = field(default=0, metadata={
        "help": "CPUs of the local Ray (0: all); ignored on a cluster"})
    seed: int = field(default=0, metadata={"help": "seed of everything"})
    out: str = field(default="runs", metadata={"type": output_dir, "help": "output folder"})
    checkpoint_dir: str = field(default="", metadata={
        "type": optional_output_dir,
        "help": "where the checkpoint goes ('': {out}/{run}/checkpoint)"})
    checkpoint_every: int = field(default=0, metadata={
        "help": "also checkpoint every this many iterations (0: at the end only)"})
    exp_name: str = field(default="rllib", metadata={"help": "experiment name in the run name"})


def env_config(args: Args) -> dict:
    """The env runners' ``env_config`` (dbb_gym.rllib): task arguments and the shield."""
    config = {"scenario": args.scenario, "shield": args.shield, **args.task_kwargs()}
    if args.scenario == "random":
        config["difficulty"] = args.difficulty
    if args.multi_agent:
        config["agent_id"] = args.agent_id
    else:
        config["action_mode"] = args.action_mode
    return config


def start_ray(args: Args) -> None:
    """Attach to a cluster (``--address`` or ``$RAY_ADDRESS``) or start a local Ray."""
    import ray

    address = args.address or os.environ.get("RAY_ADDRESS", "")
    if address:  # a cluster decides its own resources: num_cpus would raise
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=args.num_cpus or None, include_dashboard=False,
                 log_to_driver=False)


def build_config(args: Args):  # noqa: ANN201 - returns a PPOConfig
    from ray.rllib.algorithms.ppo import PPOConfig

    from dbb_gym import rllib

    config = (
        PPOConfig()
        .environment(rllib.PARALLEL_ENV if args.multi_agent else rllib.ENV,
                     env_config=env_config(args))
        .env_runners(num_env_runners=args.env_runners,
                     num_envs_per_env_runner=args.envs_per_runner)
        .learners(num_learners=args.learners)
        .training(train_batch_size_per_learner=args.train_batch_size,
                  minibatch_size=args.minibatch_size, num_epochs=args.num_epochs,
                  lr=args.learning_rate, gamma=args.gamma)
        .callbacks(rllib.violation_counter())
        .debugging(seed=args.seed)
    )
    if args.multi_agent:
        agents = rllib.parallel_env_creator(env_config(args)).get_agent_ids()
        if args.policies == "shared":
            config = config.multi_agent(policies={rllib.SHARED},
                                        policy_mapping_fn=rllib.shared_policy)
        else:
            config = config.multi_agent(policies=set(agents),
                                        policy_mapping_fn=rllib.own_policy)
    return config


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(Args, argv, __doc__ or "")
    import torch

    from dbb_gym import rllib

    torch.set_num_threads(1)
    env_name = "DeformableTransport-parallel" if args.multi_agent else "DeformableTransport-v0"
    kind = f"ppo_{'shared' if args.multi_agent else args.action_mode}"
    if args.multi_agent and args.policies == "per-gripper":
        kind = "ppo_per_gripper"
    run = run_name(env_name, f"{args.exp_name}_{kind}{'_shield' if args.shield else ''}",
                   args.seed)
    run_dir = Path(args.out) / run
    run_dir.mkdir(parents=True, exist_ok=True)

    start_ray(args)
    rllib.register()
    algo = build_config(args).build_algo()
    violations = interventions = 0.0
    steps = 0
    start = time.perf_counter()
    history = []
    checkpoint_dir = Path(args.checkpoint_dir or run_dir / "checkpoint").resolve()
    for it in range(args.iterations):
        result = algo.train()
        if args.checkpoint_every and (it + 1) % args.checkpoint_every == 0:
            algo.save_to_path(str(checkpoint_dir))
        runners = result.get("env_runners", {})
        violations += float(runners.get("violations", 0.0))
        interventions += float(runners.get("interventions", 0.0))
        steps = int(result.get("num_env_steps_sampled_lifetime",
                               runners.get("num_env_steps_sampled_lifetime", steps)))
        history.append({"iteration": it + 1, "env_steps": steps,
                        "episode_return_mean": runners.get("episode_return_mean"),
                        "violations": float(runners.get("violations", 0.0))})
        print(f"iteration {it + 1}/{args.iterations}: env steps {steps}, return "
              f"{runners.get('episode_return_mean')}, violations {violations:g}", flush=True)
    wall = time.perf_counter() - start
    checkpoint = algo.save_to_path(str(checkpoint_dir))
    algo.stop()

    record = {
        "run": run,
        "args": {**asdict(args), "algo": "rllib-ppo", "total_timesteps": steps},
        "command": command_line("agents/train_rllib.py", argv),
        "safety_violations": violations,
        "shield_interventions": interventions,
        "env_steps": steps,
        "wall_time_s": wall,
        "env_steps_per_second": steps / wall if wall > 0 else None,
        "checkpoint": str(checkpoint),
        "history": history,
    }
    write_summary(run_dir / "summary.json", record)
    write_summary(Path(checkpoint) / "summary.json", record)  # travels with the checkpoint
    print(f"wrote {run_dir}/summary.json and {checkpoint}: {steps} env steps in {wall:.0f} s "
          f"({record['env_steps_per_second']:.0f}/s), violations {violations:g}")
    return record


if __name__ == "__main__":
    main()
