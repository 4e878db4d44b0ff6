"""The safety layer: the CBF rows, the CBF-QP filter and the shields of every env API.

``CBFQPFilter`` needs no environment; ``CBFSafetyFilter`` (Gymnasium),
``CBFSafetyVectorFilter`` (the native vector env) and ``ParallelCBFSafetyFilter``
(PettingZoo) shield an environment's actions with it.
"""

from typing import Any

from dbb_gym.safety.filter import CBFQPFilter, FilterConfig, FilterResult, SafetyLimits
from dbb_gym.safety.wrappers import CBFSafetyFilter, CBFSafetyVectorFilter

__all__ = ["CBFQPFilter", "CBFSafetyFilter", "CBFSafetyVectorFilter", "FilterConfig",
           "FilterResult", "ParallelCBFSafetyFilter", "SafetyLimits"]


def __getattr__(name: str) -> Any:
    # The PettingZoo shield lives with the PettingZoo env, which imports the engine that
    # imports this package: loaded on first use to keep the import graph acyclic.
    if name == "ParallelCBFSafetyFilter":
        from dbb_gym.envs.parallel_env import ParallelCBFSafetyFilter

        return ParallelCBFSafetyFilter
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
