"""The shields of every env API, and the CBF-QP they run.

:class:`~dbb_gym.envs.shields.CBFSafetyFilter` (Gymnasium),
:class:`~dbb_gym.envs.shields.CBFSafetyVectorFilter` (the native vector env),
:class:`~dbb_gym.envs.shields.ParallelCBFSafetyFilter` and
:class:`~dbb_gym.envs.shields.DecentralisedCBFSafetyFilter` (PettingZoo) shield an
environment's actions (:mod:`dbb_gym.envs.shields`, over
:class:`dbb_gym.engine.shield.Shield`); :class:`~dbb_gym.cbf.filter.CBFQPFilter` is the
filter alone, which needs no environment (with :class:`~dbb_gym.cbf.filter.FilterConfig`,
:class:`~dbb_gym.cbf.filter.FilterResult` and :class:`~dbb_gym.cbf.filter.SafetyLimits`);
:class:`~dbb_gym.engine.shield.ShieldConfig` holds a shield's options. This package only
hands those names on: import them from here.
"""

from dbb_gym.cbf.filter import CBFQPFilter, FilterConfig, FilterResult, SafetyLimits
from dbb_gym.envs.shields import (
    CBFSafetyFilter,
    CBFSafetyVectorFilter,
    DecentralisedCBFSafetyFilter,
    ParallelCBFSafetyFilter,
    ShieldConfig,
)

__all__ = ["CBFQPFilter", "CBFSafetyFilter", "CBFSafetyVectorFilter",
           "DecentralisedCBFSafetyFilter", "FilterConfig", "FilterResult",
           "ParallelCBFSafetyFilter", "SafetyLimits", "ShieldConfig"]
