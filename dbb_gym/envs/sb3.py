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
from dbb_gym.control.nominal import NominalGains
from dbb_gym.envs.residual import _Residual
from dbb_gym.envs.sb3_base import BatchedVecEnv
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv, env_info

require("stable_baselines3", "train", "SB3VecEnv")
from stable_baselines3.common.vec_env import VecEnvWrapper  # noqa: E402


def make_sb3_vec_env(num_envs: int, seed: int | None = None, **kwargs: Any) -> Any:
    """An :class:`SB3VecEnv` over a new :class:`DeformableTransportVectorEnv`."""
    return SB3VecEnv(DeformableTransportVectorEnv(num_envs, **kwargs), seed=seed)


class SB3VecEnv(BatchedVecEnv):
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
        self._holder, self._seed_count = venv.unwrapped, venv.num_envs

    def reset(self) -> Any:
        """Reset every environment (seeded by the last ``seed`` call); the observations."""
        obs, _ = self.venv.reset(seed=self._seed)
        self._seed = None
        return obs

    def step_wait(self) -> Any:
        """Step the batch; ended environments are reset in the step (SB3's convention)."""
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
        """Nothing to release: the batch lives in this process."""
        self.venv.close()

    def get_images(self) -> list[Any]:
        """No frames (render the Gymnasium env instead)."""
        return [self.venv.render()]


class ResidualVecEnv(_Residual, VecEnvWrapper):
    """:class:`~dbb_gym.envs.residual.ResidualAction` for an SB3 ``VecEnv``.

    Over a :class:`~dbb_gym.envs.shared_vec_env.SharedParameterVecEnv` each slot's action
    corrects its gripper's share of the decentralised nominal controller
    (:class:`~dbb_gym.policies.DecentralisedNominalPolicy`); over an :class:`SB3VecEnv` of
    the flat env, the centralised one. ``info["applied_action"]`` of every slot is mapped
    into the agent's space, as in the Gymnasium wrappers.

    Args:
        venv: the SB3 VecEnv of a transport task.
        gains: as for :class:`~dbb_gym.envs.residual.ResidualAction`.
        scale: as for :class:`~dbb_gym.envs.residual.ResidualAction`.
        fade: as for :class:`~dbb_gym.envs.residual.ResidualAction`.
        space: ``"action"``, or ``"box"`` over a shared-parameter VecEnv: each slot's
            action (length 5) corrects the box input of its gripper's row of eq. (9)
            (:mod:`dbb_gym.envs.residual`).
    """

    def __init__(self, venv: Any, gains: NominalGains | str = "fast", scale: float = 0.3,
                 fade: float = 0.0, space: str = "action") -> None:
        from gymnasium import spaces

        from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv
        from dbb_gym.policies import DecentralisedNominalPolicy

        inner = venv.unwrapped if hasattr(venv, "unwrapped") else venv
        nominal = DecentralisedNominalPolicy(inner, gains=gains) \
            if isinstance(inner, SharedParameterVecEnv) else None
        self._setup(inner if nominal is not None else _inner_vector_env(venv), gains, scale,
                    fade, nominal, space)
        action_space = None if self.action_dim is None else \
            spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        VecEnvWrapper.__init__(self, venv, action_space=action_space)

    def __getstate__(self) -> dict[str, Any]:
        # SB3's VecEnvWrapper keeps its class's members (a mappingproxy among them)
        state = self.__dict__.copy()
        state.pop("class_attributes", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        import inspect

        self.__dict__.update(state)
        self.class_attributes = dict(inspect.getmembers(self.__class__))

    def reset(self) -> Any:
        """Reset the wrapped VecEnv and the nominal controller's inputs."""
        self._obs = self.venv.reset()
        return self._obs

    def step_async(self, actions: Any) -> None:
        """Remember the policy's corrections; the nominal action is added at ``step_wait``."""
        self.venv.step_async(self._applied(np.asarray(actions, dtype=np.float64)))

    def step_wait(self) -> Any:
        """Step with the nominal action plus the scaled correction (``applied_action`` mapped)."""
        self._obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            if "applied_action" in info:
                info["applied_action"] = self._undo(info["applied_action"], i)
        return self._obs, rewards, dones, infos


def _inner_vector_env(venv: Any) -> Any:
    """The Gymnasium vector env under SB3 wrappers and an :class:`SB3VecEnv`."""
    while not isinstance(venv, SB3VecEnv):
        if not hasattr(venv, "venv"):
            raise ValueError("ResidualVecEnv needs a SharedParameterVecEnv or an SB3VecEnv "
                             "(possibly wrapped)")
        venv = venv.venv
    return venv.venv
