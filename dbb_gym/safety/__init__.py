"""The shields of every env API, and the CBF-QP they run.

``CBFSafetyFilter`` (Gymnasium), ``CBFSafetyVectorFilter`` (the native vector env),
``ParallelCBFSafetyFilter`` and ``DecentralisedCBFSafetyFilter`` (PettingZoo) shield an
environment's actions (:mod:`dbb_gym.envs.shields`, over
:class:`dbb_gym.engine.shield.Shield`); ``CBFQPFilter`` is the filter alone, which needs no
environment (:mod:`dbb_gym.cbf`); ``ShieldConfig`` holds a shield's options. This package
only hands those names on.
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
