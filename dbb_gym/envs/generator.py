"""Old home of the random-task generator; it lives in :mod:`dbb_gym.engine.generator` now."""

from dbb_gym.engine.generator import RandomScenarioGenerator

__all__ = ["RandomScenarioGenerator"]
