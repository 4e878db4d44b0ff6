"""Parameter sharing for stable-baselines3: one slot per (environment, agent) pair.

:class:`SharedParameterVecEnv` is an SB3 ``VecEnv`` with ``num_envs = B N``: B transport
tasks stepped as one batch (the engine of the native vector env), each contributing its N
grippers as N slots, so one SB3 policy is trained on every agent's experience
(decentralised execution, shared parameters). Slot ``b N + i`` is agent ``gripper_i`` of
task b; its observation is the PettingZoo agent observation (optionally with the agent's
one-hot), its action that gripper's acceleration, its reward the team reward. Episodes end
for all N slots of a task together and reset in the same step (``terminal_observation``
and ``TimeLimit.truncated`` in the infos, as SB3 expects). It needs neither PettingZoo's
wrappers nor SuperSuit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from dbb_gym.envs.parallel_env import agent_observations
from dbb_gym.envs.task import BOX_FEATURES, OBS_LIMIT, OBSTACLE_FEATURES, TaskBatch, select
from dbb_gym.safety.wrappers import RESIDUAL_MODES, build_filter


class SharedParameterVecEnv(VecEnv):
    """B tasks x N agents as B N SB3 slots (module docstring).

    Args:
        num_tasks: B.
        seed: task b is seeded ``seed + b`` at the first reset.
        shield: filter the joint action of each task through the CBF-QP.
        agent_id: append the agent's one-hot to its observation.
        residual: the shield's residual mode (``"drop"`` or ``"keep"``).
        **kwargs: as the Gymnasium env (``scenario``, ``control_dt``, ...).
    """

    def __init__(self, num_tasks: int, seed: int | None = None, shield: bool = False,
                 agent_id: bool = True, residual: str = "drop", **kwargs: Any) -> None:
        if residual not in RESIDUAL_MODES:
            raise ValueError(f"residual must be one of {RESIDUAL_MODES}, got {residual!r}")
        kwargs = dict(kwargs)
        kwargs.pop("action_mode", None)
        weights = kwargs.pop("reward_weights", None)
        max_steps = kwargs.pop("max_episode_steps", None)
        self.task = TaskBatch(num_envs=num_tasks, action_mode="grippers", reward=weights,
                              **kwargs)
        self.task.max_steps = max_steps
        self.num_tasks, self.num_agents = num_tasks, self.task.num_grippers
        self.agent_id, self.residual = agent_id, residual
        self.shield = build_filter(self.task, None, None) if shield else None
        dim = BOX_FEATURES + 4 + OBSTACLE_FEATURES * self.task.num_obstacles
        dim += self.num_agents if agent_id else 0
        self.render_mode = None
        super().__init__(num_tasks * self.num_agents,
                         spaces.Box(-OBS_LIMIT, OBS_LIMIT, (dim,), np.float32),
                         spaces.Box(-1.0, 1.0, (2,), np.float32))
        self._seed = seed
        self._rngs = [np.random.default_rng() for _ in range(num_tasks)]
        self._actions: Any = None

    def _obs(self) -> Any:
        return agent_observations(self.task, self.agent_id).reshape(self.num_envs, -1)

    def reset(self) -> Any:
        if self._seed is not None:
            self._rngs = [np.random.default_rng(self._seed + b) for b in range(self.num_tasks)]
            self._seed = None
        self.task.reset(np.ones(self.num_tasks, bool), self._rngs)
        if self.shield is not None:
            self.shield.reset()
        return self._obs()

    def step_async(self, actions: Any) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_tasks, -1)

    def step_wait(self) -> Any:
        joint = self.task.check_actions(self._actions)
        cbf = None
        if self.shield is not None:
            joint, cbf = self.task.shield(joint, self.shield, self.residual)
        reward, terminated, truncated = self.task.step(joint)
        infos_all = self.task.infos()
        done = terminated | truncated
        obs = self._obs()
        n = self.num_agents
        infos = []
        for b in range(self.num_tasks):
            info = select(infos_all, b)
            if cbf is not None:
                info["cbf"] = cbf[b].to_dict()
            for i in range(n):
                slot = dict(info)
                if done[b]:
                    slot["terminal_observation"] = obs[b * n + i].copy()
                    slot["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
                infos.append(slot)
        if done.any():
            self.task.reset(done, self._rngs)
            if self.shield is not None:
                self.shield.reset(np.flatnonzero(done))
            obs = self._obs()
        rewards = np.repeat(reward, n).astype(np.float32)
        return obs, rewards, np.repeat(done, n), infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None,
                   **kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*args, **kwargs)] * len(list(self._get_indices(indices)))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))

    def seed(self, seed: int | None = None) -> list[int | None]:
        self._seed = seed
        return [None if seed is None else seed + b for b in range(self.num_tasks)]

    def get_images(self) -> list[Any]:
        return []
