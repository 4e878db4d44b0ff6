"""What the training scripts in ``agents/`` share.

Argument parsing from dataclasses, the task and learner options both scripts take, run
names, a safety-violation counter and the run summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from dbb_gym._extras import require

T = TypeVar("T")


@dataclasses.dataclass
class TaskOptions:
    """Task options of both training scripts (``--time-feature``, ``--reward-*``)."""

    time_feature: str = dataclasses.field(default="scenario", metadata={
        "help": "the observation's elapsed time over the scenario's duration, over the "
                "episode's own limit, or none (TaskConfig.time_feature)",
        "choices": ("scenario", "episode", "none")})
    reward_precision: float = dataclasses.field(default=0.0, metadata={
        "help": "weight of the per-step precision bonus (RewardWeights.precision)"})
    reward_correction: float = dataclasses.field(default=0.0, metadata={
        "help": "weight of the shield-correction penalty (RewardWeights.correction)"})

    def task_kwargs(self) -> dict[str, Any]:
        """These options as task arguments (``TaskConfig``)."""
        return {"time_feature": self.time_feature,
                "reward_weights": {"precision": self.reward_precision,
                                   "correction": self.reward_correction}}


@dataclasses.dataclass
class LearnerOptions:
    """PPO's options of both training scripts, and the optional VecNormalize."""

    gamma: float = dataclasses.field(default=0.99, metadata={"help": "discount factor"})
    n_steps: int = dataclasses.field(default=0, metadata={
        "help": "PPO rollout steps per env slot (0: 2048 / slots, at least 64)"})
    batch_size: int = dataclasses.field(default=256, metadata={"help": "minibatch size"})
    ent_coef: float = dataclasses.field(default=0.0, metadata={"help": "PPO entropy bonus"})
    log_std_init: float = dataclasses.field(default=0.0, metadata={
        "help": "initial log std of the Gaussian policy (PPO exploration noise)"})
    vec_normalize: bool = dataclasses.field(default=False, metadata={
        "help": "normalise observations and rewards (VecNormalize; its statistics are "
                "saved as vecnormalize.pkl and used by agents/evaluate.py)"})

    def rollout_steps(self, slots: int) -> int:
        """PPO's ``n_steps`` for a VecEnv of ``slots`` environments."""
        return self.n_steps or max(64, 2048 // slots)

    def normalised(self, env: Any) -> Any:
        """``env`` under VecNormalize when asked for, else itself."""
        if not self.vec_normalize:
            return env
        from stable_baselines3.common.vec_env import VecNormalize

        return VecNormalize(env, gamma=self.gamma)

    def save_normalisation(self, env: Any, run_dir: Path) -> None:
        """The VecNormalize statistics beside the model (``vecnormalize.pkl``), if any."""
        if self.vec_normalize:
            env.save(str(run_dir / "vecnormalize.pkl"))


def parse_args(cls: type[T], argv: list[str] | None = None, description: str = "") -> T:
    """Fill a dataclass from the command line: ``--field value`` per field.

    The help string of a field is its ``metadata["help"]`` (``metadata["choices"]``, if
    given, are the allowed values); booleans take ``--flag/--no-flag``.
    """
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        name = "--" + f.name.replace("_", "-")
        default = f.default
        if default is dataclasses.MISSING:
            factory = f.default_factory
            default = factory() if factory is not dataclasses.MISSING else None
        help_text = f.metadata.get("help", "")
        if f.type in (bool, "bool"):
            parser.add_argument(name, action=argparse.BooleanOptionalAction, default=default,
                                help=help_text)
        elif f.type in ("list[str]", list):
            parser.add_argument(name, nargs="*", default=default, help=help_text)
        else:
            kind = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            parser.add_argument(name, type=kind, default=default, help=help_text,
                                choices=f.metadata.get("choices"))
    return cls(**vars(parser.parse_args(argv)))


def command_line(script: str, argv: list[str] | None) -> str:
    """The shell command that reproduces a run: ``python {script} {arguments}``."""
    import shlex
    import sys

    return shlex.join(["python", script, *(sys.argv[1:] if argv is None else argv)])


def run_name(env: str, exp: str, seed: int) -> str:
    """CleanRL's run naming: ``{env}__{exp}__{seed}__{unix time}``."""
    return f"{env}__{exp}__{seed}__{int(time.time())}"


def cost_callback(slots_per_task: int = 1) -> Any:
    """An SB3 callback that sums ``info["cost"]`` over every sub-environment and step.

    The running total is logged as ``safety/violations`` (TensorBoard) and kept in
    ``callback.violations``; ``callback.inside_safety_distance`` counts the steps with the
    mesh inside a safety distance D (``info["min_safety_margin"] < 0``, logged as
    ``safety/inside_safety_distance``); ``safety/interventions`` is the share of steps the
    shield changed the action (when shielded). With ``slots_per_task = N`` (a shared-parameter
    VecEnv, where the N agents of a task all report the task's cost) each task step
    counts once.
    """
    require("stable_baselines3", "train", "the training callbacks")
    from stable_baselines3.common.callbacks import BaseCallback

    class CostCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.violations = 0.0
            self.inside_safety_distance = 0.0
            self.steps = 0
            self.interventions = 0

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                self.violations += float(info.get("cost", 0.0)) / slots_per_task
                if info.get("min_safety_margin", np.inf) < 0.0:
                    self.inside_safety_distance += 1.0 / slots_per_task
                self.steps += 1
                cbf = info.get("cbf")
                if cbf is not None and cbf.get("correction", 0.0) > 1e-9:
                    self.interventions += 1
            self.logger.record("safety/violations", self.violations)
            self.logger.record("safety/inside_safety_distance", self.inside_safety_distance)
            if self.steps:
                self.logger.record("safety/interventions", self.interventions / self.steps)
            return True

    return CostCallback()


def write_summary(path: Path, record: dict[str, Any]) -> None:
    """Write the run's JSON summary (numbers made plain)."""
    def plain(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        if isinstance(x, (np.floating, np.integer)):
            return x.item()
        return x

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plain(record), indent=2))
