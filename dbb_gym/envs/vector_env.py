"""Native vector environment over the batched engine.

``gym.make_vec("dbb_gym/DeformableTransport-v0", num_envs=B,
vectorization_mode="vector_entry_point", ...)`` builds
:class:`DeformableTransportVectorEnv`: B tasks stepped as one batch (one simulator, one
array pass), with the same arguments, spaces and per-environment behaviour as B copies of
:class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`. Sub-environment i is seeded
with ``seed + i`` as in Gymnasium's ``SyncVectorEnv``, so both give the same
trajectories. Autoreset (``autoreset_mode``, declared in ``metadata``):
``AutoresetMode.SAME_STEP`` (the default; an ending sub-environment is reset within the
step, its last observation and info in ``infos["final_obs"]`` and ``infos["final_info"]``)
or ``AutoresetMode.NEXT_STEP`` (Gymnasium's default: the step after an ending one resets
it, ignores its action and returns its first observation with reward 0; the episodes are
the same as with ``SAME_STEP``).

:class:`~dbb_gym.envs.sb3.SB3VecEnv` (in its own module, which needs the ``train`` extra)
exposes it as a stable-baselines3 ``VecEnv``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from dbb_gym.engine.config import TaskConfig
from dbb_gym.engine.task import TaskBatch
from dbb_gym.envs.transport_env import observation_space


class DeformableTransportVectorEnv(VectorEnv):
    """B transport environments stepped as one batch (see the module docstring).

    Args:
        num_envs: B.
        render_mode: ``"rgb_array"`` renders sub-environment 0.
        observation_mode: ``"flat"`` only.
        autoreset_mode: ``AutoresetMode.SAME_STEP`` or ``NEXT_STEP`` (or their values,
            ``"SameStep"``, ``"NextStep"``).
        **task_args: the task arguments (:class:`~dbb_gym.engine.config.TaskConfig`), as
            for :class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`;
            ``max_episode_steps`` truncates episodes before the scenario's duration (a
            vector env has no TimeLimit).
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None,
                 observation_mode: str = "flat",
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
                 **task_args: Any) -> None:
        if observation_mode != "flat":
            raise ValueError("the vector env supports observation_mode='flat' only")
        modes = (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP)
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in modes:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in modes]}, got "
                             f"{autoreset_mode!r}")
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        self.task = TaskBatch(TaskConfig.of(**task_args), num_envs)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.task.action_dim,), np.float32)
        self.single_observation_space = observation_space(self.task, "flat")
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._rngs = [np.random.default_rng() for _ in range(num_envs)]
        self._renderer: Any = None
        self._pending = np.zeros(num_envs, bool)  # NEXT_STEP: reset at the next step
        #: Sub-environments reset within the last step (their episodes start there).
        self.autoreset_mask = np.zeros(num_envs, bool)

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset all sub-environments (``options["reset_mask"]`` selects some).

        ``options["scenarios"]``: a list of :class:`~dbb_gym.scenarios.Scenario`, one per
        sub-environment reset, to run instead of drawing tasks (each with this env's
        sheet, grasp and control period); later autoresets draw as usual.
        """
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else seed
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: need {self.num_envs} seeds, got {len(seeds)}")
            self._rngs = [gym.utils.seeding.np_random(s)[0] for s in seeds]
        mask = np.ones(self.num_envs, bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], bool)
        self.task.reset(mask, self._rngs, (options or {}).get("scenarios"))
        self._pending &= ~mask
        self.autoreset_mask = np.zeros(self.num_envs, bool)
        return self.task.observation(), with_masks(self.task.infos(after_step=False), mask)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step every sub-environment; ending ones are reset in the same step."""
        checked = self.task.check_actions(actions)
        pending = self._pending
        if pending.any():
            return self._step_resetting(checked, np.asarray(actions).dtype, pending)
        reward, terminated, truncated = self.task.step(checked, np.asarray(actions).dtype)
        everyone = np.ones(self.num_envs, bool)
        infos = with_masks(self.task.infos(), everyone)
        done = terminated | truncated
        obs = self.task.observation()
        self.autoreset_mask = np.zeros(self.num_envs, bool)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._pending = done
        elif done.any():
            self.autoreset_mask = done
            infos["final_obs"], infos["_final_obs"] = obs.copy(), done.copy()
            infos["final_info"], infos["_final_info"] = with_masks(infos, done), done.copy()
            self.task.reset(done, self._rngs)
            obs = self.task.observation()
        return obs, reward.astype(np.float64), terminated, truncated, infos

    def _step_resetting(self, checked: Any, dtype: Any, pending: Any
                        ) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """A NEXT_STEP step in which the ``pending`` sub-environments start new episodes.

        They are reset, then the batch steps with them held (a masked step: their actions
        ignored, reward 0), so that they report their first state, exactly as with
        SAME_STEP.
        """
        self.task.reset(pending, self._rngs)
        reward, terminated, truncated = self.task.step(checked, dtype, env_mask=~pending)
        infos = with_masks(self.task.infos(), np.ones(self.num_envs, bool))
        self._pending = terminated | truncated
        self.autoreset_mask = pending.copy()
        return self.task.observation(), reward.astype(np.float64), terminated, truncated, infos

    def render(self) -> Any:
        """Sub-environment 0's frame with ``render_mode="rgb_array"``, else ``None``."""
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


class VectorLayer(VectorWrapper):
    """A Gymnasium ``VectorWrapper`` that passes the env's ``autoreset_mode`` through.

    Gymnasium declares the mode in ``metadata``; TorchRL's ``GymWrapper`` (and other
    tools) read the ``autoreset_mode`` attribute, which ``VectorWrapper`` does not forward.
    Every vector wrapper of this package derives from it.
    """

    @property
    def autoreset_mode(self) -> AutoresetMode | None:
        """The wrapped env's autoreset mode (its attribute, else its ``metadata``'s)."""
        mode = getattr(self.env, "autoreset_mode", None)
        return mode if mode is not None else self.env.metadata.get("autoreset_mode")


def env_info(infos: dict[str, Any], i: int, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Sub-environment i's info out of a vector env's dict of arrays (nested dicts too).

    Values as numpy scalars and arrays (as the single env's ``info``).
    """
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
            out[key] = value[i]
    return out

