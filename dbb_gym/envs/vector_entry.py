"""What ``gym.make_vec(ENV_ID, vectorization_mode="vector_entry_point")`` builds.

The native vector env with the ecosystem's defaults: flat numeric infos
(:class:`~dbb_gym.envs.flat_info.FlatVectorInfo`: one ``(B, ...)`` array per key with its
``_key`` mask, the same keys at reset and step), which TorchRL's ``GymWrapper`` and its
``default_info_dict_reader`` read as tensors. ``flat_info=False`` gives the nested infos
(``infos["errors"]["center"]``, a shield's ``infos["cbf"]``) of
:class:`~dbb_gym.envs.vector_env.DeformableTransportVectorEnv` itself, which the SB3
adapters and the evaluation build directly.
"""

from __future__ import annotations

from typing import Any

from dbb_gym.envs.flat_info import FlatVectorInfo
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv

__all__ = ["make_vector_env"]


def make_vector_env(num_envs: int = 1, flat_info: bool = True, **kwargs: Any) -> Any:
    """``num_envs`` transport envs as one vector env; ``kwargs`` as the vector env's."""
    venv = DeformableTransportVectorEnv(num_envs, **kwargs)
    return FlatVectorInfo(venv) if flat_info else venv
