"""The base of the package's stable-baselines3 ``VecEnv`` (needs the ``train`` extra).

:class:`~dbb_gym.envs.sb3.SB3VecEnv` and
:class:`~dbb_gym.envs.shared_vec_env.SharedParameterVecEnv` both stand one batched object
behind all their slots; what that makes common lives here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbb_gym._extras import require

require("stable_baselines3", "train", "the SB3 VecEnv adapters")
from stable_baselines3.common.vec_env import VecEnv as SB3BaseVecEnv  # noqa: E402


class BatchedVecEnv(SB3BaseVecEnv):
    """What both of the package's SB3 ``VecEnv`` share.

    One batched object stands behind every slot, so attribute and method calls reach it
    once and answer for each slot.

    Subclasses set ``_holder`` (the object those calls reach) and ``_seed_count`` (how many
    seeds ``seed`` hands out: environments or tasks) and implement ``reset`` and
    ``step_wait``.
    """

    _holder: Any
    _seed_count: int
    _seed: int | None

    def step_async(self, actions: Any) -> None:
        """Remember the actions; :meth:`step_wait` applies them."""
        self._actions = np.asarray(actions, dtype=np.float32)

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """The attribute of this VecEnv, once per selected slot (one process holds them all)."""
        return [getattr(self._holder, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Set an attribute of this VecEnv (shared by every slot)."""
        setattr(self._holder, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None,
                   **kwargs: Any) -> list[Any]:
        """Call a method of this VecEnv, once per selected slot."""
        result = getattr(self._holder, method_name)(*args, **kwargs)
        return [result] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """False for every slot: the slots are not Gymnasium envs."""
        return [False] * len(self._indices(indices))

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seed the next reset: slot i from ``seed + i``."""
        self._seed = seed
        return [None if seed is None else seed + i for i in range(self._seed_count)]

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)
