"""Small input checks shared by the public API.

Every check raises ``ValueError`` whose message names the field, the value received and
the allowed range, so a bad configuration is reported where it was written.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def number(name: str, value: Any) -> float:
    """Return ``value`` as float if it is a real number (not a bool or a string), else raise."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or not isinstance(
            value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    return float(value)


def positive(name: str, value: float) -> float:
    """Return ``value`` as float if it is finite and > 0, else raise."""
    value = number(name, value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def non_negative(name: str, value: float) -> float:
    """Return ``value`` as float if it is finite and >= 0, else raise."""
    value = number(name, value)
    if not np.isfinite(value) or value < 0.0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


def in_range(name: str, value: float, low: float, high: float) -> float:
    """Return ``value`` as float if ``low <= value <= high``, else raise."""
    value = number(name, value)
    if not np.isfinite(value) or not low <= value <= high:
        raise ValueError(f"{name} must lie in [{low}, {high}], got {value!r}")
    return value


def integer_at_least(name: str, value: Any, low: int) -> int:
    """Return ``value`` as int if it is an integer >= ``low``, else raise."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer,
                                                                    np.floating)) \
            or int(value) != value or int(value) < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def finite_array(
    name: str, value: Any, shape: tuple[int | None, ...] | None = None
) -> NDArray[np.float64]:
    """Return ``value`` as a float64 array, checking finiteness and (optionally) shape.

    ``None`` entries in ``shape`` accept any length along that axis. Strings (``"abc"``,
    or ``"1.5"``), booleans and other non-numbers are refused with the field's name.
    """
    array = float_array(name, value, shape)
    all_finite({name: array})
    return array


def float_array(
    name: str, value: Any, shape: tuple[int | None, ...] | None = None
) -> NDArray[np.float64]:
    """:func:`finite_array` without the finiteness test (for :func:`all_finite` after)."""
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":
            raise TypeError(raw.dtype)
        array = raw.astype(np.float64)  # a copy: the caller's array may change later
    except (TypeError, ValueError):
        expected = ("numbers" if shape is None else "a number" if shape == () else
                    f"numbers of shape {tuple('*' if s is None else s for s in shape)}")
        raise ValueError(f"{name} must be {expected}, got {value!r}") from None
    if shape is not None:
        ok = array.ndim == len(shape) and all(
            want is None or want == got for want, got in zip(shape, array.shape, strict=True))
        if not ok:
            shown = tuple("*" if s is None else s for s in shape)
            raise ValueError(f"{name} must have shape {shown}, got {array.shape}")
    return array


def all_finite(arrays: dict[str, NDArray[np.float64]]) -> None:
    """Raise naming the first of ``arrays`` (name: float64 array) with a NaN or an inf.

    One test over all of them (a call per array costs more than the test, for the small
    arrays of one step).
    """
    if not arrays or np.isfinite(np.concatenate([a.ravel() for a in arrays.values()])).all():
        return
    for name, array in arrays.items():
        if not np.isfinite(array).all():
            raise ValueError(f"{name} must be finite (no NaN or inf)")


def boolean(name: str, value: Any) -> bool:
    """Return ``value`` if it is a bool (``numpy.bool_`` too), else raise."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def one_of(name: str, value: Any, allowed: tuple[Any, ...]) -> Any:
    """Return ``value`` if it is one of ``allowed``, else raise."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value
