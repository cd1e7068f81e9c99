"""Vectorised hyper-parameter sweeps, sharded across devices and hosts.

A sweep varies numeric fields of the simulation, named by a dotted path into a
:class:`SweepTarget` (the :class:`kdiff.config.Config`, the scenario and the
settings of the online rule and of the GA), crosses every point of its design
with a set of scenarios, and evaluates each (point, scenario) pair, one *row*,
with a jitted, vmapped rollout. The result is a tidy table: one row per pair,
with the swept values and every rollout metric, written as CSV with a JSON
provenance sidecar. ``python -m kdiff sweep CONFIG.toml --out DIR`` runs a
TOML specification (:func:`load_toml`, ``experiments/sweeps/example.toml``).

Evaluators (what a row runs): ``"rollout"`` is :func:`kdiff.sim.rollout`;
``"online"`` is :func:`kdiff.online.online_rollout` with ``online.eps``
(adds ``online_max_change_mm_s``, the largest change of a conclusion);
``"ga"`` runs :mod:`kdiff.ga` on the 54 avoidance conclusions of the row's own
scenario and reports the metrics of the best conclusions found (adds
``ga_initial_cost``, ``ga_best_cost``, ``ga_evaluations``, ``ga_generations``,
``ga_robot_steps``). Columns of every table: ``point``, ``scenario``, one per
axis, the :class:`kdiff.sim.Metrics` fields, ``success`` (reached and not
collided), ``straight_mm`` and ``excess_straight`` (path / straight line - 1,
NaN unless success), and with ``shortest_path=True`` ``shortest_mm`` and
``excess_shortest`` (against :func:`kdiff.shortest_path.shortest_path_length`,
the body radius as clearance).

Field paths (:func:`parse_path`)::

    robot.dt_s                    Config fields need no prefix ("config." is ok)
    sensors.ranges_mm[1]          the front ray of the paper's three-ray layout
    controller.avoid.widths       a whole array: mode "set" fills it, "scale"
                                  multiplies it (a width scale factor)
    controller.avoid.conclusions[3,0]
    scenario.target[0]            the scenario being evaluated in that row
    online.eps                    the online rule's step (evaluator "online")
    ga.mutation_std, ga.population_size   GA settings (evaluator "ga")

Numeric *data* leaves are traced: a chunk of rows is one call of
``vmap(row)`` over the swept values, the scenarios and the row ids, so a batch
of configurations is the base Config whose swept leaves get a leading axis.
*Static* fields (``sim.max_steps``, ``ga.population_size``,
``ga.num_generations``...) fix array shapes or scan lengths: a sweep over one
is an outer Python loop, one compiled batch per distinct static value (the
design crosses static axes as a grid even for random or Latin-hypercube
sampling). Non-numeric fields (``robot.integrator``, ``controller.gate``) cannot
be swept.

Order of assignment in a row: first every axis outside ``controller.*``, then
the derived-field hooks (:data:`DERIVED`), then the ``controller.*`` axes. The
default hook ``"avoid_universe"`` keeps the avoidance memberships consistent
with the sensor ranges: when a range changes, the centres and widths of that
input's Gaussian sets are multiplied by ``new_range / base_range`` (the
default sets sit at ``(0, R/2, R)`` with width ``R/4``). A width scale factor
on ``controller.avoid.widths`` then multiplies the rescaled widths.

Sharding and determinism. Every chunk is split over all devices JAX sees
(``jax.devices()``, all hosts) with ``jax.shard_map`` over a 1-D
``Mesh(devices, ("batch",))``; inputs are global arrays with
``NamedSharding(mesh, PartitionSpec("batch"))``. Each device always runs
``chunk_size`` rows, a number that depends on the sweep only, never on the
device count: a chunk holds ``chunk_size * device_count`` rows, the last one is
padded with copies of its first row, and padding is dropped. Every device
therefore runs the same program on the same shapes whatever the number of
devices, and the table is bitwise identical on 1, 2, 4... devices (tested).
Random numbers (the GA's) are keyed by the row's (point, scenario) ids, never
by chunk or device.

Multi-host: call :func:`initialize_distributed` (``jax.distributed.initialize``
with gloo CPU collectives) in every process before any other JAX call, then run
the same :func:`run_sweep` in each (the CLI: ``--coordinator HOST:PORT
--num-processes N --process-id I``). Every process builds the same spec and
global input arrays; each computes the rows of its own devices; the outputs
are all-gathered; process 0 alone writes files. Tested with two processes on
loopback, two fake CPU devices each (``tests/test_sweep_sharding.py``).

Resume and progress: with ``out_dir`` every chunk is written atomically to
``out_dir/chunks/`` as soon as it is done, and one line per chunk is logged
(``on_chunk`` receives a :class:`ChunkInfo`). A restarted sweep with the same
specification (checked by a fingerprint in ``out_dir/manifest.json``) skips
the rows already on disk and loses none, whatever device count the first run
used; with the same chunk size (the default depends on the sweep alone) the
table is bitwise that of an uninterrupted run.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import re
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from kdiff import config as config_mod
from kdiff import ga, objective, online, provenance, sensors, sim
from kdiff.config import Config
from kdiff.controllers import Conclusions
from kdiff.scenario import Scenario

ROOTS = ("config", "scenario", "online", "ga")
METHODS = ("grid", "random", "lhs")
MODES = ("set", "scale")
EVALUATORS = ("rollout", "online", "ga")
MESH_AXIS = "batch"
# Rows that may be in flight on one device at once (rollouts, not rows: a GA
# row runs population_size rollouts at a time). Bounds memory; see chunk_size.
DEFAULT_ROLLOUTS_PER_DEVICE = 2048
# The automatic chunk size aims at this many chunks for a whole sweep so that
# up to this many devices get work with little padding.
TARGET_CHUNKS = 8
METRIC_COLUMNS = sim.Metrics._fields
_MANIFEST_KIND = "kdiff.sweep"


class SweepError(ValueError):
    """A sweep specification error; the message names the field and the value."""


def _concrete_float(value: Any) -> float | None:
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


def _check_number(field: str, value: Any, low: float, high: float = math.inf):
    """Raise SweepError unless a concrete ``value`` is finite and in [low, high]."""
    try:
        v = _concrete_float(value)
    except SweepError:
        raise SweepError(f"{field}: {value!r} is not a number") from None
    if v is None:
        return
    if not (math.isfinite(v) and low <= v <= high):
        bound = f">= {low}" if high == math.inf else f"in [{low}, {high}]"
        raise SweepError(f"{field} must be finite and {bound}, got {value!r}")


def _check_int(field: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise SweepError(f"{field} must be an integer, got {value!r}")
    if value < low:
        raise SweepError(f"{field} must be >= {low}, got {value!r}")


# ---------------------------------------------------------------------------
# Evaluator settings (pytrees: their numeric data fields can be swept).


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["eps"],
    meta_fields=["method", "adapt"],
)
@dataclasses.dataclass(frozen=True)
class OnlineSettings:
    """Settings of the online gradient rule (:func:`kdiff.online.online_rollout`).

    Attributes:
        eps: step of eq. (9)-(10), >= 0, in 1/s^2 (traced: sweepable).
        method: gradient, ``"autodiff"``, ``"analytic"`` or ``"paper"`` (static).
        adapt: controllers adapted, a subset of ``("avoid", "goal")`` (static).
    """

    eps: float = 0.0
    method: str = "autodiff"
    adapt: tuple[str, ...] = ("avoid", "goal")

    def __post_init__(self):
        from kdiff import gradients

        if self.method not in gradients.METHODS:
            raise SweepError(
                f"online.method must be one of {gradients.METHODS}, got {self.method!r}"
            )
        adapt = (self.adapt,) if isinstance(self.adapt, str) else tuple(self.adapt)
        if not adapt or any(a not in online.ADAPTABLE for a in adapt):
            raise SweepError(
                f"online.adapt must be a subset of {online.ADAPTABLE}, "
                f"got {self.adapt!r}"
            )
        object.__setattr__(self, "adapt", adapt)
        _check_number("online.eps", self.eps, 0.0)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "mutation_std",
        "mutation_rate",
        "crossover_rate",
        "blend_alpha",
        "init_std",
        "bound_mm_s",
    ],
    meta_fields=[
        "population_size",
        "num_elites",
        "tournament_size",
        "num_generations",
        "budget_robot_steps",
        "seed",
    ],
)
@dataclasses.dataclass(frozen=True)
class GASettings:
    """A per-row GA run on the avoidance conclusions (evaluator ``"ga"``).

    Each row runs :mod:`kdiff.ga` on the 54 avoidance conclusions, minimising
    :func:`kdiff.objective.conclusion_cost` of its own scenario, seeded with the
    configuration's conclusions; the row's metrics are those of the best
    conclusions found.

    Attributes:
        mutation_std: absolute mutation std, mm/s (traced).
        mutation_rate: per-gene mutation probability (traced).
        crossover_rate: BLX crossover probability (traced).
        blend_alpha: BLX alpha (traced).
        init_std: spread of the initial population around the seed, mm/s.
        bound_mm_s: conclusions are clipped to ``[-bound, bound]`` mm/s.
        population_size: ``P`` (static).
        num_elites: ``E`` (static).
        tournament_size: (static).
        num_generations: generations when ``budget_robot_steps`` is 0 (static).
        budget_robot_steps: if > 0, a fixed budget of simulated robot-steps per
            row: ``num_generations = (B // max_steps - P) // (P - E)``, so that
            ``evaluations * max_steps`` (``P + G (P - E)`` rollouts of
            ``max_steps``) stays within ``B`` whatever ``P`` is (static).
        seed: base of the row keys ``fold_in(fold_in(key(seed), point),
            scenario)`` (static).
    """

    mutation_std: float = 10.0
    mutation_rate: float = 0.1
    crossover_rate: float = 0.9
    blend_alpha: float = 0.5
    init_std: float = 10.0
    bound_mm_s: float = 300.0
    population_size: int = 16
    num_elites: int = 2
    tournament_size: int = 3
    num_generations: int = 10
    budget_robot_steps: int = 0
    seed: int = 0

    def __post_init__(self):
        for name in ("mutation_std", "blend_alpha", "init_std", "bound_mm_s"):
            _check_number(f"ga.{name}", getattr(self, name), 0.0)
        for name in ("mutation_rate", "crossover_rate"):
            _check_number(f"ga.{name}", getattr(self, name), 0.0, 1.0)
        _check_int("ga.population_size", self.population_size, 2)
        _check_int("ga.num_elites", self.num_elites, 0)
        if self.num_elites >= self.population_size:
            raise SweepError(
                f"ga.num_elites must be < ga.population_size "
                f"({self.population_size}), got {self.num_elites!r}"
            )
        _check_int("ga.tournament_size", self.tournament_size, 1)
        _check_int("ga.num_generations", self.num_generations, 0)
        _check_int("ga.budget_robot_steps", self.budget_robot_steps, 0)
        _check_int("ga.seed", self.seed, 0)

    def generations(self, max_steps: int) -> int:
        """Generations actually run (see ``budget_robot_steps``)."""
        if self.budget_robot_steps <= 0:
            return int(self.num_generations)
        evaluations = self.budget_robot_steps // max_steps
        children = self.population_size - self.num_elites
        if evaluations < self.population_size:
            raise SweepError(
                f"ga.budget_robot_steps={self.budget_robot_steps} is less than one "
                f"population ({self.population_size} x {max_steps} steps)"
            )
        return int((evaluations - self.population_size) // children)

    def params(self) -> ga.GAParams:
        return ga.GAParams(
            mutation_std=self.mutation_std,
            mutation_rate=self.mutation_rate,
            crossover_rate=self.crossover_rate,
            blend_alpha=self.blend_alpha,
            lower=-self.bound_mm_s,
            upper=self.bound_mm_s,
            population_size=self.population_size,
            num_elites=self.num_elites,
            tournament_size=self.tournament_size,
        )


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["config", "scenario", "online", "ga"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class SweepTarget:
    """Everything a row's evaluation reads: the namespace of field paths."""

    config: Config
    scenario: Scenario
    online: OnlineSettings = OnlineSettings()
    ga: GASettings = GASettings()


# ---------------------------------------------------------------------------
# Field paths.

_PATH_RE = re.compile(
    r"^\s*([A-Za-z_]\w*(?:\s*\.\s*[A-Za-z_]\w*)*)\s*"
    r"(?:\[\s*(-?\d+(?:\s*,\s*-?\d+)*)\s*\])?\s*$"
)


class FieldPath(NamedTuple):
    """A parsed dotted path: ``root.attr.attr[i, j]``."""

    text: str
    root: str
    attrs: tuple[str, ...]
    index: tuple[int, ...] | None


def parse_path(text: str) -> FieldPath:
    """Parse ``"sensors.ranges_mm[1]"``; Config paths may omit ``config.``.

    Raises:
        SweepError: the path is not ``name(.name)*`` with an optional index.
    """
    if not isinstance(text, str):
        raise SweepError(f"field path must be a string, got {text!r}")
    match = _PATH_RE.match(text)
    if not match:
        raise SweepError(
            f"field path {text!r} is not of the form a.b.c or a.b[i] or a.b[i,j]"
        )
    names = tuple(n.strip() for n in match.group(1).split("."))
    index = None
    if match.group(2) is not None:
        index = tuple(int(i) for i in match.group(2).split(","))
    if names[0] in ROOTS:
        root, attrs = names[0], names[1:]
    else:
        root, attrs = "config", names
    if not attrs:
        raise SweepError(f"field path {text!r} names a group, not a field")
    return FieldPath(text.strip(), root, attrs, index)


def _data_field_names(obj: Any) -> set[str]:
    """The fields of a registered dataclass that hold pytree leaves."""
    names = set()
    for key_path, _ in jax.tree_util.tree_flatten_with_path(obj)[0]:
        first = key_path[0]
        names.add(getattr(first, "name", None))
    return names


class FieldInfo(NamedTuple):
    """What a path points at in a given target."""

    path: FieldPath
    static: bool
    shape: tuple[int, ...]
    value: Any


def resolve(target: SweepTarget, path: FieldPath | str) -> FieldInfo:
    """Find the field a path names and check it can be swept.

    Raises:
        SweepError: unknown field, a group rather than a number, a non-numeric
            field, an index on a static field, or an index of the wrong length
            or out of range; the message names the path.
    """
    path = parse_path(path) if isinstance(path, str) else path
    obj: Any = getattr(target, path.root)
    static = False
    where = path.root
    for name in path.attrs:
        if not dataclasses.is_dataclass(obj):
            raise SweepError(f"unknown field {path.text!r}: {where} has no fields")
        fields = [f.name for f in dataclasses.fields(obj)]
        if name not in fields:
            raise SweepError(
                f"unknown field {path.text!r}: {where} has no field {name!r} "
                f"(fields: {', '.join(fields)})"
            )
        static = name not in _data_field_names(obj)
        obj = getattr(obj, name)
        where = f"{where}.{name}"
    if dataclasses.is_dataclass(obj):
        raise SweepError(f"field {path.text!r} is a group, not a number")
    if obj is None:
        raise SweepError(f"field {path.text!r} is not set in this configuration")
    if static:
        if isinstance(obj, bool) or not isinstance(obj, int | float):
            raise SweepError(
                f"field {path.text!r} is not numeric (it is {obj!r}): cannot sweep it"
            )
        if path.index is not None:
            raise SweepError(f"field {path.text!r}: a static number takes no index")
        return FieldInfo(path, True, (), obj)
    if isinstance(obj, bool) or isinstance(obj, str):
        raise SweepError(f"field {path.text!r} is not numeric (it is {obj!r})")
    # jnp (not np): the leaf may be a tracer when called inside a row.
    dtype = jnp.result_type(obj)
    if not jnp.issubdtype(dtype, jnp.number):
        raise SweepError(f"field {path.text!r} is not numeric (dtype {dtype})")
    shape = tuple(jnp.shape(obj))
    if path.index is not None:
        if len(path.index) != len(shape):
            raise SweepError(
                f"field {path.text!r}: {len(path.index)} index(es) for an array "
                f"of shape {shape}"
            )
        for i, n in zip(path.index, shape, strict=True):
            if not -n <= i < n:
                raise SweepError(
                    f"field {path.text!r}: index {i} out of range for shape {shape}"
                )
    return FieldInfo(path, False, shape, obj)


def _replace_at(obj: Any, attrs: Sequence[str], fn: Callable[[Any], Any]) -> Any:
    """Copy of nested frozen dataclasses with ``fn`` applied to one field."""
    name = attrs[0]
    old = getattr(obj, name)
    new = fn(old) if len(attrs) == 1 else _replace_at(old, attrs[1:], fn)
    return dataclasses.replace(obj, **{name: new})


def set_field(
    target: SweepTarget, path: FieldPath | str, value: Any, mode: str = "set"
) -> SweepTarget:
    """A copy of ``target`` with one field set to (or scaled by) ``value``.

    Traceable for data fields: ``value`` may be a tracer (the sweep's rows).
    Without an index, ``"set"`` fills a whole array with ``value``.
    """
    info = resolve(target, path)
    path = info.path
    if mode not in MODES:
        raise SweepError(f"field {path.text!r}: mode must be one of {MODES}")
    if info.static:
        number = value * info.value if mode == "scale" else value
        kind = type(info.value)
        if kind is int:
            if float(number) != int(number):
                raise SweepError(
                    f"field {path.text!r} is an integer, got {float(number)!r}"
                )
            number = int(number)
        return _replace_at(target, (path.root, *path.attrs), lambda _: kind(number))

    def update(old):
        old_arr = jnp.asarray(old)
        dtype = old_arr.dtype
        if not jnp.issubdtype(dtype, jnp.floating):
            dtype = jnp.result_type(float)
        old_arr = old_arr.astype(dtype)
        v = jnp.asarray(value, dtype)
        if path.index is None:
            return (
                old_arr * v if mode == "scale" else jnp.broadcast_to(v, old_arr.shape)
            )
        cur = old_arr[path.index]
        return old_arr.at[path.index].set(cur * v if mode == "scale" else v)

    return _replace_at(target, (path.root, *path.attrs), update)


def keep_avoid_universe(target: SweepTarget, base: SweepTarget) -> SweepTarget:
    """Rescale the avoidance memberships of each input with its sensor range.

    Multiplies the centres and widths of input ``i`` by ``R_i / R_i^base``
    (``R`` from :func:`kdiff.sensors.input_ranges`), so the default sets stay at
    ``(0, R/2, R)`` with width ``R/4`` over the new universe ``[0, R]``. Exact
    (multiplication by 1.0) where a range is unchanged.
    """
    ratio = sensors.input_ranges(target.config.sensors) / sensors.input_ranges(
        base.config.sensors
    )
    avoid = target.config.controller.avoid
    dtype = jnp.result_type(jnp.asarray(avoid.centers).dtype, float)
    ratio = ratio.astype(dtype)[:, None]
    avoid = dataclasses.replace(
        avoid,
        centers=jnp.asarray(avoid.centers, dtype) * ratio,
        widths=jnp.asarray(avoid.widths, dtype) * ratio,
    )
    ctrl = dataclasses.replace(target.config.controller, avoid=avoid)
    return dataclasses.replace(
        target, config=dataclasses.replace(target.config, controller=ctrl)
    )


DERIVED: dict[str, Callable[[SweepTarget, SweepTarget], SweepTarget]] = {
    "avoid_universe": keep_avoid_universe,
}


# ---------------------------------------------------------------------------
# Axes and designs.


@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept field.

    Give either ``values`` (explicit points) or ``low``/``high`` (a range:
    ``num`` evenly spaced grid points, or the interval random and Latin
    hypercube designs sample). ``log`` spaces or samples the range
    geometrically (``low > 0``).

    Attributes:
        path: dotted field path (see :func:`parse_path`).
        values: explicit values.
        low: range start.
        high: range end, ``>= low``.
        num: grid points over ``[low, high]`` (grid designs).
        log: geometric spacing / log-uniform sampling.
        mode: ``"set"`` the field to the value or ``"scale"`` it by the value.
        name: column name in the table (default: the path).
    """

    path: str
    values: tuple[float, ...] | None = None
    low: float | None = None
    high: float | None = None
    num: int | None = None
    log: bool = False
    mode: str = "set"
    name: str | None = None

    def __post_init__(self):
        label = f"axis {self.path!r}"
        parse_path(self.path)
        if not isinstance(self.log, bool):
            raise SweepError(f"{label}: log must be true or false, got {self.log!r}")
        if self.name is not None and not isinstance(self.name, str):
            raise SweepError(f"{label}: name must be a string, got {self.name!r}")
        if self.mode not in MODES:
            raise SweepError(f"{label}: mode must be one of {MODES}, got {self.mode!r}")
        if self.values is not None:
            if self.low is not None or self.high is not None:
                raise SweepError(f"{label}: give either values or low/high, not both")
            vals = tuple(_number(f"{label} values", v) for v in _as_list(self.values))
            if not vals:
                raise SweepError(f"{label}: values is empty")
            object.__setattr__(self, "values", vals)
        else:
            if self.low is None or self.high is None:
                raise SweepError(f"{label}: give values, or both low and high")
            lo = _number(f"{label} low", self.low)
            hi = _number(f"{label} high", self.high)
            if hi < lo:
                raise SweepError(f"{label}: empty range, low={lo!r} > high={hi!r}")
            if self.log and lo <= 0:
                raise SweepError(f"{label}: a log range needs low > 0, got {lo!r}")
            object.__setattr__(self, "low", lo)
            object.__setattr__(self, "high", hi)
            if self.num is not None and (
                isinstance(self.num, bool) or not isinstance(self.num, int)
            ):
                raise SweepError(f"{label}: num must be an integer, got {self.num!r}")
            if self.num is not None and self.num < 1:
                raise SweepError(f"{label}: num must be >= 1, got {self.num!r}")
        if self.name is None:
            object.__setattr__(self, "name", parse_path(self.path).text)

    def grid_values(self) -> np.ndarray:
        """The axis's grid points, float64."""
        if self.values is not None:
            return np.asarray(self.values, dtype=float)
        if self.num is None:
            raise SweepError(f"axis {self.path!r}: a grid over low/high needs num")
        space = np.geomspace if self.log else np.linspace
        return space(self.low, self.high, self.num)

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map uniform samples in [0, 1) onto the axis (values: by stratum)."""
        if self.values is not None:
            vals = np.asarray(self.values, dtype=float)
            idx = np.minimum((u * len(vals)).astype(int), len(vals) - 1)
            return vals[idx]
        if self.log:
            lo, hi = math.log(self.low), math.log(self.high)
            return np.exp(lo + u * (hi - lo))
        return self.low + u * (self.high - self.low)


def _as_list(values) -> list:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence):
        raise SweepError(f"values must be a list of numbers, got {values!r}")
    return list(values)


def _number(label: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise SweepError(f"{label}: {value!r} is not a number")
    v = float(value)
    if not math.isfinite(v):
        raise SweepError(f"{label}: {value!r} is not a finite number")
    return v


def grid(axes: Sequence[Axis]) -> dict[str, np.ndarray]:
    """Cartesian product of the axes' grid points (first axis varies slowest)."""
    if not axes:
        return {}
    mesh = np.meshgrid(*(a.grid_values() for a in axes), indexing="ij")
    return {a.name: m.reshape(-1) for a, m in zip(axes, mesh, strict=True)}


def random_design(
    key: jax.Array, axes: Sequence[Axis], num: int
) -> dict[str, np.ndarray]:
    """``num`` independent uniform (or log-uniform) samples of the axes."""
    _check_num(num)
    u = np.asarray(jax.random.uniform(key, (num, len(axes)), jnp.float32), float)
    return {a.name: a.from_unit(u[:, i]) for i, a in enumerate(axes)}


def latin_hypercube(
    key: jax.Array, axes: Sequence[Axis], num: int
) -> dict[str, np.ndarray]:
    """A Latin-hypercube sample: each axis's ``num`` strata hold one point each.

    Point ``j`` of axis ``i`` lies in stratum ``perm_i[j]`` of ``num`` equal
    strata of ``[0, 1)`` (uniform within it), mapped onto the axis; the
    permutations are independent across axes.
    """
    _check_num(num)
    k_perm, k_jitter = jax.random.split(key)
    perms = np.stack(
        [
            np.asarray(jax.random.permutation(k, num))
            for k in jax.random.split(k_perm, max(len(axes), 1))
        ]
    )[: len(axes)]
    jitter = np.asarray(
        jax.random.uniform(k_jitter, (len(axes), num), jnp.float32), float
    )
    u = (perms + jitter) / num
    u = np.minimum(u, np.nextafter(1.0, 0.0))
    return {a.name: a.from_unit(u[i]) for i, a in enumerate(axes)}


def _check_num(num) -> None:
    if isinstance(num, bool) or not isinstance(num, int) or num < 1:
        raise SweepError(f"sweep samples must be an integer >= 1, got {num!r}")


# ---------------------------------------------------------------------------
# Specification.


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A whole sweep: what to vary, over which scenarios, evaluated how.

    Attributes:
        config: the base configuration.
        scenarios: a batched :class:`Scenario` (leading axis S).
        axes: the swept fields.
        method: ``"grid"``, ``"random"`` or ``"lhs"`` (Latin hypercube).
        samples: points of a random or LHS design (static axes are crossed
            with them as a grid).
        seed: key of random/LHS designs (``jax.random.key(seed)``).
        evaluator: ``"rollout"`` (:func:`kdiff.sim.rollout`), ``"online"``
            (:func:`kdiff.online.online_rollout`) or ``"ga"`` (a GA per row).
        online: settings of the online rule.
        ga: settings of the GA.
        derive: derived-field hooks applied to every row (:data:`DERIVED`).
        chunk_size: rows per device per call; 0 picks one from the sweep alone
            (never from the device count, which keeps results identical on any
            number of devices): ``ceil(rows / 8)``, at most 2048 rollouts in
            flight per device.
        shortest_path: add ``shortest_mm`` (exact shortest collision-free path,
            :mod:`kdiff.shortest_path`) and ``excess_shortest`` columns.
    """

    config: Config
    scenarios: Scenario
    axes: tuple[Axis, ...]
    method: str = "grid"
    samples: int | None = None
    seed: int = 0
    evaluator: str = "rollout"
    online: OnlineSettings = OnlineSettings()
    ga: GASettings = GASettings()
    derive: tuple[str, ...] = ("avoid_universe",)
    chunk_size: int = 0
    shortest_path: bool = False

    def __post_init__(self):
        object.__setattr__(self, "axes", tuple(self.axes))
        object.__setattr__(self, "derive", tuple(self.derive))
        if self.method not in METHODS:
            raise SweepError(
                f"sweep.method must be one of {METHODS}, got {self.method!r}"
            )
        if self.evaluator not in EVALUATORS:
            raise SweepError(
                f"sweep.evaluator must be one of {EVALUATORS}, got {self.evaluator!r}"
            )
        if self.method != "grid":
            _check_num(self.samples)
        elif self.samples is not None:
            raise SweepError(
                f"sweep.samples={self.samples!r} is only used by the random and "
                f"lhs methods, not by a grid"
            )
        _check_int("sweep.seed", self.seed, 0)
        if not isinstance(self.shortest_path, bool):
            raise SweepError(
                f"sweep.shortest_path must be true or false, got {self.shortest_path!r}"
            )
        for name in self.derive:
            if name not in DERIVED:
                raise SweepError(
                    f"sweep.derive: unknown hook {name!r} (known: {sorted(DERIVED)})"
                )
        if isinstance(self.chunk_size, bool) or not isinstance(self.chunk_size, int):
            raise SweepError(
                f"sweep.chunk_size must be an integer, got {self.chunk_size!r}"
            )
        if self.chunk_size < 0:
            raise SweepError(f"sweep.chunk_size must be >= 0, got {self.chunk_size!r}")
        if self.scenarios.start.ndim != 2:
            raise SweepError("scenarios must be a batch (leading axis): use stack()")
        names = [a.name for a in self.axes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SweepError(f"axis names must be unique, repeated: {dup}")
        reserved = set(_ID_COLUMNS) | set(METRIC_COLUMNS) | set(_DERIVED_COLUMNS)
        clash = sorted(set(names) & reserved)
        if clash:
            raise SweepError(f"axis names clash with table columns: {clash}")
        if self.scenarios.start.shape[0] < 1:
            raise SweepError("scenarios: the batch is empty")
        base = self.base_target()
        try:
            _validate_target(
                SweepTarget(self.config, self.scenarios, self.online, self.ga),
                self.evaluator,
            )
        except SweepError:
            raise
        except ValueError as e:
            raise SweepError(f"base configuration: {e}") from None
        for axis in self.axes:
            resolve(base, axis.path)
        _validate_extremes(self)

    @property
    def num_scenarios(self) -> int:
        return int(self.scenarios.start.shape[0])

    def base_target(self, scenario_index: int = 0) -> SweepTarget:
        sc = jax.tree_util.tree_map(lambda x: x[scenario_index], self.scenarios)
        return SweepTarget(self.config, sc, self.online, self.ga)

    def static_axes(self) -> tuple[Axis, ...]:
        base = self.base_target()
        return tuple(a for a in self.axes if resolve(base, a.path).static)

    def traced_axes(self) -> tuple[Axis, ...]:
        base = self.base_target()
        return tuple(a for a in self.axes if not resolve(base, a.path).static)

    def describe(self) -> dict:
        """A JSON-ready description (used for provenance and the fingerprint)."""

        def tolist(x):
            return np.asarray(x).tolist()

        return {
            "config": config_mod.to_dict(self.config),
            "scenarios": {
                f.name: tolist(getattr(self.scenarios, f.name))
                for f in dataclasses.fields(Scenario)
            },
            "axes": [dataclasses.asdict(a) for a in self.axes],
            "method": self.method,
            "samples": self.samples,
            "seed": self.seed,
            "evaluator": self.evaluator,
            "online": dataclasses.asdict(self.online),
            "ga": dataclasses.asdict(self.ga),
            "derive": list(self.derive),
            "shortest_path": self.shortest_path,
            "dtype": str(jnp.asarray(self.scenarios.start).dtype),
        }

    def fingerprint(self) -> str:
        """Hash of everything that determines the table (not chunking/devices).

        Covers :meth:`describe`, every leaf and static field of the config and
        the scenarios, and the kdiff version; not the code itself, so delete
        an output directory after changing the simulator.
        """
        from kdiff import __version__

        digest = hashlib.sha256(__version__.encode())
        text = json.dumps(self.describe(), sort_keys=True, default=str)
        digest.update(text.encode())
        leaves, treedef = jax.tree_util.tree_flatten((self.config, self.scenarios))
        digest.update(str(treedef).encode())
        for leaf in leaves:
            a = np.asarray(leaf)
            digest.update(f"{a.dtype}{a.shape}".encode())
            digest.update(np.ascontiguousarray(a).tobytes())
        return digest.hexdigest()


def _validate_extremes(spec: SweepSpec) -> None:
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
                t = _apply_point(base, [axis], {axis.name: v}, spec.derive)
                _validate_target(t, spec.evaluator)
            except ValueError as e:  # SweepError included
                raise SweepError(f"axis {axis.path!r} = {v!r}: {e}") from None


def _validate_target(t: SweepTarget, evaluator: str) -> None:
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


def design(spec: SweepSpec) -> dict[str, np.ndarray]:
    """The sweep's points, one array per axis name (all of the same length N).

    Static axes are crossed as a grid with the design of the traced axes
    (first static axis slowest, the traced design fastest).
    """
    static, traced = spec.static_axes(), spec.traced_axes()
    if spec.method == "grid":
        inner = grid(traced)
    elif spec.method == "random":
        inner = random_design(jax.random.key(spec.seed), traced, spec.samples)
    else:
        inner = latin_hypercube(jax.random.key(spec.seed), traced, spec.samples)
    n_inner = len(next(iter(inner.values()))) if inner else 1
    outer = grid(static)
    n_outer = len(next(iter(outer.values()))) if outer else 1
    points = {}
    for a in spec.axes:
        if a.name in outer:
            points[a.name] = np.repeat(outer[a.name], n_inner)
        else:
            points[a.name] = np.tile(inner[a.name], n_outer)
    return points


# ---------------------------------------------------------------------------
# Evaluation of one row.

_ID_COLUMNS = ("point", "scenario")
_DERIVED_COLUMNS = (
    "success",
    "straight_mm",
    "excess_straight",
    "shortest_mm",
    "excess_shortest",
)


def _apply_point(
    base: SweepTarget,
    axes: Sequence[Axis],
    values: dict,
    derive: Sequence[str],
) -> SweepTarget:
    """Assign a row's values: non-controller axes, derived hooks, controller."""
    target = base
    ctrl_axes = [a for a in axes if parse_path(a.path).attrs[0] == "controller"]
    other = [a for a in axes if a not in ctrl_axes]
    for a in other:
        target = set_field(target, a.path, values[a.name], a.mode)
    for name in derive:
        target = DERIVED[name](target, base)
    for a in ctrl_axes:
        target = set_field(target, a.path, values[a.name], a.mode)
    return target


def _metrics_dict(metrics: sim.Metrics) -> dict:
    return dict(metrics._asdict())


def _evaluate_rollout(target: SweepTarget, key: jax.Array) -> dict:
    del key
    return _metrics_dict(sim.metrics_only(target.config, target.scenario))


def _evaluate_online(target: SweepTarget, key: jax.Array) -> dict:
    del key
    s = target.online
    _, metrics, ctrl = online.online_rollout(
        target.config, target.scenario, s.eps, s.method, s.adapt
    )
    base = target.config.controller
    change = jnp.maximum(
        jnp.max(jnp.abs(ctrl.avoid.conclusions - base.avoid.conclusions)),
        jnp.max(jnp.abs(ctrl.goal.conclusions - base.goal.conclusions)),
    )
    return _metrics_dict(metrics) | {"online_max_change_mm_s": change}


def _evaluate_ga(target: SweepTarget, key: jax.Array) -> dict:
    cfg, sc, s = target.config, target.scenario, target.ga
    params = s.params()
    shape = cfg.controller.avoid.conclusions.shape
    x0 = jnp.asarray(cfg.controller.avoid.conclusions).reshape(-1)

    def cost(x):
        return objective.conclusion_cost(Conclusions(avoid=x.reshape(shape)), cfg, sc)

    fitness = jax.vmap(cost)
    init_key, run_key = jax.random.split(key)
    state = ga.init(init_key, x0, params, fitness, init_std=s.init_std)
    initial_cost = state.fitness[0]
    generations = s.generations(cfg.sim.max_steps)
    state, _ = ga.run(run_key, state, params, fitness, generations)
    best = config_mod.with_conclusions(
        cfg, Conclusions(avoid=state.best_params.reshape(shape))
    )
    metrics = sim.metrics_only(best, sc)
    return _metrics_dict(metrics) | {
        "ga_initial_cost": initial_cost,
        "ga_best_cost": state.best_fitness,
        "ga_evaluations": state.evaluations,
    }


_EVALUATE = {
    "rollout": _evaluate_rollout,
    "online": _evaluate_online,
    "ga": _evaluate_ga,
}


def rollouts_in_flight(spec_or_target, evaluator: str) -> int:
    """Rollouts one row runs at once (the GA evaluates a population)."""
    if evaluator == "ga":
        return int(spec_or_target.ga.population_size)
    return 1


def robot_steps_per_row(target: SweepTarget, evaluator: str) -> int:
    """Robot-steps one row simulates (every rollout runs its full budget)."""
    steps = target.config.sim.max_steps
    if evaluator == "ga":
        s = target.ga
        evaluations = s.population_size + s.generations(steps) * (
            s.population_size - s.num_elites
        )
        return (evaluations + 1) * steps  # + the final rollout of the best
    return steps


def make_row_fn(
    base: SweepTarget,
    axes: Sequence[Axis],
    evaluator: str,
    derive: Sequence[str] = ("avoid_universe",),
) -> Callable:
    """The single-row function ``(values, scenario, point, scen_id) -> dict``.

    ``base`` carries the static values of its group; ``values`` holds one
    scalar per traced axis. The row key (GA) is
    ``fold_in(fold_in(key(ga.seed), point), scen_id)``.
    """
    evaluate = _EVALUATE[evaluator]
    axes = tuple(axes)

    def row(values: dict, scenario: Scenario, point, scen_id) -> dict:
        start = dataclasses.replace(base, scenario=scenario)
        target = _apply_point(start, axes, values, derive)
        key = jax.random.fold_in(
            jax.random.fold_in(jax.random.key(base.ga.seed), point), scen_id
        )
        out = evaluate(target, key)
        sc = target.scenario
        out["straight_mm"] = sim.safe_norm(sc.target - sc.start[:2])
        return out

    return row


# ---------------------------------------------------------------------------
# Devices.


def make_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D mesh ``("batch",)`` over ``devices`` (default: every device).

    Built with the ``Mesh`` constructor, whose axis type is Auto. Recent
    ``jax.make_mesh`` defaults to Explicit axes, under which shard_map
    rejects inputs that are not already sharded and ``jit(vmap(rollout))``
    under ``jax.set_mesh`` fails inside the rollout ("Resource axis ... not
    found in mesh"), as checked with jax 0.10; the rows need no explicit
    sharding in types.
    """
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devices), (MESH_AXIS,))


def initialize_distributed(
    coordinator_address: str, num_processes: int, process_id: int, timeout_s: int = 60
) -> None:
    """Join a multi-process JAX run (call before any other JAX use).

    Selects gloo for the CPU backend's cross-process collectives (GPUs use
    NCCL whatever this says) and calls ``jax.distributed.initialize``. Every
    process then sees the devices of all processes in ``jax.devices()``; run
    the same :func:`run_sweep` (same spec, same ``out_dir`` on a shared file
    system) in each. From the command line, on each of N hosts::

        python -m kdiff sweep spec.toml --out /shared/run \\
            --coordinator host0:12345 --num-processes N --process-id I

    Args:
        coordinator_address: ``host:port`` of process 0, reachable by all.
        num_processes: processes in the run.
        process_id: this process, ``0 <= process_id < num_processes``.
        timeout_s: how long to wait for every process to join.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        initialization_timeout=timeout_s,
    )


def _global_array(host: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full."""
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(
            np.asarray, multihost_utils.process_allgather(tree, tiled=True)
        )
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def sharded_batch_fn(row_fn: Callable, mesh: Mesh) -> Callable:
    """``jit(shard_map(vmap(row_fn)))``: each device vmaps its block of rows."""
    spec = PartitionSpec(MESH_AXIS)
    body = jax.vmap(row_fn)
    # check_vma=False: the rows are independent (no collectives), and the
    # rollout's scan starts from constant (unvarying) carries, which the
    # varying-axis check would otherwise reject.
    return jax.jit(
        jax.shard_map(
            body, mesh=mesh, in_specs=(spec,) * 4, out_specs=spec, check_vma=False
        )
    )


# ---------------------------------------------------------------------------
# Chunk store (resume).


class ChunkInfo(NamedTuple):
    """Passed to ``on_chunk`` after each chunk is stored."""

    index: int  # chunk number in this run, from 0
    num_chunks: int  # chunks this run computes
    rows: np.ndarray  # global row indices of the chunk
    rows_done: int  # rows finished in total (this run and earlier ones)
    rows_total: int
    seconds: float  # wall time of the chunk


class ChunkStore:
    """Finished rows of a sweep on disk: ``manifest.json`` + ``chunks/*.npz``."""

    def __init__(self, out_dir: str, fingerprint: str, num_rows: int, writer: bool):
        self.dir = os.path.join(out_dir, "chunks")
        self.manifest = os.path.join(out_dir, "manifest.json")
        self.fingerprint = fingerprint
        self.num_rows = num_rows
        self.writer = writer
        if os.path.exists(self.manifest):
            with open(self.manifest) as fh:
                meta = json.load(fh)
            if meta.get("kind") != _MANIFEST_KIND or meta.get("fingerprint") != (
                fingerprint
            ):
                raise SweepError(
                    f"{out_dir} holds another sweep (fingerprint differs); delete "
                    f"it or choose another output directory"
                )
        elif writer:
            os.makedirs(self.dir, exist_ok=True)
            provenance.write_json_atomic(
                self.manifest,
                {"kind": _MANIFEST_KIND, "fingerprint": fingerprint, "rows": num_rows},
            )

    def load(self) -> dict[str, np.ndarray] | None:
        """All stored rows as columns (with ``row``), or None if there are none."""
        if not os.path.isdir(self.dir):
            return None
        parts = []
        for name in sorted(os.listdir(self.dir)):
            if name.startswith("chunk-") and name.endswith(".npz"):
                with np.load(os.path.join(self.dir, name), allow_pickle=False) as f:
                    parts.append({k: f[k] for k in f.files})
        if not parts:
            return None
        keys = parts[0].keys()
        return {k: np.concatenate([p[k] for p in parts]) for k in keys}

    def write(self, rows: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        """Store one finished chunk atomically (a reader never sees half)."""
        if not self.writer:
            return
        buf = io.BytesIO()
        np.savez(buf, row=rows, **columns)
        name = f"chunk-{int(rows[0]):09d}-{len(rows):07d}.npz"
        provenance.write_bytes_atomic(os.path.join(self.dir, name), buf.getvalue())


# ---------------------------------------------------------------------------
# The runner.


class SweepResult(NamedTuple):
    """What :func:`run_sweep` returns."""

    table: dict[str, np.ndarray]  # column -> (rows,), in row order
    info: dict  # rows, chunks, devices, processes, timings, robot-steps


class _Group(NamedTuple):
    """Points sharing their static values: one compiled batch function."""

    key: tuple  # the static values
    base: SweepTarget  # the base target with the group's static values set
    points: np.ndarray  # point indices, ascending


# Compiled batch functions of recent sweeps, so that running the same sweep
# again (a resume, a notebook cell, a test) does not compile again. Keyed by
# everything the program depends on: the spec's fingerprint (the base config
# and settings are constants of the program), the group's static values, the
# devices, the padded chunk size and the compiler options.
_COMPILED: dict[tuple, Any] = {}
_COMPILED_MAX = 16
_COMPILED_LOCK = threading.Lock()


def _groups(spec: SweepSpec, points: dict[str, np.ndarray]) -> list[_Group]:
    """The design's points grouped by their static values, in design order."""
    static = spec.static_axes()
    num_points = len(next(iter(points.values()))) if points else 1
    members: dict[tuple, list[int]] = {}
    for p in range(num_points):
        members.setdefault(tuple(points[a.name][p] for a in static), []).append(p)
    groups = []
    for values, pts in members.items():
        base = spec.base_target()
        for a, v in zip(static, values, strict=True):
            base = set_field(base, a.path, v, a.mode)
        groups.append(_Group(values, base, np.asarray(pts)))
    return groups


def _chunk_size(spec: SweepSpec, group_rows: int, width: int) -> int:
    """Rows per device per call: from the sweep alone, never the device count."""
    if spec.chunk_size:
        return spec.chunk_size
    cap = max(1, DEFAULT_ROLLOUTS_PER_DEVICE // width)
    return int(min(cap, max(1, -(-group_rows // TARGET_CHUNKS))))


def run_sweep(
    spec: SweepSpec,
    out_dir: str | None = None,
    *,
    devices: Sequence | None = None,
    progress: bool = True,
    on_chunk: Callable[[ChunkInfo], None] | None = None,
    log: Callable[[str], None] = print,
    compile_workers: int | None = None,
    compiler_options: dict | None = None,
) -> SweepResult:
    """Evaluate every (point, scenario) row of a sweep; resumable with out_dir.

    Args:
        spec: the sweep.
        out_dir: if given, every chunk is stored there atomically as soon as
            it is done and reused by a restarted run of the same spec, and
            ``sweep.csv`` + ``sweep.json`` are written at the end (process 0).
        devices: devices to shard over (default ``jax.devices()``: every
            device of every process).
        progress: log one line per chunk (process 0 only).
        on_chunk: called with a :class:`ChunkInfo` after each chunk is stored
            (a progress bar, or a test stopping the run).
        log: where the progress lines go.
        compile_workers: threads compiling the batch functions of the groups
            of static values concurrently (default: one per CPU).
        compiler_options: XLA options of every batch function, e.g.
            ``{"xla_backend_optimization_level": 1}``, which halves the CPU
            compile time of the GA evaluator at the same run time. The table
            is the same on any device count for the same options (not
            necessarily across options).

    Returns:
        ``SweepResult(table, info)``; row ``r`` is point ``r // S`` and scenario
        ``r % S`` (S scenarios), columns as described in the module docstring.
    """
    t_start = time.perf_counter()
    mesh = make_mesh(devices)
    num_devices = mesh.devices.size
    sharding = NamedSharding(mesh, PartitionSpec(MESH_AXIS))
    points = design(spec)
    num_points = len(next(iter(points.values()))) if points else 1
    num_sc = spec.num_scenarios
    num_rows = num_points * num_sc
    traced = spec.traced_axes()
    writer = jax.process_index() == 0
    store = None
    if out_dir is not None:
        if writer:
            os.makedirs(out_dir, exist_ok=True)
        store = ChunkStore(out_dir, spec.fingerprint(), num_rows, writer)
    results: list[dict[str, np.ndarray]] = []
    done = np.zeros(num_rows, bool)
    stored = store.load() if store is not None else None
    if stored is not None:
        done[stored["row"]] = True
        results.append(stored)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        # Every process must plan the same chunks. Each read the store before
        # this collective and process 0 writes only after it, so they agree
        # unless out_dir is not shared.
        first = np.asarray(multihost_utils.broadcast_one_to_all(done))
        if not np.array_equal(first, done):
            raise SweepError(
                f"process {jax.process_index()} sees other finished rows in "
                f"{out_dir} than process 0: resume needs a shared out_dir"
            )
    resumed = int(done.sum())
    point_ids = np.repeat(np.arange(num_points), num_sc)
    scen_ids = np.tile(np.arange(num_sc), num_points)
    scen_np = jax.tree_util.tree_map(np.asarray, spec.scenarios)
    dtype = scen_np.start.dtype

    def chunk_inputs(rows: np.ndarray, size: int):
        # Pad with copies of the first row: every device always runs
        # chunk_size rows, whatever the device count (bitwise identical).
        padded = np.concatenate([rows, np.repeat(rows[:1], size - len(rows))])
        p, sc = point_ids[padded], scen_ids[padded]
        inputs = (
            {a.name: points[a.name][p].astype(dtype) for a in traced},
            jax.tree_util.tree_map(lambda x: x[sc], scen_np),
            p.astype(np.int32),
            sc.astype(np.int32),
        )
        return jax.tree_util.tree_map(
            lambda x: _global_array(np.ascontiguousarray(x), sharding), inputs
        )

    plan = []  # (group, chunks of pending rows, padded chunk size, steps/row)
    for group in _groups(spec, points):
        rows = (group.points[:, None] * num_sc + np.arange(num_sc)).reshape(-1)
        pending = rows[~done[rows]]
        if not len(pending):
            continue
        width = rollouts_in_flight(group.base, spec.evaluator)
        size = _chunk_size(spec, len(rows), width) * num_devices
        chunks = [pending[i : i + size] for i in range(0, len(pending), size)]
        plan.append(
            (group, chunks, size, robot_steps_per_row(group.base, spec.evaluator))
        )
    num_chunks = sum(len(c) for _, c, _, _ in plan)

    fingerprint = spec.fingerprint()
    mesh_ids = tuple(int(d.id) for d in mesh.devices.flat)
    options_key = json.dumps(compiler_options, sort_keys=True, default=str)

    def compile_group(item):
        group, chunks, size, _ = item
        key = (fingerprint, group.key, mesh_ids, size, options_key)
        if key in _COMPILED:
            return _COMPILED[key]
        row_fn = make_row_fn(group.base, traced, spec.evaluator, spec.derive)
        fn = sharded_batch_fn(row_fn, mesh)
        compiled = fn.lower(*chunk_inputs(chunks[0], size)).compile(compiler_options)
        with _COMPILED_LOCK:
            _COMPILED[key] = compiled
            while len(_COMPILED) > _COMPILED_MAX:
                _COMPILED.pop(next(iter(_COMPILED)))
        return compiled

    # One compiled batch function per group of static values. XLA compiles
    # release the GIL: compile them all at once in threads (the first group
    # runs as soon as its own is ready).
    workers = max(1, min(len(plan), compile_workers or os.cpu_count() or 1))
    rows_done, index, compile_s, robot_steps = resumed, 0, 0.0, 0
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        compiled = [pool.submit(compile_group, item) for item in plan]
        try:
            for (_, chunks, size, steps), future in zip(plan, compiled, strict=True):
                t0 = time.perf_counter()
                fn = future.result()
                compile_s += time.perf_counter() - t0
                for rows in chunks:
                    t0 = time.perf_counter()
                    out = _to_host(fn(*chunk_inputs(rows, size)))
                    out = {k: v[: len(rows)] for k, v in out.items()}
                    if store is not None:
                        store.write(rows, out)
                    results.append({"row": rows, **out})
                    seconds = time.perf_counter() - t0
                    robot_steps += len(rows) * steps
                    rows_done += len(rows)
                    chunk = ChunkInfo(
                        index, num_chunks, rows, rows_done, num_rows, seconds
                    )
                    if progress and writer:
                        log(
                            f"sweep: chunk {index + 1}/{num_chunks}, {len(rows)} "
                            f"rows in {seconds:.2f} s ({rows_done}/{num_rows} done)"
                        )
                    if on_chunk is not None:
                        on_chunk(chunk)
                    index += 1
        except BaseException:
            # An interrupted run (an exception from on_chunk, Ctrl-C) does not
            # wait for compilations it will never use.
            for future in compiled:
                future.cancel()
            raise
    table = _assemble(spec, points, results, num_rows, num_sc)
    info = {
        "rows": num_rows,
        "points": num_points,
        "scenarios": num_sc,
        "evaluator": spec.evaluator,
        "rows_resumed": resumed,
        "rows_computed": num_rows - resumed,
        "robot_steps_computed": robot_steps,
        "chunks": num_chunks,
        "devices": num_devices,
        "processes": jax.process_count(),
        "wall_s": time.perf_counter() - t_start,
        "compile_wait_s": compile_s,  # waiting for compilation
    }
    if out_dir is not None and writer:
        write_outputs(spec, table, info, out_dir)
    return SweepResult(table, info)


def _assemble(spec, points, results, num_rows, num_sc) -> dict[str, np.ndarray]:
    """The tidy table from the stored and computed chunks, in row order."""
    keys = [k for k in results[0] if k != "row"] if results else []
    merged = {k: np.concatenate([r[k] for r in results]) for k in ["row", *keys]}
    order = np.argsort(merged["row"], kind="stable")
    rows = merged["row"][order]
    unique = np.concatenate([[True], rows[1:] != rows[:-1]]) if len(rows) else rows
    order = order[unique]
    if len(order) != num_rows or not np.array_equal(
        merged["row"][order], np.arange(num_rows)
    ):
        raise RuntimeError("sweep finished with rows missing: report this bug")
    r = np.arange(num_rows)
    table: dict[str, np.ndarray] = {"point": r // num_sc, "scenario": r % num_sc}
    for a in spec.axes:
        table[a.name] = points[a.name][r // num_sc]
    for name in METRIC_COLUMNS:
        table[name] = merged[name][order]
    success = table["reached"].astype(bool) & ~table["collided"].astype(bool)
    table["success"] = success
    straight = merged["straight_mm"][order]
    table["straight_mm"] = straight
    path = table["path_length_mm"].astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        table["excess_straight"] = np.where(success, path / straight - 1.0, np.nan)
    if spec.shortest_path:
        shortest = _shortest_paths(spec, points, num_rows, num_sc)
        table["shortest_mm"] = shortest
        with np.errstate(divide="ignore", invalid="ignore"):
            table["excess_shortest"] = np.where(success, path / shortest - 1.0, np.nan)
    for name in keys:
        if name not in table:
            table[name] = merged[name][order]
    if spec.evaluator == "ga":
        gens = np.zeros(len(r) // num_sc, np.int64)
        steps = np.zeros(len(r) // num_sc, np.int64)
        for group in _groups(spec, points):
            max_steps = group.base.config.sim.max_steps
            gens[group.points] = group.base.ga.generations(max_steps)
            steps[group.points] = max_steps
        table["ga_generations"] = gens[r // num_sc]
        table["ga_robot_steps"] = (
            table["ga_evaluations"].astype(np.int64) * steps[r // num_sc]
        )
    return table


def _shortest_paths(spec: SweepSpec, points, num_rows: int, num_sc: int) -> np.ndarray:
    """Shortest collision-free path per row, cached per distinct scenario."""
    from kdiff.shortest_path import shortest_path_length

    relevant = [
        a
        for a in spec.axes
        if parse_path(a.path).root == "scenario"
        or parse_path(a.path).attrs == ("robot", "radius_mm")
    ]
    cache: dict[tuple, float] = {}
    out = np.empty(num_rows)
    for r in range(num_rows):
        p, s = divmod(r, num_sc)
        key = (s, *(float(points[a.name][p]) for a in relevant))
        if key not in cache:
            t = spec.base_target(s)
            for a in relevant:
                t = set_field(t, a.path, points[a.name][p], a.mode)
            sc = jax.tree_util.tree_map(np.asarray, t.scenario)
            cache[key] = shortest_path_length(
                sc.start[:2],
                sc.target,
                sc.centers,
                sc.sides,
                clearance_mm=float(np.asarray(t.config.robot.radius_mm)),
            )
        out[r] = cache[key]
    return out


# ---------------------------------------------------------------------------
# Output.


def format_value(x) -> str:
    """Shortest round-trip text of a number (float32 stays float32-short)."""
    if isinstance(x, np.bool_ | bool):
        return "1" if x else "0"
    if isinstance(x, np.integer | int):
        return str(int(x))
    if isinstance(x, np.floating):
        return str(x) if np.isfinite(x) else ("nan" if np.isnan(x) else str(float(x)))
    return repr(float(x))


def csv_text(table: dict[str, np.ndarray]) -> str:
    """The table as CSV text (header, then one line per row)."""
    buf = io.StringIO()
    names = list(table)
    buf.write(",".join(names) + "\n")
    columns = [table[n] for n in names]
    for i in range(len(columns[0]) if columns else 0):
        buf.write(",".join(format_value(c[i]) for c in columns) + "\n")
    return buf.getvalue()


def read_csv(path: str) -> dict[str, np.ndarray]:
    """Read a sweep CSV back into float64 columns."""
    with open(path) as fh:
        header = fh.readline().strip().split(",")
        data = np.loadtxt(fh, delimiter=",", ndmin=2) if header else None
    if data is None or data.size == 0:
        return {h: np.zeros(0) for h in header}
    return {h: data[:, i] for i, h in enumerate(header)}


def write_outputs(spec: SweepSpec, table: dict, info: dict, out_dir: str) -> dict:
    """Write ``sweep.csv`` and its provenance sidecar ``sweep.json``."""
    text = csv_text(table)
    csv_path = os.path.join(out_dir, "sweep.csv")
    provenance.write_text_atomic(csv_path, text)
    record = provenance.provenance(
        sweep=spec.describe(),
        run=info,
        csv="sweep.csv",
        csv_sha256=hashlib.sha256(text.encode()).hexdigest(),
        columns=list(table),
    )
    provenance.write_json_atomic(os.path.join(out_dir, "sweep.json"), record)
    return record


# ---------------------------------------------------------------------------
# Aggregation (for plots and reports).


def aggregate(
    table: dict[str, np.ndarray],
    by: Sequence[str],
    value: str,
    *,
    where: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Mean, 95% interval of the mean and quantiles of ``value`` per group.

    Args:
        table: a sweep table.
        by: grouping columns (e.g. the swept axes).
        value: the column to summarise (NaN entries are skipped).
        where: optional row mask.

    Returns:
        Columns ``by...`` (group values, sorted), ``n``, ``mean``, ``ci_low``,
        ``ci_high`` (mean +- 1.96 standard errors), ``q025``, ``median``,
        ``q975``.
    """
    v = np.asarray(table[value], dtype=float)
    mask = np.ones(len(v), bool) if where is None else np.asarray(where, bool)
    cols = np.stack([np.asarray(table[b], dtype=float) for b in by], axis=1)
    keys, group = np.unique(cols, axis=0, return_inverse=True)
    group = group.reshape(-1)
    out = {b: keys[:, i] for i, b in enumerate(by)} | {
        k: [] for k in ("n", "mean", "ci_low", "ci_high", "q025", "median", "q975")
    }
    for g in range(len(keys)):
        x = v[mask & (group == g)]
        x = x[~np.isnan(x)]
        n = len(x)
        mean = float(np.mean(x)) if n else math.nan
        se = float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else 0.0
        q = np.quantile(x, [0.025, 0.5, 0.975]) if n else [math.nan] * 3
        out["n"].append(n)
        out["mean"].append(mean)
        out["ci_low"].append(mean - 1.96 * se)
        out["ci_high"].append(mean + 1.96 * se)
        out["q025"].append(float(q[0]))
        out["median"].append(float(q[1]))
        out["q975"].append(float(q[2]))
    return {k: np.asarray(x) for k, x in out.items()}


# ---------------------------------------------------------------------------
# TOML specifications (the CLI).

_TOML_SECTIONS = ("base", "scenarios", "sweep", "axis", "online", "ga")
_BASE_KEYS = (
    "preset",
    "sensor",
    "layout",
    "gate",
    "integrator",
    "dt_s",
    "max_steps",
    "goal_tolerance_mm",
)
_SWEEP_KEYS = (
    "method",
    "samples",
    "seed",
    "evaluator",
    "derive",
    "chunk_size",
    "shortest_path",
)
_AXIS_KEYS = ("path", "values", "low", "high", "num", "log", "mode", "name")
_SCENARIO_KEYS = (
    "random",
    "seed",
    "num_obstacles",
    "arena_mm",
    "min_distance_mm",
    "lateral_std_mm",
    "list",
)


def _unknown(section: str, table: dict, known: Sequence[str]) -> None:
    for k in table:
        if k not in known:
            raise SweepError(
                f"[{section}]: unknown key {k!r} (known: {', '.join(known)})"
            )


def _section(doc: dict, name: str, kind=dict):
    value = doc.get(name, kind())
    if not isinstance(value, kind):
        raise SweepError(f"[{name}] must be a {'table' if kind is dict else 'list'}")
    return value


def spec_from_toml(doc: dict) -> SweepSpec:
    """Build a :class:`SweepSpec` from a parsed TOML document.

    See ``experiments/sweeps/example.toml`` for the format. Raises SweepError
    (one line naming the field and the value) for unknown sections, keys or
    field paths, non-numeric values, empty or invalid ranges and wrong shapes.
    """
    from kdiff.scenario import make_scenario, random_scenarios, stack

    for k in doc:
        if k not in _TOML_SECTIONS:
            raise SweepError(
                f"unknown section [{k}] (known: {', '.join(_TOML_SECTIONS)})"
            )
    base = _section(doc, "base")
    _unknown("base", base, _BASE_KEYS)
    kwargs = {("name" if k == "preset" else k): v for k, v in base.items()}
    try:
        cfg = config_mod.preset(**kwargs)
    except (TypeError, ValueError) as e:
        raise SweepError(f"[base]: {e}") from None

    sc_doc = _section(doc, "scenarios")
    _unknown("scenarios", sc_doc, _SCENARIO_KEYS)
    radius = float(np.asarray(cfg.robot.radius_mm))
    if "list" in sc_doc:
        items = sc_doc["list"]
        if not isinstance(items, list) or not items:
            raise SweepError("[scenarios].list must be a non-empty array of tables")
        other = sorted(set(sc_doc) - {"list"})
        if other:
            raise SweepError(f"[scenarios]: give either list or random, not {other}")
        scs = []
        for i, item in enumerate(items):
            label = f"[[scenarios.list]] #{i}"
            if not isinstance(item, dict):
                raise SweepError(f"{label} must be a table, got {item!r}")
            _unknown(label, item, ("start", "target", "obstacles"))
            for key in ("start", "target"):
                if key not in item:
                    raise SweepError(f"{label}: missing {key}")
            try:
                scs.append(
                    make_scenario(
                        item["start"],
                        item["target"],
                        item.get("obstacles", ()),
                        robot_radius_mm=radius,
                    )
                )
            except ValueError as e:
                raise SweepError(f"{label}: {e}") from None
        scenarios = stack(scs)
    else:
        num = sc_doc.get("random", 8)
        kwargs = {}
        for key in ("arena_mm", "min_distance_mm", "lateral_std_mm"):
            if key in sc_doc:
                kwargs[key] = _number(f"[scenarios].{key}", sc_doc[key])
        if "num_obstacles" in sc_doc:
            n_obs = sc_doc["num_obstacles"]
            if (
                not isinstance(n_obs, list)
                or len(n_obs) != 2
                or not all(isinstance(v, int) for v in n_obs)
            ):
                raise SweepError(
                    "[scenarios].num_obstacles must be [lo, hi] integers, got "
                    f"{n_obs!r}"
                )
            kwargs["num_obstacles"] = tuple(n_obs)
        seed = sc_doc.get("seed", 0)
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise SweepError(f"[scenarios].random must be an integer >= 1, got {num!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise SweepError(f"[scenarios].seed must be an integer, got {seed!r}")
        try:
            scenarios = random_scenarios(
                jax.random.key(seed), num, robot_radius_mm=radius, **kwargs
            )
        except (ValueError, RuntimeError) as e:
            raise SweepError(f"[scenarios]: {e}") from None

    def settings(name, cls):
        sec = _section(doc, name)
        known = [f.name for f in dataclasses.fields(cls)]
        _unknown(name, sec, known)
        if "adapt" in sec and isinstance(sec["adapt"], list):
            sec = sec | {"adapt": tuple(sec["adapt"])}
        try:
            return cls(**sec)
        except (TypeError, ValueError) as e:
            raise SweepError(f"[{name}]: {e}") from None

    online_s = settings("online", OnlineSettings)
    ga_s = settings("ga", GASettings)

    sweep = _section(doc, "sweep")
    _unknown("sweep", sweep, _SWEEP_KEYS)
    axes_doc = _section(doc, "axis", list)
    if not axes_doc:
        raise SweepError("no [[axis]] given: a sweep needs at least one axis")
    axes = []
    for i, a in enumerate(axes_doc):
        if not isinstance(a, dict):
            raise SweepError(f"[[axis]] #{i} must be a table")
        _unknown(f"axis #{i}", a, _AXIS_KEYS)
        if "path" not in a:
            raise SweepError(f"[[axis]] #{i}: missing path")
        axes.append(Axis(**a))
    kwargs = dict(sweep)
    if "derive" in kwargs:
        if not isinstance(kwargs["derive"], list):
            raise SweepError(f"[sweep].derive must be a list, got {kwargs['derive']!r}")
        kwargs["derive"] = tuple(kwargs["derive"])
    return SweepSpec(
        config=cfg,
        scenarios=scenarios,
        axes=tuple(axes),
        online=online_s,
        ga=ga_s,
        **kwargs,
    )


def load_toml(path: str) -> SweepSpec:
    """Read a TOML sweep file (see :func:`spec_from_toml`)."""
    import tomllib

    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise SweepError(f"invalid TOML: {e}") from None
    return spec_from_toml(doc)


__all__ = [
    "Axis",
    "ChunkInfo",
    "DERIVED",
    "FieldPath",
    "GASettings",
    "OnlineSettings",
    "SweepError",
    "SweepResult",
    "SweepSpec",
    "SweepTarget",
    "aggregate",
    "csv_text",
    "format_value",
    "design",
    "grid",
    "initialize_distributed",
    "keep_avoid_universe",
    "latin_hypercube",
    "load_toml",
    "make_mesh",
    "make_row_fn",
    "parse_path",
    "random_design",
    "read_csv",
    "resolve",
    "robot_steps_per_row",
    "run_sweep",
    "set_field",
    "sharded_batch_fn",
    "spec_from_toml",
    "write_outputs",
]
