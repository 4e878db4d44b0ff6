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
range (9 each, same features as the Gymnasium observation), and, with
``agent_id=True``, a one-hot of its index. ``state()`` is the global observation for
centralised critics. Every agent's info holds ``cost``, ``min_clearance``, ``errors`` and
the other Gymnasium info keys. When the episode ends all agents leave ``agents``.

The same joint action gives the same trajectory as ``DeformableTransport-v0`` in
``"grippers"`` mode (one engine, two APIs).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseParallelWrapper

from dbb_gym.envs.rendering import RenderingMixin
from dbb_gym.envs.task import (
    BOX_FEATURES,
    OBS_LIMIT,
    OBSTACLE_FEATURES,
    RewardWeights,
    TaskBatch,
    select,
)
from dbb_gym.safety.wrappers import RESIDUAL_MODES, build_filter


def agent_observations(task: TaskBatch, agent_id: bool) -> NDArray[np.float32]:
    """Per-agent observations ``(B, N, dim)`` (see the module docstring)."""
    parts = task.observation_parts()
    b, n, k = task.num_envs, task.num_grippers, task.num_obstacles
    box = parts["box"]
    own = parts["grippers"].reshape(b, n, 4)
    core = task.core
    pos, vel, _ = core.obstacle_states()
    grippers = np.concatenate([core.sim.gripper_positions,
                               np.full((b, n, 1), task.template.sheet.gripper_height)], axis=2)
    reach = np.linalg.norm(pos[:, None, :, :] - grippers[:, :, None, :], axis=-1) - \
        core.radii[:, None, :]  # (B, N, K)
    own_range = core.obstacles.valid[:, None, :] & (reach <= task.template.sensing_range)
    feats = task.obstacle_features(pos, vel)  # (B, K_slots, 9)
    slots = feats.shape[1]
    distance = np.where(own_range, np.linalg.norm(pos - core.state.center[:, None, :], axis=2)
                        [:, None, :], np.inf)
    if slots < k:
        distance = np.pad(distance, ((0, 0), (0, 0), (0, k - slots)), constant_values=np.inf)
        feats = np.pad(feats, ((0, 0), (0, k - slots), (0, 0)))
    order = np.argsort(distance, axis=2)[..., :k]  # (B, N, k)
    seen = np.take_along_axis(np.broadcast_to(feats[:, None], (b, n, *feats.shape[1:])),
                              order[..., None], axis=2)
    seen[~np.isfinite(np.take_along_axis(distance, order, axis=2))] = 0.0
    pieces: list[NDArray[Any]] = [np.broadcast_to(box[:, None, :], (b, n, BOX_FEATURES)), own,
              seen.reshape(b, n, k * OBSTACLE_FEATURES)]
    if agent_id:
        pieces.append(np.broadcast_to(np.eye(n, dtype=np.float32), (b, n, n)))
    out = np.concatenate(pieces, axis=2)
    return np.clip(np.nan_to_num(out), -OBS_LIMIT, OBS_LIMIT).astype(np.float32)


class DeformableTransportParallelEnv(RenderingMixin, ParallelEnv):
    """One agent per gripper (module docstring).

    Args:
        scenario: as the Gymnasium env's.
        render_mode: ``"rgb_array"`` or ``"human"``.
        max_cycles: truncate after this many steps (default: the scenario's duration).
        agent_id: append a one-hot of the agent's index to its observation.
        **kwargs: ``control_dt``, ``num_obstacles``, ``action_scale``,
            ``success_tolerance``, ``hold_time``, ``terminate_on_collision``,
            ``reward_weights``, ``formation_gain`` as for the Gymnasium env.
    """

    metadata: dict[str, Any] = {
        "name": "dbb_gym_transport_v0", "render_modes": ["rgb_array", "human"],
        "is_parallelizable": True, "render_fps": 20,
    }

    def __init__(self, scenario: Any = "static", render_mode: str | None = None,
                 max_cycles: int | None = None, agent_id: bool = False,
                 control_dt: float | None = None, num_obstacles: int = 4,
                 action_scale: float | None = None,
                 success_tolerance: tuple[float, float, float] | None = None,
                 hold_time: float = 1.0, terminate_on_collision: bool = False,
                 reward_weights: RewardWeights | dict[str, float] | None = None,
                 formation_gain: float = 1.0) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        self.task = TaskBatch(scenario, 1, "grippers", control_dt, num_obstacles,
                              action_scale=action_scale, success_tolerance=success_tolerance,
                              hold_time=hold_time, terminate_on_collision=terminate_on_collision,
                              reward=reward_weights, formation_gain=formation_gain)
        self.render_mode = render_mode
        self.max_cycles = max_cycles
        self.agent_id = agent_id
        n = self.task.num_grippers
        self.possible_agents = [f"gripper_{i}" for i in range(n)]
        self.agents: list[str] = []
        dim = BOX_FEATURES + 4 + OBSTACLE_FEATURES * self.task.num_obstacles
        dim += n if agent_id else 0
        self._observation_spaces = {a: spaces.Box(-OBS_LIMIT, OBS_LIMIT, (dim,), np.float32)
                                    for a in self.possible_agents}
        self._action_spaces = {a: spaces.Box(-1.0, 1.0, (2,), np.float32)
                               for a in self.possible_agents}
        self.state_space = spaces.Box(-OBS_LIMIT, OBS_LIMIT, (self.task.observation_dim,),
                                      np.float32)
        self._rng = np.random.default_rng()
        self._cycles = 0
        self._renderer: Any = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_spaces[agent]

    def state(self) -> NDArray[np.float32]:
        """The global observation (the Gymnasium env's flat observation)."""
        return self.task.observation()[0]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            import gymnasium as gym

            self._rng = gym.utils.seeding.np_random(seed)[0]
        self.task.reset(np.ones(1, bool), [self._rng])
        self.agents = list(self.possible_agents)
        self._cycles = 0
        info = self.task.info(0, after_step=False)
        return self._observations(), {a: dict(info) for a in self.agents}

    def joint_action(self, actions: dict[str, Any]) -> NDArray[np.float64]:
        """The agents' actions as the Gymnasium ``"grippers"`` action ``(2N,)``."""
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: missing agent(s) {missing}")
        return np.concatenate([np.asarray(actions[a], dtype=np.float64).reshape(-1)
                               if np.asarray(actions[a]).shape == (2,) else
                               self._bad_shape(a, actions[a]) for a in self.possible_agents])

    @staticmethod
    def _bad_shape(agent: str, action: Any) -> NDArray[np.float64]:
        raise ValueError(f"actions[{agent!r}] must have shape (2,), got {np.shape(action)}")

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset()")
        checked = self.task.check_actions(self.joint_action(actions)[None])
        reward, terminated, truncated = self.task.step(checked)
        self._cycles += 1
        trunc = bool(truncated[0]) or (self.max_cycles is not None
                                       and self._cycles >= self.max_cycles)
        term = bool(terminated[0])
        info = self.task.info(0)
        obs = self._observations()
        agents = list(self.agents)
        out = (obs, {a: float(reward[0]) for a in agents}, {a: term for a in agents},
               {a: trunc and not term for a in agents}, {a: dict(info) for a in agents})
        if term or trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return out

    def _observations(self) -> dict[str, NDArray[np.float32]]:
        obs = agent_observations(self.task, self.agent_id)[0]
        return {a: obs[i] for i, a in enumerate(self.possible_agents)}


class ParallelCBFSafetyFilter(BaseParallelWrapper):
    """Shields the joint action of a :class:`DeformableTransportParallelEnv`.

    The agents' accelerations form the joint gripper action, which is projected on u
    through eq. (9), filtered by the CBF-QP and mapped back to per-agent accelerations
    (as :class:`~dbb_gym.safety.wrappers.CBFSafetyFilter` in ``"grippers"`` mode).
    ``infos[agent]["cbf"]`` holds the filter's record.
    """

    def __init__(self, env: DeformableTransportParallelEnv, form: str | None = None,
                 working_set: int | None = None, residual: str = "drop",
                 timing: bool = True) -> None:
        super().__init__(env)
        if residual not in RESIDUAL_MODES:
            raise ValueError(f"residual must be one of {RESIDUAL_MODES}, got {residual!r}")
        self.task = env.unwrapped.task
        self.residual = residual
        self.timing = timing
        self.shield = build_filter(self.task, form, working_set)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        self.shield.reset()
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        base = self.env.unwrapped
        joint = self.task.check_actions(base.joint_action(actions)[None])
        safe, (result,) = self.task.shield(joint, self.shield, self.residual)
        per_agent = {a: safe[0, 2 * i:2 * i + 2].astype(np.float32)
                     for i, a in enumerate(base.possible_agents)}
        obs, rewards, terms, truncs, infos = self.env.step(per_agent)
        record = result.to_dict()
        if not self.timing:
            record["solve_time"] = 0.0
        for agent in infos:
            infos[agent]["cbf"] = dict(record)
        return obs, rewards, terms, truncs, infos

    def state(self) -> NDArray[np.float32]:
        return self.env.unwrapped.state()


__all__ = ["DeformableTransportParallelEnv", "ParallelCBFSafetyFilter", "agent_observations",
           "select"]
