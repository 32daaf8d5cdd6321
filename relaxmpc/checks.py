"""Validation of user-supplied values at the boundary: numbers, arrays and their shapes, each
error naming the field."""

from __future__ import annotations

import numbers

import numpy as np

from .errors import InvalidInputError


def array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    """A read-only float array of the given shape (None: any size), finite, from real numbers only
    (strings and booleans are refused, not converted)."""
    if value is None:
        raise InvalidInputError(name, "is required")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInputError(name, "must be a numeric array (rows of equal length)") from None
    if raw.dtype.kind not in "iuf":
        raise InvalidInputError(name, f"must contain numbers only, got {raw.dtype.kind!r} data")
    try:
        arr = np.array(raw, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInputError(name, "must be numeric") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = " x ".join("?" if s is None else str(s) for s in shape)
        raise InvalidInputError(name, f"must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(name, "contains NaN or infinite values")
    arr.flags.writeable = False
    return arr


def number(name: str, value) -> float:
    """``value`` as a float, or an :class:`~relaxmpc.InvalidInputError` naming ``name`` (booleans, non-
    numbers and overflowing numbers are refused).
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(name, f"must be a number, got {value!r}"[:120])
    try:
        return float(value)
    except OverflowError:
        raise InvalidInputError(name, "is too large") from None


def positive(name: str, value, integer: bool = False) -> float:
    """``value`` as a positive float (or int with ``integer``), or an error naming ``name``; NaN and
    infinity are refused.
    """
    if integer:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise InvalidInputError(name, f"must be an integer, got {value!r}"[:120])
        if value <= 0:
            raise InvalidInputError(name, f"must be positive, got {value!r}")
        return int(value)
    v = number(name, value)
    if not np.isfinite(v) or v <= 0:
        raise InvalidInputError(name, f"must be positive and finite, got {value!r}")
    return v
