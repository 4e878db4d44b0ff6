"""Parameter sharing for stable-baselines3: one slot per (environment, agent) pair.

:class:`SharedParameterVecEnv` is an SB3 ``VecEnv`` with ``num_envs = B N``: B transport
tasks stepped as one batch (the engine of the native vector env), each contributing its N
grippers as N slots, so one SB3 policy is trained on every agent's experience
(decentralised execution, shared parameters). Slot ``b N + i`` is agent ``gripper_i`` of
task b; its observation is the PettingZoo agent observation (optionally with the agent's
one-hot), its action that gripper's acceleration, its reward the team reward. Episodes end
for all N slots of a task together and reset in the same step (``terminal_observation``
and ``TimeLimit.truncated`` in the infos, as SB3 expects). Each slot's info carries its
gripper's ``applied_action`` and ``shield_correction`` (the shield's change to that
gripper's action, normalised; zero unshielded). It needs neither PettingZoo's wrappers nor
SuperSuit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.engine.config import TaskConfig
from dbb_gym.engine.layout import OBS_LIMIT
from dbb_gym.engine.shield import (
    Shield,
    shield_option,
)
from dbb_gym.engine.task import TaskBatch, select

require("stable_baselines3", "train", "SharedParameterVecEnv")
from dbb_gym.envs.sb3_base import BatchedVecEnv  # noqa: E402


class SharedParameterVecEnv(BatchedVecEnv):
    """B tasks x N agents as B N SB3 slots (module docstring).

    Args:
        num_tasks: B.
        seed: task b is seeded ``seed + b`` at the first reset.
        shield: filter the joint action of each task through the CBF-QP.
        agent_id: append the agent's one-hot to its observation.
        residual: the shield's residual mode (``"drop"`` or ``"keep"``).
        shield_timing: the shield reports wall-clock ``solve_time`` (default: 0.0).
        deadlock: the shield's deadlock resolution (:mod:`dbb_gym.control.deadlock`;
            default off).
        shield_mode: ``"centralised"`` (one CBF-QP per task) or ``"decentralised"`` (one QP
            per gripper, :class:`~dbb_gym.engine.shield.DecentralisedShield`).
        shares: the decentralised shield's share rule (``"agreed"`` or ``"fixed"``).
        sensing: the decentralised shield's sensing (``"own"`` or ``"shared"``).
        **task_args: the task arguments (:class:`~dbb_gym.engine.config.TaskConfig`:
            ``scenario``, ``control_dt``, ``reward_weights``, ``max_episode_steps``, ...);
            the action mode is ``"grippers"``.
    """

    def __init__(self, num_tasks: int, seed: int | None = None, shield: bool = False,
                 agent_id: bool = True, residual: str = "drop", shield_timing: bool = False,
                 deadlock: Any = None, shield_mode: str = "centralised",
                 shares: str = "agreed", sensing: str = "own", **task_args: Any) -> None:
        if task_args.get("action_mode", "grippers") != "grippers":
            raise ValueError("the agents act in 'grippers' mode, got "
                             f"action_mode={task_args['action_mode']!r}")
        task_args["action_mode"] = "grippers"
        self.task = TaskBatch(TaskConfig.of(**task_args), num_tasks)
        self.num_tasks, self.num_agents = num_tasks, self.task.num_grippers
        self.agent_id = agent_id
        self.shield_config = shield_option(shield, shield_mode=shield_mode, residual=residual,
                                           timing=shield_timing, deadlock=deadlock,
                                           shares=shares, sensing=sensing)
        self.shield: Shield | None = None
        if self.shield_config is not None:
            self.shield = self.shield_config.build(self.task)
        dim = self.task.layout.agent_size(agent_id)
        self.render_mode = None
        super().__init__(num_tasks * self.num_agents,
                         spaces.Box(-OBS_LIMIT, OBS_LIMIT, (dim,), np.float32),
                         spaces.Box(-1.0, 1.0, (2,), np.float32))
        self._seed = seed
        self._rngs = [np.random.default_rng() for _ in range(num_tasks)]
        self._actions: Any = None
        self._holder, self._seed_count = self, num_tasks


    def _obs(self) -> Any:
        return self.task.agent_observations(self.agent_id).reshape(self.num_envs, -1)

    def reset(self) -> Any:
        """Reset every task (seeded by the last ``seed`` call); the agents' observations."""
        if self._seed is not None:
            self._rngs = [np.random.default_rng(self._seed + b) for b in range(self.num_tasks)]
            self._seed = None
        self.task.reset(np.ones(self.num_tasks, bool), self._rngs)
        return self._obs()

    def reset_tasks(self, mask: Any) -> Any:
        """Reset the tasks ``mask`` selects (``(B,)`` bools) mid-episode; every slot's observation.

        For a caller that resets some tasks itself (TorchRL's ``"_reset"`` mask); the
        others carry on. ``step`` already resets the tasks that end.
        """
        mask = np.asarray(mask, bool).reshape(self.num_tasks)
        if self._seed is not None:
            raise RuntimeError("reset every task once (reset()) before resetting some")
        self.task.reset(mask, self._rngs)
        return self._obs()

    def step_async(self, actions: Any) -> None:
        """Remember the agents' actions, ``(B N, 2)`` in slot order."""
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_tasks, -1)

    def step_wait(self) -> Any:
        """Step every task with its agents' joint action; ended tasks reset in the step."""
        joint = self.task.check_actions(self._actions)
        reward, terminated, truncated = self.task.step(joint)
        cbf = None if self.shield is None else self.shield.last_results
        infos_all = self.task.infos()
        correction = self.task.correction  # the shield's change, per gripper
        done = terminated | truncated
        obs = self._obs()
        n = self.num_agents
        infos = []
        for b in range(self.num_tasks):
            info = select(infos_all, b)
            if self.shield is not None:
                info["cbf"] = self.shield.record_of(b, cbf)
            for i in range(n):
                slot = dict(info)
                slot["applied_action"] = info["applied_action"][2 * i:2 * i + 2]
                slot["shield_correction"] = correction[b, 2 * i:2 * i + 2].copy()
                if done[b]:
                    slot["terminal_observation"] = obs[b * n + i].copy()
                    slot["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
                infos.append(slot)
        if done.any():
            self.task.reset(done, self._rngs)
            obs = self._obs()
        rewards = np.repeat(reward, n).astype(np.float32)
        return obs, rewards, np.repeat(done, n), infos

    def close(self) -> None:
        """Nothing to release: the batch lives in this process."""
        pass

    def get_images(self) -> list[Any]:
        """No frames (render the PettingZoo env instead)."""
        return []


def evaluate_team_policy(model: Any, env: Any, n_eval_episodes: int = 10,
                         deterministic: bool = True, return_episode_rewards: bool = False
                         ) -> tuple[Any, Any]:
    """SB3's ``evaluate_policy`` for a :class:`SharedParameterVecEnv`: episodes of tasks.

    SB3's own counts every slot's episode, N per task episode (all N end together with the
    same team return). This counts one per task, balanced over the tasks as SB3 balances
    over its envs (task b runs ``(n_eval_episodes + b) // B`` episodes, so short episodes
    are not favoured). ``env`` may be wrapped (VecMonitor, VecNormalize: set its
    ``norm_reward = False`` for the raw team return, as with SB3's).

    Returns:
        ``(mean, std)`` of the team return, or with ``return_episode_rewards`` the lists of
        returns and lengths (steps).
    """
    slots = env.unwrapped if hasattr(env, "unwrapped") else env
    if not isinstance(slots, SharedParameterVecEnv):
        raise TypeError("evaluate_team_policy needs a SharedParameterVecEnv (possibly "
                        f"wrapped), got {type(slots).__name__}; for other VecEnvs use "
                        "stable_baselines3's evaluate_policy")
    n_eval_episodes = check.integer_at_least("n_eval_episodes", n_eval_episodes, 1)
    tasks, n = slots.num_tasks, slots.num_agents
    targets = np.array([(n_eval_episodes + b) // tasks for b in range(tasks)])
    counts, running, steps = np.zeros(tasks, int), np.zeros(tasks), np.zeros(tasks, int)
    returns: list[float] = []
    lengths: list[int] = []
    obs = env.reset()
    while (counts < targets).any():
        actions, _ = model.predict(obs, deterministic=deterministic)
        obs, rewards, dones, _ = env.step(actions)
        running += np.asarray(rewards, float).reshape(tasks, n)[:, 0]  # the team reward
        steps += 1
        for b in np.flatnonzero(np.asarray(dones).reshape(tasks, n)[:, 0]):
            if counts[b] < targets[b]:
                returns.append(float(running[b]))
                lengths.append(int(steps[b]))
                counts[b] += 1
            running[b], steps[b] = 0.0, 0
    if return_episode_rewards:
        return returns, lengths
    return float(np.mean(returns)), float(np.std(returns))
