"""Validation of a whole sweep before anything is traced.

:func:`validate_spec` runs when a :class:`~kdiff.sweep.spec.SweepSpec` is
built: the options, the axis names, the base configuration and scenarios,
every axis path, and each axis at its extreme values. Every error is a
:class:`~kdiff.sweep.checks.SweepError` whose one line names the field (or
the axis) and the value.
"""

from __future__ import annotations

import numpy as np

from kdiff import config as config_mod
from kdiff.sweep.checks import SweepError, check_int, check_samples
from kdiff.sweep.designs import DESIGNS
from kdiff.sweep.evaluate import (
    DERIVED_COLUMNS,
    EVALUATORS,
    ID_COLUMNS,
    METRIC_COLUMNS,
)
from kdiff.sweep.paths import DERIVED, apply_point, resolve
from kdiff.sweep.target import SweepTarget


def validate_spec(spec) -> None:
    """Check a sweep completely (see the module docstring); raise SweepError."""
    _check_options(spec)
    _check_names(spec)
    _check_base(spec)
    base = spec.base_target()
    for axis in spec.axes:
        resolve(base, axis.path)
    _validate_extremes(spec)


def _check_options(spec) -> None:
    if spec.method not in DESIGNS:
        raise SweepError(f"sweep.method must be one of {DESIGNS}, got {spec.method!r}")
    if spec.evaluator not in EVALUATORS:
        raise SweepError(
            f"sweep.evaluator must be one of {EVALUATORS}, got {spec.evaluator!r}"
        )
    if spec.method != "grid":
        check_samples(spec.samples)
    elif spec.samples is not None:
        raise SweepError(
            f"sweep.samples={spec.samples!r} is only used by the random and "
            f"lhs methods, not by a grid"
        )
    check_int("sweep.seed", spec.seed, 0)
    if not isinstance(spec.shortest_path, bool):
        raise SweepError(
            f"sweep.shortest_path must be true or false, got {spec.shortest_path!r}"
        )
    for name in spec.derive:
        if name not in DERIVED:
            raise SweepError(
                f"sweep.derive: unknown hook {name!r} (known: {sorted(DERIVED)})"
            )
    if isinstance(spec.chunk_size, bool) or not isinstance(spec.chunk_size, int):
        raise SweepError(
            f"sweep.chunk_size must be an integer, got {spec.chunk_size!r}"
        )
    if spec.chunk_size < 0:
        raise SweepError(f"sweep.chunk_size must be >= 0, got {spec.chunk_size!r}")


def _check_names(spec) -> None:
    if spec.scenarios.start.ndim != 2:
        raise SweepError("scenarios must be a batch (leading axis): use stack()")
    names = [a.name for a in spec.axes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SweepError(f"axis names must be unique, repeated: {dup}")
    reserved = set(ID_COLUMNS) | set(METRIC_COLUMNS) | set(DERIVED_COLUMNS)
    clash = sorted(set(names) & reserved)
    if clash:
        raise SweepError(f"axis names clash with table columns: {clash}")
    if spec.scenarios.start.shape[0] < 1:
        raise SweepError("scenarios: the batch is empty")


def _check_base(spec) -> None:
    try:
        validate_target(
            SweepTarget(spec.config, spec.scenarios, spec.online, spec.ga),
            spec.evaluator,
        )
    except SweepError:
        raise
    except ValueError as e:
        raise SweepError(f"base configuration: {e}") from None


def _validate_extremes(spec) -> None:
    """Apply each axis's extreme values concretely and validate the result.

    Every check is monotone in one field (positivity, ranges), so the two
    ends of each axis, the others at their base values, cover the design.
    """
    base = spec.base_target()
    for axis in spec.axes:
        vals = axis.grid_values() if axis.values is not None else None
        if vals is None:
            vals = np.array([axis.low, axis.high])
        for v in (float(np.min(vals)), float(np.max(vals))):
            try:
                t = apply_point(base, [axis], {axis.name: v}, spec.derive)
                validate_target(t, spec.evaluator)
            except ValueError as e:  # SweepError included
                raise SweepError(f"axis {axis.path!r} = {v!r}: {e}") from None


def validate_target(t: SweepTarget, evaluator: str) -> None:
    """Concrete checks of a target (its scenario may be a batch).

    The settings validate themselves on construction (every ``set_field``
    rebuilds them); this adds the config, the scenarios and the GA budget.
    """
    config_mod.validate(t.config)
    for name in ("start", "target", "centers", "sides"):
        if not np.all(np.isfinite(np.asarray(getattr(t.scenario, name)))):
            raise ValueError(f"scenario.{name} must be finite")
    if np.any(np.asarray(t.scenario.sides) < 0):
        raise ValueError("scenario.sides must be >= 0")
    if evaluator == "ga":
        t.ga.params()
        t.ga.generations(t.config.sim.max_steps)
