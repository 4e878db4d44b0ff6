"""What the training scripts in ``agents/`` share.

Argument parsing from dataclasses, the task and learner options both scripts take, run
names, a safety-violation counter and the run summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections import deque
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from dbb_gym._arguments import HelpFormatter, plain_text
from dbb_gym._arguments import description as describe
from dbb_gym._extras import require
from dbb_gym.cbf.filter import INTERVENTION_THRESHOLD
from dbb_gym.engine.config import SENSING

T = TypeVar("T")

#: The shipped learned policies' recipe (``agents/train.py`` and ``agents/train_marl.py``
#: arguments besides the budget and seed; ``--recipe residual``): PPO correcting the fast
#: nominal controller under the shield, its correction faded out within 1 m of the
#: target, on the scenario's whole duration (docs/learning.md, "Learning under the shield").
RESIDUAL_RECIPE = ("--shield", "--residual", "fast", "--residual-scale", "0.5",
                   "--residual-fade", "1.0", "--log-std-init", "-0.5", "--gamma", "0.995",
                   "--vec-normalize", "--learning-rate", "1e-4")
#: ``--recipe NAME``: these arguments come first, so that any given after override them.
RECIPES = {"none": (), "residual": RESIDUAL_RECIPE}


@dataclasses.dataclass
class TaskOptions:
    """Task options of both training scripts (horizon, control period, observation, reward)."""

    control_dt: float = dataclasses.field(default=0.05, metadata={"help": "control period (s)"})
    max_episode_seconds: float = dataclasses.field(default=0.0, metadata={
        "help": "episode cap (s); 0: the scenario's duration, the horizon of the evaluation"})
    time_feature: str = dataclasses.field(default="episode", metadata={
        "help": "the observation's elapsed time over the scenario's duration, over the "
                "episode's own limit, or none (TaskConfig.time_feature)",
        "choices": ("scenario", "episode", "none")})
    reward_precision: float = dataclasses.field(default=0.0, metadata={
        "help": "weight of the per-step precision bonus (RewardWeights.precision)"})
    reward_correction: float = dataclasses.field(default=0.0, metadata={
        "help": "weight of the shield-correction penalty (RewardWeights.correction)"})
    observe_correction: bool = dataclasses.field(default=False, metadata={
        "help": "the shield's last correction in the observation "
                "(TaskConfig.observe_correction)"})
    agent_sensing: str = dataclasses.field(default="own", metadata={
        "help": "per-gripper agents' obstacle slots: from their own gripper's sensing "
                "range, or from the team's (broadcast detections; TaskConfig.agent_sensing)",
        "choices": SENSING})

    def task_kwargs(self) -> dict[str, Any]:
        """These options as task arguments (``TaskConfig``)."""
        if self.max_episode_seconds < 0 or self.max_episode_seconds != self.max_episode_seconds:
            raise ValueError("max_episode_seconds must be >= 0 (0: the scenario's duration), "
                             f"got {self.max_episode_seconds}")
        steps = int(round(self.max_episode_seconds / self.control_dt))
        return {"control_dt": self.control_dt,
                "max_episode_steps": max(steps, 1) if self.max_episode_seconds else None,
                "time_feature": self.time_feature,
                "observe_correction": self.observe_correction,
                "agent_sensing": self.agent_sensing,
                "reward_weights": {"precision": self.reward_precision,
                                   "correction": self.reward_correction}}


@dataclasses.dataclass
class ResidualOptions:
    """Residual policies in both training scripts (:mod:`dbb_gym.envs.residual`)."""

    residual: str = dataclasses.field(default="none", metadata={
        "help": "none, or the nominal gains the policy corrects (centralised or, in "
                "train_marl.py, decentralised)", "choices": ("none", "fast", "paper")})
    residual_scale: float = dataclasses.field(default=0.3, metadata={
        "help": "weight of the policy's action in residual mode"})
    residual_fade: float = dataclasses.field(default=0.0, metadata={
        "help": "residual mode: no correction within this centre error (m), full from "
                "twice it; 0: everywhere"})
    residual_space: str = dataclasses.field(default="action", metadata={
        "help": "residual mode: the policy corrects its own action, or (train_marl.py) "
                "each gripper the box input of its row of eq. (9)",
        "choices": ("action", "box")})

    def residual_env(self, venv: Any) -> Any:
        """``venv`` (an SB3 VecEnv) with the residual wrapper when asked for, else itself."""
        if self.residual == "none":
            return venv
        from dbb_gym.envs.sb3 import ResidualVecEnv

        return ResidualVecEnv(venv, gains=self.residual, scale=self.residual_scale,
                              fade=self.residual_fade, space=self.residual_space)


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
    recipe: str = dataclasses.field(default="none", metadata={
        "help": "a documented set of these options (dbb_gym.training.RECIPES); arguments "
                "given besides it override it", "choices": tuple(RECIPES)})
    vec_normalize: bool = dataclasses.field(default=False, metadata={
        "help": "normalise observations and rewards (VecNormalize; its statistics are "
                "saved as vecnormalize.pkl and used by agents/evaluate.py)"})
    train_on_applied: bool = dataclasses.field(default=False, metadata={
        "help": "PPO learns from the applied (safe) action instead of the proposed one "
                "(applied_action_callback)"})

    def callbacks(self) -> list[Any]:
        """The learner's own callbacks (:func:`applied_action_callback` when asked for)."""
        return [applied_action_callback()] if self.train_on_applied else []

    def rollout_steps(self, slots: int) -> int:
        """PPO's ``n_steps`` for a VecEnv of ``slots`` environments."""
        return self.n_steps or max(64, 2048 // slots)

    def ppo_kwargs(self, slots: int) -> dict[str, Any]:
        """These options as ``stable_baselines3.PPO`` arguments, for ``slots`` environments."""
        return {"n_steps": self.rollout_steps(slots), "batch_size": self.batch_size,
                "gamma": self.gamma, "ent_coef": self.ent_coef,
                "policy_kwargs": {"log_std_init": self.log_std_init}}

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


@dataclasses.dataclass
class LagrangianOptions:
    """PPO-Lagrangian (:class:`dbb_gym.lagrangian.PPOLagrangian`) in ``agents/train.py``."""

    lagrangian: bool = dataclasses.field(default=False, metadata={
        "help": "PPO-Lagrangian: a cost critic and a multiplier on the episode cost "
                "(dbb_gym.lagrangian)"})
    cost_limit: float = dataclasses.field(default=0.0, metadata={
        "help": "PPO-Lagrangian: the allowed mean episode cost (sum of the step costs)"})
    multiplier_lr: float = dataclasses.field(default=0.035, metadata={
        "help": "PPO-Lagrangian: the multiplier's step size"})
    multiplier_init: float = dataclasses.field(default=0.0, metadata={
        "help": "PPO-Lagrangian: the multiplier at the start"})
    cost_terms: list[str] = dataclasses.field(default_factory=list, metadata={
        "help": "PPO-Lagrangian: the info['costs'] terms summed into the step cost "
                "(collision inside_d overstretch fold); default: info['cost'] (collision)"})

    def lagrangian_kwargs(self) -> dict[str, Any]:
        """These options as :class:`~dbb_gym.lagrangian.PPOLagrangian` arguments."""
        return {"cost_limit": self.cost_limit, "multiplier_lr": self.multiplier_lr,
                "multiplier_init": self.multiplier_init, "cost_terms": tuple(self.cost_terms)}


def parse_args(cls: type[T], argv: list[str] | None = None, description: str = "",
               prog: str | None = None) -> T:
    """Fill a dataclass from the command line: ``--field value`` per field.

    The help string of a field is its ``metadata["help"]`` (``metadata["choices"]``, if
    given, are the allowed values; ``metadata["type"]``, an argument type of
    :mod:`dbb_gym._arguments`, checks each value, e.g. that a path exists, before any work
    starts); booleans take ``--flag/--no-flag``. ``--recipe NAME`` (:data:`RECIPES`) puts
    that recipe's arguments before the others. The description is printed as written, reST
    markup removed.
    """
    argv = with_recipe(argv)
    parser = argparse.ArgumentParser(prog=prog, description=describe(description),
                                     formatter_class=HelpFormatter)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        name = "--" + f.name.replace("_", "-")
        default = f.default
        if default is dataclasses.MISSING:
            factory = f.default_factory
            default = factory() if factory is not dataclasses.MISSING else None
        help_text = plain_text(f.metadata.get("help", ""))
        check = f.metadata.get("type")
        if f.type in (bool, "bool"):
            parser.add_argument(name, action=argparse.BooleanOptionalAction, default=default,
                                help=help_text)
        elif f.type in ("list[str]", list):
            parser.add_argument(name, nargs="*", default=default, help=help_text,
                                type=check or str)
        elif f.type == "list[int]":
            parser.add_argument(name, nargs="*", type=check or int, default=default,
                                help=help_text, choices=f.metadata.get("choices"))
        else:
            kind = check or {"int": int, "float": float, "str": str}.get(str(f.type), str)
            parser.add_argument(name, type=kind, default=default, help=help_text,
                                choices=f.metadata.get("choices"))
    return cls(**vars(parser.parse_args(argv)))


def trap_share(text: str) -> float | None:
    """``--traps``: a share in [0, 1], or ``"default"`` (the generator's: ``None``)."""
    if text == "default":
        return None
    try:
        share = float(text)
    except ValueError:
        share = float("nan")
    if not 0.0 <= share <= 1.0:
        raise SystemExit(f"--traps must be 'default' or a share in [0, 1], got {text!r}")
    return share


#: The ``--traps`` option of both training scripts.
TRAPS_HELP = ("share of the random tasks that are traps, in [0, 1] (RandomScenarioGenerator."
              "traps); 'default': the generator's (none below difficulty 0.75)")


def with_recipe(argv: list[str] | None) -> list[str]:
    """``argv`` (default: the command line) with a ``--recipe NAME`` expanded in front."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    for i, arg in enumerate(args):
        name = arg.split("=", 1)[1] if arg.startswith("--recipe=") else \
            (args[i + 1] if arg == "--recipe" and i + 1 < len(args) else None)
        if name is not None:
            if name not in RECIPES:
                raise SystemExit(f"--recipe must be one of {sorted(RECIPES)}, got {name!r}")
            return [*RECIPES[name], *args]
    return args


def command_line(script: str, argv: list[str] | None) -> str:
    """The shell command that reproduces a run: ``python {script} {arguments}``."""
    import shlex
    import sys

    return shlex.join(["python", script, *(sys.argv[1:] if argv is None else argv)])


def run_name(env: str, exp: str, seed: int) -> str:
    """CleanRL's run naming: ``{env}__{exp}__{seed}__{unix time}``."""
    return f"{env}__{exp}__{seed}__{int(time.time())}"


def run_parts(name: str) -> tuple[str, str] | None:
    """``(exp, seed)`` of a :func:`run_name`, or None for a name not made by it."""
    parts = name.split("__")
    return (parts[1], parts[2]) if len(parts) == 4 else None


def cost_callback(slots_per_task: int = 1) -> Any:
    """An SB3 callback that sums ``info["cost"]`` over every sub-environment and step.

    The running total is logged as ``safety/violations`` (TensorBoard) and kept in
    ``callback.violations``; ``callback.violating_episodes`` counts the finished episodes
    with a cost, and ``safety/episode_cost`` is the mean cost of the last 100 finished
    episodes; ``callback.inside_safety_distance`` counts the steps with the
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
            self.violating_episodes = 0.0
            self.episodes = 0.0
            self._running: np.ndarray | None = None
            self._finished: deque[float] = deque(maxlen=100)

        def _on_step(self) -> bool:
            infos = self.locals.get("infos", [])
            dones = self.locals.get("dones", np.zeros(len(infos), bool))
            if self._running is None:
                self._running = np.zeros(len(infos))
            for k, info in enumerate(infos):
                cost = float(info.get("cost", 0.0))
                self.violations += cost / slots_per_task
                self._running[k] += cost
                if dones[k]:
                    self.episodes += 1.0 / slots_per_task
                    self.violating_episodes += float(self._running[k] > 0) / slots_per_task
                    self._finished.append(float(self._running[k]))
                    self._running[k] = 0.0
                if info.get("min_safety_margin", np.inf) < 0.0:
                    self.inside_safety_distance += 1.0 / slots_per_task
                self.steps += 1
                cbf = info.get("cbf")
                if cbf is not None and cbf.get("correction", 0.0) > INTERVENTION_THRESHOLD:
                    self.interventions += 1
            self.logger.record("safety/violations", self.violations)
            if self._finished:
                self.logger.record("safety/episode_cost", float(np.mean(self._finished)))
            self.logger.record("safety/inside_safety_distance", self.inside_safety_distance)
            if self.steps:
                self.logger.record("safety/interventions", self.interventions / self.steps)
            return True

    return CostCallback()


def team_metrics_callback(num_agents: int) -> Any:
    """An SB3 callback of per-agent and team metrics for a shared-parameter VecEnv.

    Slots are ``(task, agent)`` pairs in task-major order
    (:class:`~dbb_gym.envs.shared_vec_env.SharedParameterVecEnv`). Per agent ``i``
    (TensorBoard ``agents/i/...``): the mean norm of its policy action, the share of its
    steps with a saturated component (``|a| >= 0.99``), the share the shield changed its
    gripper's action (``info["shield_correction"]``) and the mean norm of that change. Per
    team (``team/...``): the success rate, the mean cost and the mean length (steps) of the
    last 100 finished episodes. :meth:`summary` returns them for the run's summary.
    """
    require("stable_baselines3", "train", "the training callbacks")
    from stable_baselines3.common.callbacks import BaseCallback

    n = int(num_agents)
    if n < 1:
        raise ValueError(f"num_agents must be >= 1, got {num_agents!r}")

    class TeamMetricsCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.steps = np.zeros(n)
            self.action_norm = np.zeros(n)
            self.saturated = np.zeros(n)
            self.intervened = np.zeros(n)
            self.correction = np.zeros(n)
            self.episodes = 0
            self._cost = self._length = np.zeros(0)  # per task, sized at the first step
            self._finished: deque[tuple[float, float, float]] = deque(maxlen=100)
            self._all = np.zeros(3)  # success, cost, length summed over every episode

        def _on_step(self) -> bool:
            infos = self.locals.get("infos", [])
            if not infos:
                return True
            actions = np.asarray(self.locals.get("clipped_actions",
                                                 self.locals.get("actions")), float)
            actions = actions.reshape(len(infos), -1)
            dones = np.asarray(self.locals.get("dones", np.zeros(len(infos), bool)))
            tasks = len(infos) // n
            if self._cost.shape[0] != tasks:
                self._cost, self._length = np.zeros(tasks), np.zeros(tasks)
            agent = np.arange(len(infos)) % n
            norm = np.linalg.norm(actions, axis=1)
            change = np.array([np.linalg.norm(info.get("shield_correction", 0.0))
                               for info in infos])
            np.add.at(self.steps, agent, 1.0)
            np.add.at(self.action_norm, agent, norm)
            np.add.at(self.saturated, agent, (np.abs(actions) >= 0.99).any(axis=1))
            np.add.at(self.intervened, agent, change > INTERVENTION_THRESHOLD)
            np.add.at(self.correction, agent, change)
            for b in range(tasks):  # the team's episode: its first slot's report
                info = infos[b * n]
                self._cost[b] += float(info.get("cost", 0.0))
                self._length[b] += 1
                if dones[b * n]:
                    record = (float(bool(info.get("is_success", False))),
                              float(self._cost[b]), float(self._length[b]))
                    self._finished.append(record)
                    self._all += record
                    self.episodes += 1
                    self._cost[b] = self._length[b] = 0.0
            for key, value in self._agent_means().items():
                for i in range(n):
                    self.logger.record(f"agents/{i}/{key}", float(value[i]))
            if self._finished:
                success, cost, length = np.mean(self._finished, axis=0)
                self.logger.record("team/success_rate", float(success))
                self.logger.record("team/episode_cost", float(cost))
                self.logger.record("team/episode_steps", float(length))
            return True

        def _agent_means(self) -> dict[str, np.ndarray]:
            steps = np.maximum(self.steps, 1.0)
            return {"action_norm": self.action_norm / steps,
                    "saturation": self.saturated / steps,
                    "interventions": self.intervened / steps,
                    "correction": self.correction / steps}

        def summary(self) -> dict[str, Any]:
            """Per-agent means over the run and team means over its finished episodes."""
            means = self._agent_means()
            agents = [{"agent": i, "steps": int(self.steps[i]),
                       **{k: float(v[i]) for k, v in means.items()}} for i in range(n)]
            episodes = max(self.episodes, 1)
            success, cost, length = self._all / episodes
            team = {"episodes": self.episodes, "success_rate": float(success),
                    "mean_episode_cost": float(cost), "mean_episode_steps": float(length)}
            return {"agents": agents, "team": team}

    return TeamMetricsCallback()


def applied_action_callback() -> Any:
    """An SB3 callback that makes PPO learn from the action the environment applied.

    After each step it replaces, in the rollout about to be stored, the sampled action by
    ``info["applied_action"]`` (the shield's safe action, in the policy's action space)
    and its log-probability by the current policy's log-probability of that action, so
    that the PPO ratio and advantage refer to what was executed. The policy does not change
    during a rollout, so this is the log-probability a behaviour policy would have given.
    """
    require("stable_baselines3", "train", "the training callbacks")
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    class AppliedActionCallback(BaseCallback):
        def _on_step(self) -> bool:
            infos = self.locals["infos"]
            actions, log_probs = self.locals["actions"], self.locals["log_probs"]
            if any("applied_action" not in info for info in infos):
                raise KeyError("train_on_applied needs info['applied_action'] from every "
                               "environment (a dbb_gym env, or a wrapper that maps it)")
            applied = np.stack([np.asarray(info["applied_action"], dtype=actions.dtype)
                                for info in infos]).reshape(actions.shape)
            actions[...] = applied  # the array the rollout buffer stores next
            policy: Any = self.model.policy
            with torch.no_grad():
                _, new_log_prob, _ = policy.evaluate_actions(  # the rollout's observation
                    self.locals["obs_tensor"], torch.as_tensor(applied, device=policy.device))
            log_probs.copy_(new_log_prob.reshape(log_probs.shape))
            return True

    return AppliedActionCallback()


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
