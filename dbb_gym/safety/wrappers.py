"""Old home of the shield wrappers; they live in :mod:`dbb_gym.envs.shields` now.

Kept so that ``from dbb_gym.safety.wrappers import CBFSafetyFilter`` still works; new code
imports them from :mod:`dbb_gym.safety`.
"""

from __future__ import annotations

from typing import Any

from dbb_gym.engine.shield import Shield
from dbb_gym.envs.shields import (
    RESIDUAL_MODES,
    CBFSafetyFilter,
    CBFSafetyVectorFilter,
    ParallelCBFSafetyFilter,
)
from dbb_gym.safety.filter import CBFQPFilter

__all__ = ["RESIDUAL_MODES", "CBFSafetyFilter", "CBFSafetyVectorFilter",
           "ParallelCBFSafetyFilter", "build_filter"]


def build_filter(task: Any, form: str | None, working_set: int | None) -> CBFQPFilter:
    """The CBF-QP of a task batch, with optional overrides (the shield's filter)."""
    return Shield(task, form, working_set).filter
