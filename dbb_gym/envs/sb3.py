"""stable-baselines3 adapters of the vector env (needs the ``train`` extra).

:class:`SB3VecEnv` exposes a Gymnasium vector env with same-step autoreset (the native
:class:`~dbb_gym.envs.vector_env.DeformableTransportVectorEnv`, shielded or not) as an
SB3 ``VecEnv``: ``terminal_observation`` and ``TimeLimit.truncated`` in the infos, as SB3
expects. Nothing in the engine or the environments imports this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from dbb_gym._extras import require
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv, env_info

require("stable_baselines3", "train", "SB3VecEnv")
from stable_baselines3.common.vec_env import VecEnv as SB3BaseVecEnv  # noqa: E402


def make_sb3_vec_env(num_envs: int, seed: int | None = None, **kwargs: Any) -> Any:
    """An :class:`SB3VecEnv` over a new :class:`DeformableTransportVectorEnv`."""
    return SB3VecEnv(DeformableTransportVectorEnv(num_envs, **kwargs), seed=seed)


class SB3VecEnv(SB3BaseVecEnv):
    """stable-baselines3 ``VecEnv`` over a Gymnasium vector env with same-step autoreset.

    Args:
        venv: a vector env (e.g. :class:`DeformableTransportVectorEnv`, possibly wrapped by
            :class:`~dbb_gym.safety.CBFSafetyVectorFilter`).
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
