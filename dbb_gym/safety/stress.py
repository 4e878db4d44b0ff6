"""Old home of the shield's stress tools; they live in :mod:`dbb_gym.analysis.stress` now.

Loaded on first use (the soak drives environments, a layer above this package).
"""

from typing import Any

_MOVED = ("STRESS_POLICIES", "soak")


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        from dbb_gym.analysis import stress

        return getattr(stress, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
