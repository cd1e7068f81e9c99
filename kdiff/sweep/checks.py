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

from kdiff import validate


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
    """Raise SweepError unless a concrete ``value`` is finite and in [low, high]
    (:func:`kdiff.validate.number`); traced and placeholder leaves pass.
    """
    if not isinstance(value, bool | str) and concrete_float(value) is None:
        return
    _sweep_error(validate.number, field, value, low, high)


MAX_SEED = 2**32 - 1  # a seed is one uint32 word of jax.random.key
MAX_SIZE = 2**31 - 1  # counts that become array sizes or loop lengths (int32)
MAX_SCENARIOS = 2**24  # random scenarios of a sweep: a practical bound


def check_int(field: str, value: Any, low: int, high: int | None = None) -> None:
    """Raise SweepError unless ``value`` is an integer (not a bool) in
    ``[low, high]`` (``high`` None: no upper bound)."""
    _sweep_error(validate.integer, field, value, low, high)


def number(label: str, value) -> float:
    """``value`` as a finite float; bools and strings are refused by name."""
    return _sweep_error(validate.number, label, value)


def _sweep_error(check, *args):
    """``check(*args)`` (a :mod:`kdiff.validate` check), its ValueError a SweepError."""
    try:
        return check(*args)
    except ValueError as e:
        raise SweepError(str(e)) from None


def as_list(values) -> list:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence):
        raise SweepError(f"values must be a list of numbers, got {values!r}")
    return list(values)


def check_samples(num) -> None:
    if isinstance(num, bool) or not isinstance(num, int) or not 1 <= num <= MAX_SIZE:
        raise SweepError(
            f"sweep samples must be an integer in [1, {MAX_SIZE}], got {num!r}"
        )
