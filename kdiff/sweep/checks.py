"""Validation helpers of sweep specifications: one line naming field and value.

Every check runs on concrete Python or NumPy values before anything is traced;
the sweep's own exception, :class:`SweepError`, is a ``ValueError`` so that
callers that catch bad input generally catch it too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np


class SweepError(ValueError):
    """A sweep specification error; the message names the field and the value."""


def concrete_float(value: Any) -> float | None:
    """``value`` as a float if it is a concrete number, else None.

    JAX rebuilds pytree dataclasses with tracers or placeholder leaves (vmap's
    ``in_axes``, shard_map's specs); those are not ours to check.
    """
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, bool | str):
        raise SweepError(f"{value!r} is not a number")
    if isinstance(value, int | float | np.number) or (
        isinstance(value, np.ndarray | jax.Array) and np.ndim(value) == 0
    ):
        return float(value)
    return None


def check_number(field: str, value: Any, low: float, high: float = math.inf):
    """Raise SweepError unless a concrete ``value`` is finite and in [low, high]."""
    try:
        v = concrete_float(value)
    except SweepError:
        raise SweepError(f"{field}: {value!r} is not a number") from None
    if v is None:
        return
    if not (math.isfinite(v) and low <= v <= high):
        bound = f">= {low}" if high == math.inf else f"in [{low}, {high}]"
        raise SweepError(f"{field} must be finite and {bound}, got {value!r}")


def check_int(field: str, value: Any, low: int) -> None:
    """Raise SweepError unless ``value`` is an integer (not a bool) >= ``low``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise SweepError(f"{field} must be an integer, got {value!r}")
    if value < low:
        raise SweepError(f"{field} must be >= {low}, got {value!r}")


def number(label: str, value) -> float:
    """``value`` as a finite float; bools and strings are refused by name."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise SweepError(f"{label}: {value!r} is not a number")
    v = float(value)
    if not math.isfinite(v):
        raise SweepError(f"{label}: {value!r} is not a finite number")
    return v


def as_list(values) -> list:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence):
        raise SweepError(f"values must be a list of numbers, got {values!r}")
    return list(values)


def check_samples(num) -> None:
    if isinstance(num, bool) or not isinstance(num, int) or num < 1:
        raise SweepError(f"sweep samples must be an integer >= 1, got {num!r}")
