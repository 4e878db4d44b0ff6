"""The transport team as one batched TorchRL env (the multi-agent layout BenchMARL reads).

:class:`TeamTorchRLEnv` steps B tasks at once (the engine of the native vector env, through
:class:`~dbb_gym.envs.shared_vec_env.SharedParameterVecEnv`) and lays them out as TorchRL's
multi-agent envs do (VMAS, ``PettingZooWrapper``): ``batch_size = (B,)``, one group
``"agents"`` of the N grippers with ``("agents", "observation")`` ``(B, N, dim)``,
``("agents", "action")`` ``(B, N, 2)`` in ``[-1, 1]`` (5 with ``residual_space="box"``),
``("agents", "reward")`` ``(B, N, 1)`` (the team reward, the same for every gripper) and
``("agents", "info")`` with each task's ``cost``, ``min_clearance``, ``is_success`` and
``intervened`` (the shield changed the joint action). ``done`` / ``terminated`` /
``truncated`` are the task's, ``(B, 1)``.

A task that ends is reset at once inside the batch: the step returns its last observation
(so a truncated episode's value is bootstrapped from it) and the next ``reset`` with a
``"_reset"`` mask hands out the new episode's, as TorchRL's collectors expect. Residual
control (``residual="fast"``) is :class:`~dbb_gym.envs.sb3.ResidualVecEnv`'s: each gripper's
action corrects the decentralised nominal controller's. Needs the ``torchrl`` and
``train`` extras (``benchmarl`` installs both).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.spaces import Box

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.cbf.filter import INTERVENTION_THRESHOLD

require("torchrl", "torchrl", "TeamTorchRLEnv")
import torch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

#: The per-task values of ``("agents", "info")`` (float32, one per gripper).
INFO_KEYS = ("cost", "min_clearance", "is_success", "intervened")

GROUP = "agents"


class TeamTorchRLEnv(EnvBase):
    """B transport tasks as one TorchRL multi-agent env (module docstring).

    Args:
        num_tasks: B, the batch size.
        seed: task b is seeded ``seed + b`` at the first reset (None: fresh entropy).
        shield: ``"none"``, ``"centralised"`` (one CBF-QP per task) or
            ``"decentralised"`` (one QP per gripper).
        residual: ``"none"``, or the nominal gains each gripper's action corrects
            (``"fast"``, ``"paper"``).
        residual_scale: the correction's weight (:class:`~dbb_gym.envs.sb3.ResidualVecEnv`).
        residual_fade: no correction within this centre error (m), full from twice it.
        residual_space: ``"action"`` or ``"box"`` (a correction of the box input).
        agent_id: append each gripper's one-hot to its observation.
        device: the TensorDicts' device.
        **task_args: the task arguments (``scenario``, ``control_dt``,
            ``max_episode_steps``, ...), as for :class:`~dbb_gym.engine.config.TaskConfig`.
    """

    def __init__(self, num_tasks: int = 4, seed: int | None = None, shield: str = "none",
                 residual: str = "none", residual_scale: float = 0.3,
                 residual_fade: float = 0.0, residual_space: str = "action",
                 agent_id: bool = True, device: Any = "cpu", **task_args: Any) -> None:
        from dbb_gym.envs.parallel_env import agent_names
        from dbb_gym.envs.sb3 import ResidualVecEnv
        from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

        num_tasks = check.integer_at_least("num_tasks", num_tasks, 1)
        shield = check.one_of("shield", shield, ("none", "centralised", "decentralised"))
        residual = check.one_of("residual", residual, ("none", "fast", "paper"))
        super().__init__(batch_size=torch.Size([num_tasks]), device=device)
        self.slots = SharedParameterVecEnv(
            num_tasks, seed=seed, shield=shield != "none", agent_id=agent_id,
            shield_mode="centralised" if shield == "none" else shield, **task_args)
        self.venv: Any = self.slots if residual == "none" else ResidualVecEnv(
            self.slots, gains=residual, scale=residual_scale, fade=residual_fade,
            space=residual_space)
        self.num_tasks, self.num_agents = num_tasks, self.slots.num_agents
        self.group_map = {GROUP: agent_names(self.num_agents)}
        obs_space, act_space = self.venv.observation_space, self.venv.action_space
        assert isinstance(obs_space, Box) and isinstance(act_space, Box)
        b, n = num_tasks, self.num_agents
        self.observation_spec = Composite({GROUP: Composite({
            "observation": Bounded(float(obs_space.low.min()), float(obs_space.high.max()),
                                   (b, n, *obs_space.shape), device=device,
                                   dtype=torch.float32),
            "info": Composite({key: Unbounded((b, n, 1), device=device)
                               for key in INFO_KEYS}, shape=(b, n), device=device),
        }, shape=(b, n), device=device)}, shape=(b,), device=device)
        self.action_spec = Composite({GROUP: Composite({
            "action": Bounded(-1.0, 1.0, (b, n, *act_space.shape), device=device,
                              dtype=torch.float32)}, shape=(b, n), device=device)},
            shape=(b,), device=device)
        self.reward_spec = Composite({GROUP: Composite({
            "reward": Unbounded((b, n, 1), device=device)}, shape=(b, n), device=device)},
            shape=(b,), device=device)
        self.done_spec = Composite({
            key: Categorical(2, (b, 1), dtype=torch.bool, device=device)
            for key in ("done", "terminated", "truncated")}, shape=(b,), device=device)
        self._obs: np.ndarray | None = None  # every slot's current observation
        self._fresh = np.zeros(num_tasks, bool)  # the task's episode has not stepped yet

    def _set_seed(self, seed: int | None) -> None:
        self.slots.seed(seed)
        self._obs = None  # the next reset draws every task afresh

    def _agents(self, obs: np.ndarray, info: np.ndarray) -> TensorDict:
        b, n = self.num_tasks, self.num_agents
        return TensorDict({
            "observation": torch.as_tensor(obs.reshape(b, n, -1), dtype=torch.float32,
                                           device=self.device),
            "info": TensorDict({key: torch.as_tensor(
                np.repeat(info[:, k], n).reshape(b, n, 1), dtype=torch.float32,
                device=self.device) for k, key in enumerate(INFO_KEYS)}, batch_size=(b, n)),
        }, batch_size=(b, n), device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any
               ) -> TensorDictBase:
        # A task that ended was reset in the step that ended it (its new episode's
        # observation is in self._obs); a "_reset" mask resets only the others it names.
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if self._obs is None or mask is None:
            self._obs = np.asarray(self.venv.reset(), dtype=np.float32)
            self._fresh[:] = True
        else:
            stale = mask.reshape(-1).cpu().numpy().astype(bool) & ~self._fresh
            if stale.any():
                self._obs = np.asarray(self.slots.reset_tasks(stale), np.float32)
                if self.venv is not self.slots:  # the residual's nominal controller reads it
                    self.venv._obs = self._obs
                self._fresh |= stale
        b = self.num_tasks
        falses = torch.zeros((b, 1), dtype=torch.bool, device=self.device)
        return TensorDict({GROUP: self._agents(self._obs, np.zeros((b, len(INFO_KEYS)))),
                           "done": falses, "terminated": falses.clone(),
                           "truncated": falses.clone()}, batch_size=(b,), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b, n = self.num_tasks, self.num_agents
        action = tensordict.get((GROUP, "action")).detach().cpu().numpy()
        self.venv.step_async(action.reshape(b * n, -1).astype(np.float64))
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = np.asarray(obs, dtype=np.float32)
        done = np.asarray(dones, bool).reshape(b, n)[:, 0]
        self._fresh = done.copy()
        last = self._obs.copy()  # what the step returns: an ended task's last observation
        info = np.zeros((b, len(INFO_KEYS)))
        truncated = np.zeros(b, bool)
        for t in range(b):
            first = infos[t * n]
            cbf = first.get("cbf") or {}
            info[t] = (first["cost"], first["min_clearance"], first["is_success"],
                       float(cbf.get("correction", 0.0)) > INTERVENTION_THRESHOLD)
            if done[t]:
                truncated[t] = first["TimeLimit.truncated"]
                for i in range(n):
                    last[t * n + i] = infos[t * n + i]["terminal_observation"]
        as_bool = {"dtype": torch.bool, "device": self.device}
        return TensorDict({
            GROUP: self._agents(last, info).update({"reward": torch.as_tensor(
                np.asarray(rewards, np.float32).reshape(b, n, 1), device=self.device)}),
            "done": torch.as_tensor(done.reshape(b, 1), **as_bool),
            "terminated": torch.as_tensor((done & ~truncated).reshape(b, 1), **as_bool),
            "truncated": torch.as_tensor(truncated.reshape(b, 1), **as_bool),
        }, batch_size=(b,), device=self.device)
