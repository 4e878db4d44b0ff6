"""The safety layer: the CBF rows, the CBF-QP filter and the shields of every env API.

``CBFQPFilter`` needs no environment; ``CBFSafetyFilter`` (Gymnasium),
``CBFSafetyVectorFilter`` (the native vector env) and ``ParallelCBFSafetyFilter``
(PettingZoo) shield an environment's actions with it (they live in
:mod:`dbb_gym.envs.shields`, over :class:`dbb_gym.engine.shield.Shield`).
"""

from typing import TYPE_CHECKING, Any

from dbb_gym.safety.filter import CBFQPFilter, FilterConfig, FilterResult, SafetyLimits

if TYPE_CHECKING:  # the names type checkers see; loaded lazily at run time (below)
    from dbb_gym.envs.shields import (
        CBFSafetyFilter,
        CBFSafetyVectorFilter,
        DecentralisedCBFSafetyFilter,
        ParallelCBFSafetyFilter,
    )

__all__ = ["CBFQPFilter", "CBFSafetyFilter", "CBFSafetyVectorFilter",
           "DecentralisedCBFSafetyFilter", "FilterConfig", "FilterResult",
           "ParallelCBFSafetyFilter", "SafetyLimits"]

_SHIELDS = ("CBFSafetyFilter", "CBFSafetyVectorFilter", "DecentralisedCBFSafetyFilter",
            "ParallelCBFSafetyFilter")


def __getattr__(name: str) -> Any:
    # The shields are wrappers of the environments, which sit above this package (the
    # engine imports the filter from here): loaded on first use, keeping imports acyclic.
    if name in _SHIELDS:
        from dbb_gym.envs import shields

        return getattr(shields, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
