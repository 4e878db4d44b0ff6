"""A flat, numeric view of the environments' ``info``: the same keys at reset and step.

The environments' ``info`` nests dicts (``errors``, ``cbf``), holds strings
(``cbf["status"]``, ``cbf["reason"]``) and gains keys at the first step (the reward terms,
``applied_action``, ``cbf``). Tools that read infos as flat tensors (TorchRL's readers, its
``PettingZooWrapper``) need one numeric dict whose keys never change. :func:`flatten_info`
gives it: nested keys joined with ``/`` (``"errors/center"``, ``"cbf/slack"``), the
status as its index in :data:`~dbb_gym.cbf.filter.STATUSES` (``"cbf/status"``: 0
optimal, 1 relaxed, 2 fallback), the reason left out; the keys a step adds are present at
reset with zeros. :class:`FlatInfo` (Gymnasium) and :class:`ParallelFlatInfo`
(PettingZoo) apply it; the nested info stays the environments' default.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from dbb_gym.cbf.filter import STATUSES, FilterResult
from dbb_gym.engine.shield import SHIELD_FLAGS
from dbb_gym.engine.task import REWARD_TERMS

__all__ = ["FlatInfo", "ParallelFlatInfo", "flatten_info"]

#: The numeric ``info["cbf"]`` keys: the filter's report and the shield's own flags.
_CBF_FIELDS = (*(f for f in FilterResult.__dataclass_fields__ if f != "reason"),
               *SHIELD_FLAGS)


def step_defaults(action_dim: int, shielded: bool) -> dict[str, Any]:
    """The flat keys a step adds to a reset's, with the values they take at reset."""
    out: dict[str, Any] = {key: 0.0 for key in REWARD_TERMS}
    out["applied_action"] = np.zeros(action_dim)
    if shielded:
        out.update({f"cbf/{key}": 0 if key in ("status", "active") else
                    False if key in SHIELD_FLAGS else 0.0 for key in _CBF_FIELDS})
    return out


def flatten_info(info: dict[str, Any], defaults: dict[str, Any] | None = None
                 ) -> dict[str, Any]:
    """``info`` as one level of numbers and numeric arrays (module docstring)."""
    out: dict[str, Any] = {k: np.copy(v) if isinstance(v, np.ndarray) else v
                           for k, v in (defaults or {}).items()}  # new arrays every call
    for key, value in info.items():
        if isinstance(value, dict):
            for inner, item in value.items():
                if key == "cbf" and inner == "reason":
                    continue
                if key == "cbf" and inner == "status":
                    item = STATUSES.index(item)
                out[f"{key}/{inner}"] = item
        elif not isinstance(value, str):
            out[key] = value
    return out


def _shielded(env: Any) -> bool:
    layer = env
    while layer is not None:
        if hasattr(layer, "shield"):
            return True
        layer = getattr(layer, "env", None)
    return False


class FlatInfo(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """A Gymnasium transport env (any stack, shielded or not) with flat numeric infos."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self._defaults = step_defaults(int(env.unwrapped.task.action_dim),  # type: ignore[attr-defined]
                                       _shielded(env))

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env; its ``info`` flattened (the same keys as after a step)."""
        obs, info = self.env.reset(**kwargs)
        return obs, flatten_info(info, self._defaults)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Step the env; its ``info`` flattened to numbers (``"cbf/status"`` as 0/1/2)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, flatten_info(info, self._defaults)


class ParallelFlatInfo(BaseParallelWrapper):
    """The PettingZoo transport env (shielded or not) with flat numeric per-agent infos."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self._defaults = step_defaults(2, _shielded(env))

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset the env; each agent's ``info`` flattened (the same keys as after a step)."""
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, {a: flatten_info(i, self._defaults) for a, i in infos.items()}

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        """Step the env; each agent's ``info`` flattened to numbers."""
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        return obs, rewards, terms, truncs, {a: flatten_info(i, self._defaults)
                                             for a, i in infos.items()}
