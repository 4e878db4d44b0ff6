"""PettingZoo variant: one agent per gripper, over the same engine as the Gymnasium env.

| property | value |
|---|---|
| agents | ``"gripper_0"`` ... ``"gripper_{N-1}"`` (N from the scenario: 3, 4, 5, ...) |
| action space (each) | ``Box(-1, 1, (2,), float32)``: planar acceleration (as ``"grippers"``) |
| observation space (each) | ``Box(-100, 100, (23 + 9K [+ N],), float32)`` |
| state space | the Gymnasium env's flat observation, ``(19 + 4N + 9K,)`` |
| reward | the Gymnasium env's reward, shared by the team |

Each agent sees what that robot could know: the shared box state and target errors
(indices 0-18 of the Gymnasium observation, broadcast within the team), its own position
and velocity relative to the box (4), the K nearest obstacles within *its own* sensing
range (9 each, same features as the Gymnasium observation; with
``agent_sensing="shared"`` within any gripper's range, the team's broadcast detections),
and, with ``agent_id=True``, a one-hot of its index. ``state()`` is the global observation for
centralised critics. Every agent's info holds ``cost``, ``min_clearance``, ``errors`` and
the other Gymnasium info keys (``applied_action``: the agent's own 2 components). When the
episode ends all agents leave ``agents``. With ``observe_correction`` an agent also sees
its own 2 components of the shield's last correction (before its one-hot).

The same joint action gives the same trajectory as ``DeformableTransport-v0`` in
``"grippers"`` mode (one engine, two APIs).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from dbb_gym import _validation
from dbb_gym.engine.config import TaskConfig
from dbb_gym.engine.layout import OBS_LIMIT
from dbb_gym.engine.task import TaskBatch, select
from dbb_gym.envs.rendering import RenderingMixin
from dbb_gym.envs.shields import ParallelCBFSafetyFilter


def agent_names(num_grippers: int) -> list[str]:
    """The agents' names, ``"gripper_0"`` ... ``"gripper_{N-1}"``."""
    return [f"gripper_{i}" for i in range(num_grippers)]


def agent_observations(task: TaskBatch, agent_id: bool) -> NDArray[np.float32]:
    """Per-agent observations ``(B, N, dim)`` (:meth:`TaskBatch.agent_observations`)."""
    return task.agent_observations(agent_id)


class DeformableTransportParallelEnv(RenderingMixin, ParallelEnv):
    """One agent per gripper (module docstring).

    Args:
        scenario: as the Gymnasium env's.
        render_mode: ``"rgb_array"`` or ``"human"``.
        max_cycles: truncate after this many steps (default: the scenario's duration); the
            task's ``max_episode_steps``.
        agent_id: append a one-hot of the agent's index to its observation.
        **task_args: the other task arguments (:class:`~dbb_gym.engine.config.TaskConfig`:
            ``control_dt``, ``num_obstacles``, ``action_scale``, ``success_tolerance``,
            ``hold_time``, ``terminate_on_collision``, ``reward_weights``,
            ``formation_gain``, ...) as for the Gymnasium env; the action mode is
            ``"grippers"``.
    """

    metadata: dict[str, Any] = {
        "name": "dbb_gym_transport_v0", "render_modes": ["rgb_array", "human"],
        "is_parallelizable": True, "render_fps": 20,
    }

    def __init__(self, scenario: Any = "static", render_mode: str | None = None,
                 max_cycles: int | None = None, agent_id: bool = False,
                 **task_args: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        if task_args.get("action_mode", "grippers") != "grippers":
            raise ValueError("the PettingZoo env's agents act in 'grippers' mode, got "
                             f"action_mode={task_args['action_mode']!r}")
        task_args["action_mode"] = "grippers"
        if "max_episode_steps" in task_args:  # the task's argument, under PettingZoo's name
            raise TypeError("the PettingZoo env's episode limit is max_cycles (PettingZoo's "
                            f"spelling of max_episode_steps): pass max_cycles="
                            f"{task_args['max_episode_steps']!r}")
        if max_cycles is not None:  # checked here, to name the argument as the user gave it
            _validation.integer_at_least("max_cycles", max_cycles, 1)
        self.task = TaskBatch(TaskConfig.of(scenario=scenario, max_episode_steps=max_cycles,
                                            **task_args))
        self.agent_id = _validation.boolean("agent_id", agent_id)
        self.render_mode = render_mode
        self.max_cycles = self.task.config.max_episode_steps
        n = self.task.num_grippers
        self.possible_agents = agent_names(n)
        self.agents: list[str] = []
        dim = self.task.layout.agent_size(agent_id)
        self.observation_spaces = {a: spaces.Box(-OBS_LIMIT, OBS_LIMIT, (dim,), np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (2,), np.float32)
                              for a in self.possible_agents}
        self.state_space = spaces.Box(-OBS_LIMIT, OBS_LIMIT, (self.task.observation_dim,),
                                      np.float32)
        self._rng = np.random.default_rng()
        self._renderer: Any = None

    def observation_space(self, agent: str) -> spaces.Box:
        """The agent's observation space (the same for every agent)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The agent's planar acceleration, ``Box(-1, 1, (2,))``."""
        return self.action_spaces[agent]

    def state(self) -> NDArray[np.float32]:
        """The global observation (the Gymnasium env's flat observation)."""
        return self.task.observation()[0]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Draw a new task (seeded by ``seed``); every gripper is an agent again."""
        if seed is not None:
            import gymnasium as gym

            self._rng = gym.utils.seeding.np_random(seed)[0]
        self.task.reset(np.ones(1, bool), [self._rng])
        self.agents = list(self.possible_agents)
        info = self.task.info(0, after_step=False)
        return self._observations(), {a: dict(info) for a in self.agents}

    def joint_action(self, actions: dict[str, Any]) -> NDArray[np.float64]:
        """The agents' actions as the Gymnasium ``"grippers"`` action ``(2N,)``.

        Every live agent needs a floating-point action of shape (2,); keys that are not
        agents are refused (a typo would otherwise leave an agent's action unread).
        """
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got "
                             f"{type(actions).__name__}")
        unknown = sorted(set(actions) - set(self.possible_agents), key=str)
        if unknown:
            raise ValueError(f"actions: unknown agent(s) {unknown}; the agents are "
                             f"{self.possible_agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: missing agent(s) {missing}")
        parts = []
        for agent in self.possible_agents:
            action = np.asarray(actions[agent])
            if action.shape != (2,):
                raise ValueError(f"actions[{agent!r}] must have shape (2,), got "
                                 f"{action.shape}")
            if not np.issubdtype(action.dtype, np.floating):
                raise ValueError(f"actions[{agent!r}] must be floating-point, got dtype "
                                 f"{action.dtype}")
            parts.append(action.astype(np.float64))
        return np.concatenate(parts)

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        """Apply every agent's acceleration as one joint gripper action (all agents act)."""
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset()")
        checked = self.task.check_actions(self.joint_action(actions)[None])
        dtype = np.result_type(*(np.asarray(actions[a]).dtype for a in self.possible_agents))
        reward, terminated, truncated = self.task.step(checked, dtype)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        info = self.task.info(0)
        obs = self._observations()
        agents = list(self.agents)
        applied = info["applied_action"].reshape(-1, 2)  # each agent's own part
        infos = {a: {**info, "applied_action": applied[self.possible_agents.index(a)]}
                 for a in agents}
        out = (obs, {a: float(reward[0]) for a in agents}, {a: term for a in agents},
               {a: trunc and not term for a in agents}, infos)
        if term or trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return out

    def _observations(self) -> dict[str, NDArray[np.float32]]:
        obs = self.task.agent_observations(self.agent_id)[0]
        return {a: obs[i] for i, a in enumerate(self.possible_agents)}


__all__ = ["DeformableTransportParallelEnv", "ParallelCBFSafetyFilter", "agent_observations",
           "select"]
