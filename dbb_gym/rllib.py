"""Ray RLlib: the environments for env runners anywhere, a violation counter, policies back.

Needs the ``rllib`` extra (``pip install -e ".[rllib]"``; it pins gymnasium as RLlib
does). :func:`register` registers two env creators under plain names; Ray ships them to
every env runner, local or remote, so a worker never has to import ``dbb_gym`` for
Gymnasium's registry (the id ``"dbb_gym/DeformableTransport-v0"`` fails in a remote
worker that has not imported the package; ``"dbb_gym:dbb_gym/DeformableTransport-v0"``
also works). ``env_config`` holds the task arguments
(:class:`~dbb_gym.engine.config.TaskConfig`) plus:

| key | meaning |
|---|---|
| ``shield`` | filter the actions with the CBF-QP, inside each env runner (default False) |
| ``deadlock`` | the shield's deadlock resolution (default off) |
| ``difficulty`` | with ``scenario="random"``: the generator's difficulty |
| ``agent_id`` | PettingZoo env: the agent's one-hot in its observation (default True) |

:func:`restore` rebuilds a trained algorithm in any process (it registers the envs first);
:class:`RLlibPolicy` loads a checkpoint's RLModule(s) alone and answers ``predict(obs)``
like an SB3 model, for ``agents/evaluate.py`` (no Ray runtime needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym._extras import require

#: The single-agent env's name in Ray's registry (the Gymnasium env, ``gym.make`` id).
ENV = "dbb_gym_transport"
#: The PettingZoo env's name (one agent per gripper, RLlib's ``ParallelPettingZooEnv``).
PARALLEL_ENV = "dbb_gym_transport_parallel"
#: ``--policies``: one policy for all grippers, or one each.
POLICY_LAYOUTS = ("shared", "per-gripper")
#: The shared policy's module id.
SHARED = "shared"


def _task_args(config: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split an ``env_config`` into task arguments and this module's own keys."""
    task = dict(config)
    own: dict[str, Any] = {key: task.pop(key) for key in
                           ("shield", "deadlock", "difficulty", "agent_id") if key in task}
    if task.get("scenario", "static") == "random" and "difficulty" in own:
        from dbb_gym.engine.generator import RandomScenarioGenerator

        task["scenario"] = RandomScenarioGenerator(difficulty=float(own["difficulty"]))
    return task, own


def env_creator(config: dict[str, Any]) -> Any:
    """The Gymnasium env of an ``env_config`` (module docstring), shielded if asked."""
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.safety import CBFSafetyFilter

    task, own = _task_args(config)
    env = gym.make(dbb_gym.ENV_ID, **task)
    if own.get("shield"):
        return CBFSafetyFilter(env, deadlock=own.get("deadlock"))
    if own.get("deadlock"):
        raise ValueError("env_config: deadlock needs shield=True")
    return env


def parallel_env_creator(config: dict[str, Any]) -> Any:
    """The PettingZoo env of an ``env_config`` as an RLlib ``MultiAgentEnv``."""
    require("ray", "rllib", "the RLlib multi-agent env")
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from dbb_gym import marl

    task, own = _task_args(config)
    if "max_episode_steps" in task:  # the PettingZoo env's name for the task argument
        task["max_cycles"] = task.pop("max_episode_steps")
    penv = marl.parallel_env(shield=bool(own.get("shield", False)), flat_info=False,
                             deadlock=own.get("deadlock"),
                             agent_id=bool(own.get("agent_id", True)), **task)
    return ParallelPettingZooEnv(penv)


def register() -> None:
    """Register :data:`ENV` and :data:`PARALLEL_ENV` with Ray (the driver; workers inherit)."""
    require("ray", "rllib", "registering the RLlib envs")
    from ray.tune.registry import register_env

    register_env(ENV, env_creator)
    register_env(PARALLEL_ENV, parallel_env_creator)


def restore(checkpoint: str | Path) -> Any:
    """``Algorithm.from_checkpoint`` in any process: starts Ray if needed and registers the envs.

    Restoring rebuilds the env runners, which look the env up by name: a process that did
    not train must register it first, which this does.
    """
    require("ray", "rllib", "restoring RLlib checkpoints")
    import ray
    from ray.rllib.algorithms.algorithm import Algorithm

    if not ray.is_initialized():
        ray.init(include_dashboard=False, log_to_driver=False)
    register()
    return Algorithm.from_checkpoint(str(Path(checkpoint).resolve()))


def shared_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """``policy_mapping_fn`` of one policy for all grippers."""
    return SHARED


def own_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """``policy_mapping_fn`` of one policy per gripper (the module id is the agent's)."""
    return str(agent_id)


def violation_counter() -> type:
    """An ``RLlibCallback`` class summing ``info["cost"]`` and shield interventions.

    Each env runner logs, per env step, the step's cost (1 when the mesh touched an
    obstacle) and whether the shield changed the action; RLlib sums them over the runners
    into ``result["env_runners"]["violations"]`` and ``["interventions"]`` per iteration,
    the same count as the SB3 scripts' ``cost_callback``. In the PettingZoo env every
    agent's info carries the task's cost: it is counted once per step.
    """
    require("ray", "rllib", "the violation counter")
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class ViolationCounter(RLlibCallback):
        def on_episode_step(self, *, episode: Any, metrics_logger: Any = None,
                            **kwargs: Any) -> None:
            info = episode.get_infos(-1)
            if info and isinstance(next(iter(info.values())), dict):  # multi-agent
                info = next(iter(info.values()))
            if not info or metrics_logger is None:
                return
            cbf = info.get("cbf") or {}
            metrics_logger.log_value("violations", float(info.get("cost", 0.0)),
                                     reduce="sum", clear_on_reduce=True)
            metrics_logger.log_value("interventions",
                                     float(cbf.get("correction", 0.0) > 1e-9),
                                     reduce="sum", clear_on_reduce=True)

    return ViolationCounter


def module_path(checkpoint: str | Path, module_id: str) -> Path:
    """Where an algorithm checkpoint keeps one RLModule."""
    return Path(checkpoint) / "learner_group" / "learner" / "rl_module" / module_id


class RLlibPolicy:
    """The RLModule(s) of an RLlib checkpoint, answering ``predict`` like an SB3 model.

    Args:
        checkpoint: the folder ``Algorithm.save_to_path`` wrote.
        module_id: the module to load for :meth:`predict`; for multi-agent checkpoints
            :meth:`for_agent` picks each agent's (its own, else the shared one).
    """

    def __init__(self, checkpoint: str | Path, module_id: str | None = None) -> None:
        require("ray", "rllib", "loading RLlib checkpoints")
        import torch

        self.checkpoint = Path(checkpoint)
        root = self.checkpoint / "learner_group" / "learner" / "rl_module"
        if not root.is_dir():
            raise ValueError(f"checkpoint {str(checkpoint)!r} has no RLModules "
                             f"({root} is missing): pass the folder Algorithm.save_to_path "
                             "wrote")
        self.module_ids = sorted(p.name for p in root.iterdir() if p.is_dir())
        self._modules: dict[str, Any] = {}
        self._torch = torch
        self.module_id = module_id or ("default_policy" if "default_policy" in self.module_ids
                                       else self.module_ids[0])

    def _module(self, module_id: str) -> Any:
        if module_id not in self._modules:
            from ray.rllib.core.rl_module.rl_module import RLModule

            self._modules[module_id] = RLModule.from_checkpoint(
                module_path(self.checkpoint, module_id))
        return self._modules[module_id]

    def for_agent(self, agent: str) -> RLlibPolicy:
        """The policy of one agent: its own module, else the shared one."""
        chosen = agent if agent in self.module_ids else SHARED
        if chosen not in self.module_ids:
            raise ValueError(f"checkpoint has modules {self.module_ids}, none for {agent!r}")
        view = RLlibPolicy.__new__(RLlibPolicy)
        view.__dict__.update(self.__dict__)
        view.module_id = chosen
        return view

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """The action for one observation (the distribution's mode if deterministic)."""
        torch = self._torch
        module = self._module(self.module_id)
        obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)[None])
        with torch.no_grad():
            out = module.forward_inference({"obs": obs})
            dist = module.get_inference_action_dist_cls().from_logits(
                out["action_dist_inputs"])
            action = (dist.to_deterministic() if deterministic else dist).sample()
        return np.clip(action.numpy()[0], -1.0, 1.0).astype(np.float32), None
