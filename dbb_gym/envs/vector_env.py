"""Native vector environment over the batched core, and a stable-baselines3 adapter.

``gym.make_vec("dbb_gym/DeformableTransport-v0", num_envs=B,
vectorization_mode="vector_entry_point", ...)`` builds
:class:`DeformableTransportVectorEnv`: B tasks stepped as one batch (one simulator, one
array pass), with the same arguments, spaces and per-environment behaviour as B copies of
:class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`. Sub-environment i is seeded
with ``seed + i`` as in Gymnasium's ``SyncVectorEnv``, so both give the same
trajectories. Autoreset: ``AutoresetMode.SAME_STEP`` (an ending sub-environment is reset
within the step; its last observation and info are in ``infos["final_obs"]`` and
``infos["final_info"]``).

:class:`SB3VecEnv` exposes the vector env as a stable-baselines3 ``VecEnv``
(``terminal_observation`` and ``TimeLimit.truncated`` in the infos, as SB3 expects).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dbb_gym.envs.task import RewardWeights, TaskBatch
from dbb_gym.envs.transport_env import observation_space


class DeformableTransportVectorEnv(VectorEnv):
    """B transport environments stepped as one batch (see the module docstring).

    Args:
        num_envs: B.
        render_mode: ``"rgb_array"`` renders sub-environment 0.
        **kwargs: as :class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`
            (``observation_mode="flat"`` only), plus ``max_episode_steps`` (truncate
            episodes earlier than the scenario's duration; a vector env has no TimeLimit).
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None,
                 scenario: Any = "static", action_mode: str = "dbb",
                 control_dt: float | None = None, num_obstacles: int = 4,
                 action_scale: float | None = None,
                 success_tolerance: tuple[float, float, float] | None = None,
                 hold_time: float = 1.0, terminate_on_collision: bool = False,
                 reward_weights: RewardWeights | dict[str, float] | None = None,
                 observation_mode: str = "flat", max_episode_steps: int | None = None,
                 formation_gain: float = 1.0) -> None:
        if observation_mode != "flat":
            raise ValueError("the vector env supports observation_mode='flat' only")
        self.task = TaskBatch(scenario, num_envs, action_mode, control_dt, num_obstacles,
                              action_scale=action_scale, success_tolerance=success_tolerance,
                              hold_time=hold_time, terminate_on_collision=terminate_on_collision,
                              reward=reward_weights, formation_gain=formation_gain)
        self.task.max_steps = max_episode_steps
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.task.action_dim,), np.float32)
        self.single_observation_space = observation_space(self.task, "flat")
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._rngs = [np.random.default_rng() for _ in range(num_envs)]
        self._renderer: Any = None

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset all sub-environments (``options["reset_mask"]`` selects some)."""
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else seed
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: need {self.num_envs} seeds, got {len(seeds)}")
            self._rngs = [gym.utils.seeding.np_random(s)[0] for s in seeds]
        mask = np.ones(self.num_envs, bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], bool)
        self.task.reset(mask, self._rngs)
        return self.task.observation(), with_masks(self.task.infos(after_step=False), mask)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step every sub-environment; ending ones are reset in the same step."""
        checked = self.task.check_actions(actions)
        reward, terminated, truncated = self.task.step(checked)
        everyone = np.ones(self.num_envs, bool)
        infos = with_masks(self.task.infos(), everyone)
        done = terminated | truncated
        obs = self.task.observation()
        if done.any():
            infos["final_obs"], infos["_final_obs"] = obs.copy(), done.copy()
            infos["final_info"], infos["_final_info"] = with_masks(infos, done), done.copy()
            self.task.reset(done, self._rngs)
            obs = self.task.observation()
        return obs, reward.astype(np.float64), terminated, truncated, infos

    def render(self) -> Any:
        if self.render_mode != "rgb_array":
            return None
        from dbb_gym.envs.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer()
        return self._renderer.frame(self.task)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state


def with_masks(infos: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
    """Gymnasium's vector info layout: each key's array plus a ``"_key"`` presence mask."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        out[key] = with_masks(value, mask) if isinstance(value, dict) else value
        out["_" + key] = mask.copy()
    return out


def env_info(infos: dict[str, Any], i: int, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Sub-environment i's info out of a vector env's dict of arrays (nested dicts too)."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if key.startswith("_") or key in skip:
            continue
        present = infos.get("_" + key)
        if present is not None and not present[i]:
            continue
        if isinstance(value, dict):
            out[key] = env_info(value, i)
        else:
            item = value[i]
            out[key] = item.item() if isinstance(item, np.generic) else item
    return out


def make_sb3_vec_env(num_envs: int, seed: int | None = None, **kwargs: Any) -> Any:
    """An :class:`SB3VecEnv` over a new :class:`DeformableTransportVectorEnv`."""
    return SB3VecEnv(DeformableTransportVectorEnv(num_envs, **kwargs), seed=seed)


def _sb3_base() -> type:
    from stable_baselines3.common.vec_env import VecEnv

    return VecEnv


class SB3VecEnv(_sb3_base()):  # type: ignore[misc]
    """stable-baselines3 ``VecEnv`` over a Gymnasium vector env with same-step autoreset.

    Args:
        venv: a vector env (e.g. :class:`DeformableTransportVectorEnv`, possibly wrapped by
            :class:`~dbb_gym.safety.wrappers.CBFSafetyVectorFilter`).
        seed: seed of the first reset.
    """

    def __init__(self, venv: VectorEnv, seed: int | None = None) -> None:
        if venv.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError("SB3VecEnv needs a vector env with AutoresetMode.SAME_STEP")
        self.venv = venv
        self.render_mode = getattr(venv, "render_mode", None)
        super().__init__(venv.num_envs, venv.single_observation_space,
                         venv.single_action_space)
        self._seed = seed
        self._actions: Any = None

    def reset(self) -> Any:
        obs, _ = self.venv.reset(seed=self._seed)
        self._seed = None
        return obs

    def step_async(self, actions: Any) -> None:
        self._actions = np.asarray(actions, dtype=np.float32)

    def step_wait(self) -> Any:
        obs, reward, terminated, truncated, infos = self.venv.step(self._actions)
        dones = terminated | truncated
        out = []
        for i in range(self.num_envs):
            info = env_info(infos, i, skip=("final_obs", "final_info"))
            if dones[i]:
                info.update(env_info(infos["final_info"], i))
                info["terminal_observation"] = infos["final_obs"][i]
                info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            out.append(info)
        return obs, reward.astype(np.float32), dones, out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.venv.unwrapped, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None,
                   **kwargs: Any) -> list[Any]:
        result = getattr(self.venv.unwrapped, method_name)(*args, **kwargs)
        return [result] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def seed(self, seed: int | None = None) -> list[int | None]:
        self._seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def get_images(self) -> list[Any]:
        return [self.venv.render()]

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)
