"""Residual policies: an agent's action corrects a nominal controller's.

``ResidualAction(env, gains="fast", scale=0.3)`` makes the applied action
``clip(a_nominal(obs) + scale * a, -1, 1)``, with ``a_nominal`` the
:class:`~dbb_gym.policies.NominalPolicy` of the given gains on the observation the agent
saw; ``ResidualVectorAction`` does the same for a vector env. A zero action is the nominal
controller, so a learner starts from it and its exploration noise is ``scale`` times
smaller. The spaces are unchanged; a shield anywhere in the stack filters what reaches the
task (``dbb_gym.engine.shield``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.control.nominal import NominalGains
from dbb_gym.policies import NominalPolicy


class _Residual:
    """The nominal part, the sum and the stepping, shared by the single and vector wrappers.

    It comes first in each wrapper's bases, so its ``reset`` and ``step`` are the ones used.
    """

    env: Any

    def _setup(self, env: Any, gains: NominalGains | str, scale: float) -> None:
        self.scale = check.in_range("scale", scale, 0.0, 2.0)
        self.nominal = NominalPolicy(env, gains=gains)
        self._obs: Any = None

    def _applied(self, action: Any) -> NDArray[np.float32]:
        if self._obs is None:
            raise RuntimeError("reset the environment before stepping it")
        a = np.asarray(action, dtype=np.float64)
        base = self.nominal.predict(self._obs)[0].astype(np.float64)
        return np.clip(base + self.scale * a, -1.0, 1.0).astype(np.float32)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._obs, info = self.env.reset(**kwargs)
        return self._obs, info

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Apply the nominal action plus the scaled agent's one (``(B, ...)`` batched)."""
        self._obs, reward, terminated, truncated, info = self.env.step(self._applied(action))
        return self._obs, reward, terminated, truncated, info


class ResidualAction(_Residual, gym.Wrapper[Any, Any, Any, Any],
                     gym.utils.RecordConstructorArgs):
    """Gymnasium wrapper: the agent's action is added to the nominal one (module docstring).

    Args:
        env: a transport env (any wrapper stack over it) with flat observations.
        gains: the nominal controller's gains (as :class:`~dbb_gym.policies.NominalPolicy`).
        scale: weight of the agent's action, in [0, 2].
    """

    def __init__(self, env: gym.Env[Any, Any], gains: NominalGains | str = "fast",
                 scale: float = 0.3) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, gains=gains, scale=scale)
        gym.Wrapper.__init__(self, env)
        self._setup(env, gains, scale)


class ResidualVectorAction(_Residual, VectorWrapper):
    """:class:`ResidualAction` for a vector env (actions and observations ``(B, ...)``)."""

    def __init__(self, env: Any, gains: NominalGains | str = "fast", scale: float = 0.3
                 ) -> None:
        VectorWrapper.__init__(self, env)
        self._setup(env, gains, scale)
