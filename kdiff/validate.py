"""Input checks shared by the API and the CLI: numbers, and what float32 resolves.

Every public entry point (:func:`kdiff.preset`, :func:`kdiff.make_scenario`,
the command line) checks its numbers here, before tracing, and raises a
``ValueError`` naming the field and the value.

**Numbers** are Python, NumPy or 0-d JAX scalars of an integer or floating
dtype (:func:`number`, :func:`integer`); bools, strings and the rest are
rejected by name. Arrays (:func:`check_array`) hold real floats, finite in float32.

**Supported ranges.** The simulation runs in float32 (JAX's default). A float32
has a 24-bit significand, so its spacing at ``|x|`` in ``[2^e, 2^(e+1))`` is
``2^(e-23)``: far from the origin a step shorter than the spacing is lost (the
robot at (1e8, 1e8) mm never moves), and beyond 3.4e38 a value becomes inf (an
obstacle at 1e39 mm vanishes, a start there gives NaN). The ranges keep every
move resolved:

- ``dt_s`` in :data:`DT_RANGE_S` = [0.01, 1] s (100 Hz down to 1 Hz).
- The smallest step resolved is one speed quantum of the Khepera II (its
  command resolution, 8 mm/s) over the shortest period:
  :data:`MIN_STEP_MM` = 8 mm/s x 0.01 s = 0.08 mm.
- Coordinates: ``|x|, |y| <=`` :data:`COORD_LIMIT_MM` = 2^16 mm (65.5 m), the
  largest power of two below which the float32 spacing (2^-8 mm = 0.0039 mm)
  is at most 1/16 of :data:`MIN_STEP_MM`, so such a step is stored within 1/32
  (3 %) of its length. The start, the target and every obstacle square
  (centre +- side / 2) lie in ``[-L, L]^2``; a side is at least the spacing
  there, :data:`COORD_RESOLUTION_MM`, so that it cannot round to nothing.
- Headings: ``|heading_rad| <=`` :data:`HEADING_LIMIT_RAD` = 2^10 rad, by the
  same rule for the smallest turn, one quantum of wheel-speed difference over
  the shortest period and the Khepera II's 53 mm wheel base:
  0.08 mm / 53 mm = 1.5e-3 rad, and the spacing 2^-14 rad below 2^10 is at
  most 1/16 of it.
- ``max_steps`` in [1, :data:`MAX_STEPS`] = [1, 100000]: the path length is a
  float32 running sum, whose increments are rounded to a relative error of
  about ``n 2^-24`` after ``n`` equal steps: under 0.6 % for ``n <= 10^5``.
  A trajectory costs 41 bytes per step (4 MB at the limit).
- ``num_slots`` (obstacle slots) in [1, :data:`MAX_SLOTS`] = [1, 4096], a
  practical bound: every ray tests every slot at every step.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.model.robot import RobotParams

# The Khepera II's command resolution and wheel base (the RobotParams defaults).
SPEED_QUANTUM_MM_S = RobotParams.speed_quantum_mm_s
WHEEL_BASE_MM = RobotParams.wheel_base_mm
DT_RANGE_S = (0.01, 1.0)
MIN_STEP_MM = SPEED_QUANTUM_MM_S * DT_RANGE_S[0]
MAX_STEPS = 100_000
MAX_SLOTS = 4096  # obstacle slots: every ray tests every slot at every step
_FLOAT32_BITS = 24  # significand bits, the implicit one included


def resolved_limit(smallest_change: float, fraction: float = 1.0 / 16) -> float:
    """Largest power of two ``L`` with float32 spacing below ``L`` at most
    ``fraction * smallest_change``: spacing on ``[2^e, 2^(e+1))`` is
    ``2^(e-23)``, so ``L = 2^(floor(log2(fraction * smallest_change)) + 24)``.
    """
    exponent = math.floor(math.log2(fraction * smallest_change))
    return float(2.0 ** (exponent + _FLOAT32_BITS))


COORD_LIMIT_MM = resolved_limit(MIN_STEP_MM)  # 2^16 mm
COORD_RESOLUTION_MM = COORD_LIMIT_MM * 2.0**-_FLOAT32_BITS  # spacing below L
HEADING_LIMIT_RAD = resolved_limit(MIN_STEP_MM / WHEEL_BASE_MM)  # 2^10 rad


def _scalar_dtype(value: Any):
    """The dtype of a numeric scalar NumPy/JAX value, else None."""
    if isinstance(value, np.generic | np.ndarray | jax.Array) and np.ndim(value) == 0:
        return value.dtype
    return None


def _is_bool(value: Any) -> bool:
    dtype = _scalar_dtype(value)
    return isinstance(value, bool) or (dtype is not None and dtype == np.bool_)


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray | jax.Array) and np.ndim(value) > 0:
        return f"an array of shape {tuple(np.shape(value))}"
    return repr(value)


def number(
    field: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    unit: str = "",
) -> float:
    """``value`` as a finite Python float in ``[low, high]`` (``(low, high]``
    with ``low_open``), else ValueError naming ``field`` and the value.

    A number is a Python ``int`` or ``float``, a NumPy scalar of any
    integer or floating width (``np.float16`` ... ``np.float64``, ``np.int8`` ...),
    or a 0-d NumPy or JAX array of such a dtype (``jnp.float32(0.05)``,
    ``bfloat16`` included): what NumPy and JAX users pass. Bools, strings,
    complex numbers, ``None`` and arrays of another shape are rejected by name;
    an integer field also rejects floats (``5.0``: say ``5``). A value beyond a
    closed bound by less than float32 resolves (``np.float32(0.01)`` against
    0.01) is the bound: it is accepted and returned as the bound.
    """
    if isinstance(value, jax.core.Tracer):
        raise ValueError(f"{field} must be a concrete number, got a traced value")
    if _is_bool(value):
        raise ValueError(f"{field} must be a number, not a bool: {value!r}")
    dtype = _scalar_dtype(value)
    numeric = isinstance(value, numbers.Real) or (
        dtype is not None
        and (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer))
    )
    if not numeric:
        raise ValueError(f"{field} must be a number, got {_describe(value)}")
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond the float range
        v = math.inf if value > 0 else -math.inf
    if not math.isfinite(v):
        raise ValueError(f"{field} must be a finite number, got {value!r}")
    below = v <= low if low_open else v < low
    above = v > high
    if below or above:  # a value float32 cannot tell from a bound is the bound
        v32 = _float32(v)
        if below and not low_open and v32 == _float32(low):
            v, below = float(low), False
        elif above and v32 == _float32(high):
            v, above = float(high), False
    if below or above:
        unit = f" {unit}" if unit else ""
        if high == math.inf:
            bound = f"> {low:g}" if low_open else f">= {low:g}"
        else:
            bound = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
        raise ValueError(f"{field} must be {bound}{unit}, got {value!r}")
    return v


def _float32(value: float) -> float:
    """``value`` rounded to float32 (inf beyond its range; NaN never equal)."""
    with np.errstate(over="ignore"):
        v = np.float32(value)
    return float(v) if np.isfinite(v) else math.nan


def outside_float32(value: Any, low: float, high: float = math.inf) -> bool:
    """Whether any element of ``value`` lies outside ``[low, high]`` as float32
    resolves it: each value and each bound rounded to float32 first (the
    simulation's dtype), so ``np.float32(0.01)`` is within ``[0.01, 1]``. NaN
    is not outside (check finiteness apart)."""
    with np.errstate(over="ignore", invalid="ignore"):
        v = np.asarray(value, dtype=np.float64).astype(np.float32)
        lo, hi = np.float32(low), np.float32(high)
        return bool(np.any((v < lo) | (v > hi)))


def integer(field: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as a Python int in ``[low, high]`` (Python, NumPy or JAX
    integers; bools and floats rejected), else ValueError naming ``field``.
    """
    if isinstance(value, jax.core.Tracer):
        raise ValueError(f"{field} must be a concrete integer, got a traced value")
    if _is_bool(value):
        raise ValueError(f"{field} must be an integer, not a bool: {value!r}")
    dtype = _scalar_dtype(value)
    if not (
        isinstance(value, numbers.Integral)
        or (dtype is not None and jnp.issubdtype(dtype, jnp.integer))
    ):
        raise ValueError(f"{field} must be an integer, got {_describe(value)}")
    v = int(value)
    if v < low:
        raise ValueError(f"{field} must be an int >= {low}, got {value!r}")
    if high is not None and v > high:
        raise ValueError(f"{field} must be an int <= {high}, got {value!r}")
    return v


def numbers_of(
    field: str, value: Any, lengths: int | Sequence[int]
) -> tuple[float, ...]:
    """A sequence (tuple, list, 1-d NumPy/JAX array) of finite numbers of one
    of the ``lengths``; a string, a mapping or a scalar is rejected by name.
    """
    lengths = (lengths,) if isinstance(lengths, int) else tuple(lengths)
    want = " or ".join(str(n) for n in lengths)
    if isinstance(value, np.ndarray | jax.Array):
        ok = np.ndim(value) == 1
    else:
        ok = isinstance(value, Sequence) and not isinstance(value, str | bytes)
    if not ok:
        raise ValueError(
            f"{field} must be a sequence of {want} numbers, got {_describe(value)}"
        )
    items = list(value)
    if len(items) not in lengths:
        raise ValueError(
            f"{field} must have {want} numbers, got {len(items)}: {value!r}"
        )
    return tuple(number(f"{field}[{i}]", v) for i, v in enumerate(items))


def coordinate(field: str, value: Any) -> float:
    """A position in mm within the supported range ``[-L, L]`` (module doc)."""
    return number(field, value, -COORD_LIMIT_MM, COORD_LIMIT_MM, unit="mm")


FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_array(
    field: str, value: Any, shape: Sequence[int] | None = None
) -> np.ndarray:
    """``value`` as a float64 NumPy array of real floats, finite in float32.

    The check of an array read from a file or passed in whole (conclusions,
    memberships): a floating dtype (``float16`` ... ``float64``, ``bfloat16``;
    bools, integers, complex numbers, strings and objects are refused by
    name), the given ``shape`` (None: any), and every element finite with
    ``|x| <=`` :data:`FLOAT32_MAX` (beyond it float32, the simulation's
    dtype, reads inf). ValueError naming ``field`` and the first bad element.
    """
    if isinstance(value, jax.core.Tracer):
        raise ValueError(f"{field} must be a concrete array, got a traced value")
    dtype = getattr(value, "dtype", None)
    if dtype is None:
        try:
            dtype = np.asarray(value).dtype
        except (ValueError, TypeError):  # ragged nesting
            raise ValueError(f"{field} must be an array, got {value!r:.60}") from None
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{field} must hold real floating-point numbers, got {dtype}")
    a = np.asarray(value, dtype=np.float64)
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{field} must have shape {tuple(shape)}, got shape {a.shape}")
    bad = ~np.isfinite(a) | (np.abs(a) > FLOAT32_MAX)
    if np.any(bad):
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        where = f"[{', '.join(map(str, index))}]" if index else ""
        x = float(a[index])
        if not math.isfinite(x):
            raise ValueError(f"{field}{where} must be finite, got {x}")
        raise ValueError(
            f"{field}{where} = {x:g} overflows float32 (|x| <= {FLOAT32_MAX:.4g})"
        )
    return a
