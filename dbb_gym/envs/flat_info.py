"""A flat, numeric view of the environments' ``info``: the same keys at reset and step.

The environments' ``info`` nests dicts (``errors``, ``cbf``), holds strings
(``cbf["status"]``, ``cbf["reason"]``) and gains keys at the first step (the reward terms,
``applied_action``, ``cbf``). Tools that read infos as flat tensors (TorchRL's readers, its
``PettingZooWrapper``) need one numeric dict whose keys never change. :func:`flatten_info`
gives it: nested keys joined with ``/`` (``"errors/center"``, ``"cbf/slack"``), the
status as its index in :data:`~dbb_gym.cbf.filter.STATUSES` (``"cbf/status"``: 0
optimal, 1 relaxed, 2 fallback), the reason left out; the keys a step adds are present at
reset with zeros; every value is a numpy scalar or array (with a dtype).
:class:`FlatInfo` (Gymnasium), :class:`FlatVectorInfo` (the native vector env and its
shield: each key a ``(B, ...)`` array with its ``_key`` mask, ``final_info`` flattened
alike) and :class:`ParallelFlatInfo` (PettingZoo) apply it; the nested info stays the
environments' default.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from dbb_gym.cbf.filter import STATUSES, FilterResult
from dbb_gym.engine.shield import SHIELD_FLAGS, SHIELD_NUMBERS
from dbb_gym.engine.task import REWARD_TERMS
from dbb_gym.envs.vector_env import VectorLayer

__all__ = ["FlatInfo", "FlatVectorInfo", "ParallelFlatInfo", "flat_layer", "flatten_info"]

#: The numeric ``info["cbf"]`` keys: the filter's report and the shield's own flags and
#: numbers (``promise_broken``, a string like ``reason``, is left out).
_CBF_FIELDS = (*(f for f in FilterResult.__dataclass_fields__ if f != "reason"),
               *SHIELD_FLAGS, *SHIELD_NUMBERS)


def step_defaults(action_dim: int, shielded: bool, num_envs: int | None = None
                  ) -> dict[str, Any]:
    """The flat keys a step adds to a reset's, with the values they take at reset.

    ``num_envs``: the vector form, each value a ``(num_envs, ...)`` array.
    """
    out: dict[str, Any] = {key: np.float64(0.0) for key in REWARD_TERMS}
    out["applied_action"] = np.zeros(action_dim)
    if shielded:
        out.update({f"cbf/{key}": np.int64(0) if key in ("status", "active",
                                                         "broken_promises") else
                    np.bool_(False) if key in SHIELD_FLAGS else np.float64(0.0)
                    for key in _CBF_FIELDS})
    if num_envs is not None:
        out = {k: np.repeat(np.asarray(v)[None], num_envs, axis=0) for k, v in out.items()}
    return out


def _flat_items(info: dict[str, Any]) -> Any:
    """``(flat key, value)`` of a nested info: the status as its index, no strings."""
    for key, value in info.items():
        if isinstance(value, dict):
            for inner, item in value.items():
                if key == "cbf" and inner == "status":
                    item = np.vectorize(STATUSES.index, otypes=[np.int64])(item)
                if not (inner.startswith("_") or np.asarray(item).dtype.kind in "USO"):
                    yield f"{key}/{inner}", item  # the reason and other text left out
        elif not isinstance(value, str):
            yield key, value


def flatten_info(info: dict[str, Any], defaults: dict[str, Any] | None = None
                 ) -> dict[str, Any]:
    """``info`` as one level of numpy scalars and arrays (module docstring)."""
    out: dict[str, Any] = {k: np.copy(v) for k, v in (defaults or {}).items()}
    for key, value in _flat_items(info):
        out[key] = np.asarray(value)[()]  # a numpy scalar, or the array itself
    return out


def flatten_vector_info(infos: dict[str, Any], defaults: dict[str, Any],
                        present: Any = None) -> dict[str, Any]:
    """A vector env's ``infos`` flattened: ``(B, ...)`` arrays, each with its ``_key`` mask.

    A nested key's mask is its dict's; the defaults' masks are ``present`` (all true if
    None). ``final_info`` is flattened alike (its defaults present where an environment
    ended), ``final_obs`` kept as it is.
    """
    num_envs = len(next(iter(defaults.values())))
    present = np.ones(num_envs, bool) if present is None else np.asarray(present)
    out: dict[str, Any] = {}
    for key, value in defaults.items():
        out[key], out["_" + key] = np.copy(value), present
    for key, value in _flat_items({k: v for k, v in infos.items() if not k.startswith("_")
                                   and k not in ("final_info", "final_obs")}):
        mask = infos.get("_" + key.split("/")[0])
        out[key] = np.asarray(value)
        out["_" + key] = np.ones(num_envs, bool) if mask is None else np.asarray(mask)
    if "final_info" in infos:
        out["final_info"] = flatten_vector_info(infos["final_info"], defaults,
                                                infos["_final_info"])
        out["_final_info"] = infos["_final_info"]
    if "final_obs" in infos:
        out["final_obs"], out["_final_obs"] = infos["final_obs"], infos["_final_obs"]
    return out


def cbf_defaults(num_envs: int | None = None) -> dict[str, Any]:
    """The flat ``cbf/...`` keys with their reset values (``num_envs``: the vector form)."""
    return {k: v for k, v in step_defaults(0, True, num_envs).items() if k.startswith("cbf/")}


def flat_record(record: dict[str, Any], num_envs: int | None = None) -> dict[str, Any]:
    """A shield's ``info["cbf"]`` record as flat keys (``num_envs``: with ``_key`` masks)."""
    out = {key: np.asarray(value)[()] for key, value in _flat_items({"cbf": record})}
    if num_envs is not None:
        out.update({"_" + key: np.ones(num_envs, bool) for key in list(out)})
    return out


def flat_layer(env: Any) -> Any:
    """The flat-info layer (:class:`FlatInfo` and its kin) in ``env``'s stack, or None.

    A shield over one reports its record as flat keys too.
    """
    layer = env
    while layer is not None:
        if isinstance(layer, FlatInfo | FlatVectorInfo | ParallelFlatInfo):
            return layer
        layer = getattr(layer, "env", None)
    return None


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


class FlatVectorInfo(VectorLayer):
    """:class:`FlatInfo` for the native vector env (shielded or not), same-step or next-step.

    ``infos`` holds one ``(B, ...)`` array per flat key with its ``_key`` mask (Gymnasium's
    vector convention), the same keys at reset and at every step.
    """

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self._defaults = step_defaults(int(env.unwrapped.task.action_dim), _shielded(env),
                                       env.num_envs)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the envs; their ``infos`` flattened (the same keys as after a step)."""
        obs, infos = self.env.reset(**kwargs)
        return obs, flatten_vector_info(infos, self._defaults)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step the envs; their ``infos`` flattened (``final_info`` too)."""
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        return obs, rewards, terminated, truncated, flatten_vector_info(infos, self._defaults)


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
