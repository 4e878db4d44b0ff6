"""PettingZoo entry points of the one-agent-per-gripper transport task.

Module-level ``env`` and ``parallel_env``, as PettingZoo's environment modules have them.

``parallel_env(**kwargs)`` builds a
:class:`~dbb_gym.envs.parallel_env.DeformableTransportParallelEnv`; ``env(**kwargs)`` its
AEC version through ``pettingzoo.utils.conversions.parallel_to_aec``.
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec

from dbb_gym.engine.shield import shield_option
from dbb_gym.envs.flat_info import ParallelFlatInfo
from dbb_gym.envs.parallel_env import DeformableTransportParallelEnv, ParallelCBFSafetyFilter


def parallel_env(shield: bool = False, shield_timing: bool = False, deadlock: Any = None,
                 model: str = "offline", flat_info: bool = True, **kwargs: Any) -> Any:
    """The ParallelEnv; ``shield=True`` wraps it in ParallelCBFSafetyFilter.

    ``shield_timing`` is the shield's ``timing`` (default False: deterministic infos);
    ``deadlock`` its deadlock resolution (default off; needs the shield), ``model`` its J
    (``"offline"`` or ``"online"``): :class:`~dbb_gym.engine.shield.ShieldConfig` fields.
    ``flat_info=True`` (the default): each agent's ``info`` flat and numeric, the same keys
    at reset and step (:class:`~dbb_gym.envs.flat_info.ParallelFlatInfo`, outermost), as
    TorchRL's ``PettingZooWrapper`` reads them (a shield wrapped around it reports flat
    keys too); ``flat_info=False``: the nested infos of
    :class:`~dbb_gym.envs.parallel_env.DeformableTransportParallelEnv`
    (``infos[agent]["cbf"]["certified"]``).
    """
    config = shield_option(shield, timing=shield_timing, deadlock=deadlock, model=model)
    penv: Any = DeformableTransportParallelEnv(**kwargs)
    if config is not None:
        penv = ParallelCBFSafetyFilter(penv, config)
    return ParallelFlatInfo(penv) if flat_info else penv


def env(shield: bool = False, shield_timing: bool = False, deadlock: Any = None,
        model: str = "offline", flat_info: bool = True, **kwargs: Any) -> Any:
    """The AEC version of :func:`parallel_env`."""
    return parallel_to_aec(parallel_env(shield=shield, shield_timing=shield_timing,
                                        deadlock=deadlock, model=model, flat_info=flat_info,
                                        **kwargs))


raw_env = env
