"""Validation of a whole sweep before anything is traced.

:func:`validate_spec` runs when a :class:`~kdiff.sweep.spec.SweepSpec` is
built: the options, the axis names, the base configuration and scenarios,
every axis path, the size of the table (:func:`check_size`: a sweep that
would not fit in memory is refused before anything is allocated), each axis
at its extreme values, and the geometry of every row. Every error is a
:class:`~kdiff.sweep.checks.SweepError` whose one line names the field (or
the axis) and the value.

Rows are validated like ``simulate`` validates its scenario: the start and
the target of every row must be clear of every obstacle by the robot's body
radius (:func:`kdiff.world.scenario.make_scenario`'s rule). An axis that moves the
start or the target into an obstacle, or grows an obstacle (or the robot)
over them, makes the whole spec invalid: the error names the axis values and
the scenario of the first such row. We reject rather than mark those rows,
because a row that starts in collision measures nothing (it would read
"collided after 0 steps") and a sweep over an invalid region is almost
always a mistake in its ranges.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from kdiff import config as config_mod
from kdiff.sweep.checks import MAX_SEED, SweepError, check_int, check_samples
from kdiff.sweep.designs import DESIGNS, design, geometry_axes, row_geometries
from kdiff.sweep.evaluate import DERIVED_COLUMNS, EVALUATORS, ID_COLUMNS, METRIC_COLUMNS
from kdiff.sweep.paths import DERIVED, apply_point, resolve
from kdiff.sweep.target import SweepTarget

# Bytes one table cell costs at the peak of a run: the computed chunks, the
# merged columns and the table hold it as 8-byte numbers at once, and its CSV
# text takes about 12 characters more.
_BYTES_PER_CELL = 3 * 8 + 12
# Columns an evaluator adds to the metrics (see kdiff.sweep.evaluate/tables).
_EVALUATOR_COLUMNS = {"rollout": 0, "online": 1, "ga": 5}


def validate_spec(spec) -> None:
    """Check a sweep completely (see the module docstring); raise SweepError."""
    _check_options(spec)
    _check_names(spec)
    _check_base(spec)
    base = spec.base_target()
    for axis in spec.axes:
        resolve(base, axis.path)
    check_size(spec)
    _validate_extremes(spec)
    _check_geometry(spec)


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
    check_int("sweep.seed", spec.seed, 0, MAX_SEED)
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
    config_mod.check(t.config)
    if isinstance(t.config.sim.max_steps, bool):  # True is an int: read as 1
        raise ValueError(
            f"sim.max_steps must be an integer, got {t.config.sim.max_steps}"
        )
    for name in ("start", "target", "centers", "sides"):
        if not np.all(np.isfinite(np.asarray(getattr(t.scenario, name)))):
            raise ValueError(f"scenario.{name} must be finite")
    if np.any(np.asarray(t.scenario.sides) < 0):
        raise ValueError("scenario.sides must be >= 0")
    if evaluator == "ga":
        t.ga.bounded_params()
        t.ga.generations(t.config.sim.max_steps)


def design_size(spec) -> int:
    """Points of the sweep's design, counted without building it."""
    count = 1
    grid_axes = spec.static_axes()
    if spec.method == "grid":
        grid_axes += spec.traced_axes()
    else:
        count *= spec.samples
    for axis in grid_axes:
        if axis.grid_size is None:
            raise SweepError(f"axis {axis.path!r}: a grid over low/high needs num")
        count *= axis.grid_size
    return count


def memory_budget_bytes() -> int:
    """Memory a sweep's table may take: half of this machine's memory."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (AttributeError, OSError, ValueError):  # no sysconf: half of 16 GiB
        return 8 * 2**30


def check_size(spec) -> None:
    """Refuse a sweep whose table would not fit in memory, before allocating it."""
    points = design_size(spec)
    rows = points * spec.num_scenarios
    columns = (
        len(ID_COLUMNS)
        + len(spec.axes)
        + len(METRIC_COLUMNS)
        + len(DERIVED_COLUMNS)
        + _EVALUATOR_COLUMNS[spec.evaluator]
    )
    need = rows * columns * _BYTES_PER_CELL + points * len(spec.axes) * 8
    budget = memory_budget_bytes()
    if need > budget:
        raise SweepError(
            f"the sweep has {rows:,} rows ({points:,} points x "
            f"{spec.num_scenarios} scenarios), about {need / 2**30:.3g} GiB at "
            f"its peak, more than the {budget / 2**30:.3g} GiB it may use (half "
            f"this machine's memory): sweep fewer values or samples"
        )


def _check_geometry(spec) -> None:
    """Every row's start and target clear of the obstacles, as ``simulate``."""
    from kdiff.world.scenario import make_scenario

    relevant = geometry_axes(spec)
    points = design(spec) if relevant else {}
    for key, _, t in row_geometries(spec, points):
        sc = jax.tree_util.tree_map(np.asarray, t.scenario)
        obstacles = [
            (*c, side)
            for c, side in zip(sc.centers.tolist(), sc.sides.tolist(), strict=True)
            if side > 0
        ]
        try:
            make_scenario(
                sc.start.tolist(),
                sc.target.tolist(),
                obstacles,
                robot_radius_mm=float(t.config.robot.radius_mm),
            )
        except ValueError as e:
            where = "".join(
                f"axis {a.path!r} = {v!r}, "
                for a, v in zip(relevant, key[1:], strict=True)
            )
            raise SweepError(f"{where}scenario #{key[0]}: {e}") from None
