"""Optional dependencies: a clear error naming the extra that provides a missing one."""

from __future__ import annotations

import importlib.util


def require(module: str, extra: str, feature: str) -> None:
    """Raise ``ImportError`` naming ``pip install 'dbb-gym[extra]'`` if ``module`` is missing."""
    if importlib.util.find_spec(module) is None:
        raise ImportError(f"{feature} needs {module}, which is not installed: "
                          f"pip install 'dbb-gym[{extra}]'")
