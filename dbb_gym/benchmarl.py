"""BenchMARL on the transport team: a task, a violation counter and a torch-only policy export.

BenchMARL (MAPPO, IPPO, MASAC, ... on TorchRL) runs a task from a ``TaskClass``: this
module's :class:`DBBTask` enum (``DBBTask.RANDOM`` the random tasks, ``DBBTask.STATIC``
the paper's static scenario) makes a :class:`~dbb_gym.envs.torchrl_team.TeamTorchRLEnv`
from a config dict (:data:`DEFAULT_TASK_CONFIG`'s keys: the shield, the residual and the
task options)::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from dbb_gym.benchmarl import DBBTask

    task = DBBTask.RANDOM.get_task(config={"shield": "centralised", "residual": "fast"})
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
               model_config=MlpConfig.get_from_yaml(), seed=0,
               config=ExperimentConfig.get_from_yaml()).run()

``agents/train_benchmarl.py`` is the documented run. :class:`SafetyCounter` (a BenchMARL
callback) counts the safety violations of training as ``agents/train_marl.py`` does, once
per task step; :func:`export_policy` writes the trained actor as a torch.export program that
:class:`~dbb_gym.policies.ExportedPolicy` runs with torch alone (the evaluation's
``marl-model`` kind).
BenchMARL pins its TorchRL (1.5.2: ``torchrl<0.12``), so it lives in its own venv
(``make benchmarl-setup``); the exported policy does not need it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym import _validation as check
from dbb_gym._extras import require

#: The task config's keys and defaults (``DBBTask.X.get_task(config=...)`` overrides them).
DEFAULT_TASK_CONFIG: dict[str, Any] = {
    "shield": "centralised",      # none, centralised or decentralised (per gripper)
    "residual": "fast",           # none, or the decentralised nominal gains corrected
    "residual_scale": 0.5,
    "residual_fade": 1.0,
    "residual_space": "action",
    "agent_id": True,
    "difficulty": 0.5,            # the random tasks' difficulty (RANDOM)
    "control_dt": 0.05,
    "max_episode_seconds": 0.0,   # 0: the scenario's duration
    "time_feature": "episode",
    "agent_sensing": "own",       # own gripper's detections, or the team's (shared)
}


def task_config(config: dict[str, Any] | None) -> dict[str, Any]:
    """``config`` over :data:`DEFAULT_TASK_CONFIG`; an unknown key raises, naming the known."""
    config = dict(config or {})
    unknown = sorted(set(config) - set(DEFAULT_TASK_CONFIG))
    if unknown:
        raise ValueError(f"unknown task config key(s) {unknown}; the keys are "
                         f"{sorted(DEFAULT_TASK_CONFIG)}")
    return {**DEFAULT_TASK_CONFIG, **config}


def make_team_env(name: str, config: dict[str, Any], num_envs: int, seed: int | None,
                  device: Any = "cpu") -> Any:
    """The :class:`~dbb_gym.envs.torchrl_team.TeamTorchRLEnv` of task ``name`` (RANDOM, STATIC)."""
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.envs.torchrl_team import TeamTorchRLEnv
    from dbb_gym.training import TaskOptions

    c = task_config(config)
    name = check.one_of("task", name.upper(), ("RANDOM", "STATIC"))
    scenario: Any = (RandomScenarioGenerator(difficulty=c["difficulty"])
                     if name == "RANDOM" else "static")
    task_args = TaskOptions(control_dt=c["control_dt"],  # as the SB3 training scripts'
                            max_episode_seconds=c["max_episode_seconds"],
                            time_feature=c["time_feature"],
                            agent_sensing=c["agent_sensing"]).task_kwargs()
    return TeamTorchRLEnv(
        num_envs, seed=seed, shield=c["shield"], residual=c["residual"],
        residual_scale=c["residual_scale"], residual_fade=c["residual_fade"],
        residual_space=c["residual_space"], agent_id=c["agent_id"], device=device,
        scenario=scenario, **task_args)


require("benchmarl", "benchmarl", "dbb_gym.benchmarl")
import torch  # noqa: E402
from benchmarl.environments.common import Task, TaskClass  # noqa: E402
from benchmarl.experiment.callback import Callback  # noqa: E402


class DBBTaskClass(TaskClass):
    """BenchMARL's view of the transport team (:mod:`dbb_gym.benchmarl`)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], Any]:
        """A maker of the task's :class:`~dbb_gym.envs.torchrl_team.TeamTorchRLEnv`."""
        if not continuous_actions:
            raise ValueError("the transport task has continuous actions only")
        name, config = self.name, task_config(self.config)
        return lambda: make_team_env(name, config, num_envs, seed, device)

    def supports_continuous_actions(self) -> bool:
        """True: the grippers' accelerations."""
        return True

    def supports_discrete_actions(self) -> bool:
        """False."""
        return False

    def has_render(self, env: Any) -> bool:
        """False: render the PettingZoo env (``dbb_gym.parallel_env``) instead."""
        return False

    def max_steps(self, env: Any) -> int:
        """An evaluation rollout's length: the episode cap, else the longest random task (240 s)."""
        config = task_config(self.config)
        seconds = config["max_episode_seconds"] or 240.0
        return int(round(seconds / config["control_dt"]))

    def group_map(self, env: Any) -> dict[str, list[str]]:
        """``{"agents": ["gripper_0", ...]}``."""
        return dict(_team(env).group_map)

    def observation_spec(self, env: Any) -> Any:
        """The agents' observation (the env's observation spec without the info)."""
        spec = env.full_observation_spec_unbatched.clone()
        del spec[("agents", "info")]
        return spec

    def info_spec(self, env: Any) -> Any:
        """``("agents", "info")``: the task's cost, clearance, success and intervention."""
        spec = env.full_observation_spec_unbatched.clone()
        del spec[("agents", "observation")]
        return spec

    def state_spec(self, env: Any) -> Any:
        """None: MAPPO's centralised critic reads every gripper's observation."""
        return None

    def action_mask_spec(self, env: Any) -> Any:
        """None: every action is allowed (the shield filters, it does not mask)."""
        return None

    def action_spec(self, env: Any) -> Any:
        """``("agents", "action")`` in [-1, 1]."""
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        """``"dbb_gym"``."""
        return "dbb_gym"

    @staticmethod
    def log_info(batch: Any) -> dict[str, float]:
        """Per collected batch: the task steps with a violation and the success share."""
        info = batch.get(("next", "agents", "info"))
        return {"collection/safety/violation_steps": float(
                    (info.get("cost")[..., 0, 0] > 0).sum()),
                "collection/safety/interventions": float(
                    info.get("intervened")[..., 0, 0].mean())}


class DBBTask(Task):
    """The transport tasks BenchMARL can run (configs from :func:`task_config`)."""

    RANDOM = None
    STATIC = None

    @staticmethod
    def associated_class() -> type[TaskClass]:
        """:class:`DBBTaskClass`."""
        return DBBTaskClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with :data:`DEFAULT_TASK_CONFIG` (or the YAML file at ``path``)."""
        if path is None:
            return self.get_task(config={})
        import yaml

        return self.get_task(config=yaml.safe_load(Path(path).read_text()) or {})


def _team(env: Any) -> Any:
    """The :class:`TeamTorchRLEnv` under TorchRL's transforms."""
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


class SafetyCounter(Callback):
    """Training's safety violations, counted per task step (BenchMARL callback).

    ``violations`` (the task steps with ``cost > 0``), ``violating_episodes`` (finished
    episodes with any), ``episodes``, ``steps`` (task steps) and ``interventions`` (steps
    the shield changed the joint action), as ``agents/train_marl.py`` reports them.
    """

    def __init__(self) -> None:
        super().__init__()
        self.violations = self.violating_episodes = self.episodes = 0
        self.steps = self.interventions = 0
        self._running: np.ndarray | None = None

    def on_batch_collected(self, batch: Any) -> None:
        """Count a collected batch (``(B, T)`` task steps)."""
        info = batch.get(("next", "agents", "info"))
        cost = info.get("cost")[..., 0, 0].cpu().numpy() > 0  # (B, T): one per task
        intervened = info.get("intervened")[..., 0, 0].cpu().numpy() > 0
        done = batch.get(("next", "done"))[..., 0].cpu().numpy()
        cost, done = np.atleast_2d(cost), np.atleast_2d(done)
        if self._running is None:
            self._running = np.zeros(len(cost), bool)
        self.violations += int(cost.sum())
        self.steps += int(cost.size)
        self.interventions += int(intervened.sum())
        for t in range(cost.shape[1]):
            self._running |= cost[:, t]
            self.episodes += int(done[:, t].sum())
            self.violating_episodes += int((self._running & done[:, t]).sum())
            self._running &= ~done[:, t]

    def summary(self) -> dict[str, Any]:
        """The counts as ``summary.json`` holds them."""
        return {"safety_violations": self.violations,
                "violating_episodes": self.violating_episodes,
                "episodes": self.episodes, "task_steps": self.steps,
                "shield_interventions": self.interventions / max(self.steps, 1)}


class _Actor(torch.nn.Module):
    """Observations to the Tanh-Normal's deterministic action (:func:`export_policy`)."""

    def __init__(self, net: torch.nn.Module, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.low: torch.Tensor
        self.high: torch.Tensor
        self.register_buffer("low", low.detach().clone().float())
        self.register_buffer("high", high.detach().clone().float())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        loc = self.net(observation).chunk(2, -1)[0]  # NormalParamExtractor: (loc, scale)
        return self.low + (self.high - self.low) * (torch.tanh(loc) + 1.0) / 2.0


def export_policy(experiment: Any, path: Path) -> Path:
    """Write ``experiment``'s deterministic actor as a torch.export program, for torch alone.

    The actor is BenchMARL's shared-parameter MLP followed by its Tanh-Normal head; run
    deterministically (``ExplorationType.DETERMINISTIC``, as BenchMARL evaluates) the head
    gives ``tanh`` of the Gaussian's mean, mapped onto the action bounds. The file maps
    observations ``(M, dim)`` to actions ``(M, action_dim)``, one gripper per row
    (:class:`~dbb_gym.policies.ExportedPolicy`); ``tests/test_benchmarl.py`` checks it
    against the live policy.
    """
    policy = experiment.group_policies["agents"]
    nets = [m for m in policy.modules() if type(m).__name__ == "MultiAgentMLP"]
    if len(nets) != 1 or not nets[0].share_params or nets[0].centralized:
        raise ValueError("export_policy needs a decentralised actor with shared "
                         "parameters (BenchMARL's share_policy_params, MLP model)")
    spec = experiment.action_spec["agents", "action"]
    low, high = spec.space.low.reshape(-1, spec.shape[-1])[0], \
        spec.space.high.reshape(-1, spec.shape[-1])[0]
    actor = _Actor(nets[0].get_stateful_net(copy=True), low, high).eval()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dim = experiment.observation_spec["agents", "observation"].shape[-1]
    program = torch.export.export(actor, (torch.zeros(2, dim),),
                                  dynamic_shapes=({0: torch.export.Dim("rows")},))
    torch.export.save(program, str(path))
    return path
