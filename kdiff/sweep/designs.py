"""Swept axes and the designs that place points on them: grid, random, LHS.

An :class:`Axis` is one swept field with explicit values or a range. A design
turns a list of axes into points, one array per axis name, all of the same
length: :func:`grid` (the Cartesian product), :func:`random_design`
(independent uniform or log-uniform samples) and :func:`latin_hypercube`
(each axis's ``num`` strata hold one point each). :data:`DESIGNS` names them
as ``SweepSpec.method`` does. :func:`design` builds a whole sweep's points and
:func:`groups` splits them by the values of the static axes.

Static axes (``sim.max_steps``, ``ga.population_size``, ``ga.num_generations``...)
fix array shapes or scan lengths, so the design crosses them as a grid even
for random or Latin-hypercube sampling: one compiled batch per distinct value.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.sweep.checks import SweepError, as_list, check_samples, number
from kdiff.sweep.paths import MODES, parse_path, set_field
from kdiff.sweep.target import SweepTarget

DESIGNS = ("grid", "random", "lhs")


@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept field.

    Give either ``values`` (explicit points) or ``low``/``high`` (a range:
    ``num`` evenly spaced grid points, or the interval random and Latin
    hypercube designs sample). ``log`` spaces or samples the range
    geometrically (``low > 0``).

    Attributes:
        path: dotted field path (see :func:`kdiff.sweep.paths.parse_path`).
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
            _check_values(self, label)
        else:
            _check_range(self, label)
        if self.name is None:
            object.__setattr__(self, "name", parse_path(self.path).text)

    @property
    def grid_size(self) -> int | None:
        """Points of the axis in a grid (None: a range without ``num``)."""
        return len(self.values) if self.values is not None else self.num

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


def _check_values(axis: Axis, label: str) -> None:
    if axis.low is not None or axis.high is not None:
        raise SweepError(f"{label}: give either values or low/high, not both")
    vals = tuple(number(f"{label} values", v) for v in as_list(axis.values))
    if not vals:
        raise SweepError(f"{label}: values is empty")
    object.__setattr__(axis, "values", vals)


def _check_range(axis: Axis, label: str) -> None:
    if axis.low is None or axis.high is None:
        raise SweepError(f"{label}: give values, or both low and high")
    lo = number(f"{label} low", axis.low)
    hi = number(f"{label} high", axis.high)
    if hi < lo:
        raise SweepError(f"{label}: empty range, low={lo!r} > high={hi!r}")
    if axis.log and lo <= 0:
        raise SweepError(f"{label}: a log range needs low > 0, got {lo!r}")
    object.__setattr__(axis, "low", lo)
    object.__setattr__(axis, "high", hi)
    num = axis.num
    if num is not None and (isinstance(num, bool) or not isinstance(num, int)):
        raise SweepError(f"{label}: num must be an integer, got {num!r}")
    if num is not None and num < 1:
        raise SweepError(f"{label}: num must be >= 1, got {num!r}")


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
    check_samples(num)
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
    check_samples(num)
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


def design(spec) -> dict[str, np.ndarray]:
    """A :class:`~kdiff.sweep.spec.SweepSpec`'s points, one array per axis name.

    All arrays have the same length N. Static axes are crossed as a grid with
    the design of the traced axes (first static axis slowest, the traced
    design fastest).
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


def num_points(points: dict[str, np.ndarray]) -> int:
    """Points of a design (1 for a sweep without axes)."""
    return len(next(iter(points.values()))) if points else 1


class Group(NamedTuple):
    """Points sharing their static values: one compiled batch function."""

    key: tuple  # the static values
    base: SweepTarget  # the base target with the group's static values set
    points: np.ndarray  # point indices, ascending


def groups(spec, points: dict[str, np.ndarray]) -> list[Group]:
    """The design's points grouped by their static values, in design order."""
    static = spec.static_axes()
    members: dict[tuple, list[int]] = {}
    for p in range(num_points(points)):
        members.setdefault(tuple(points[a.name][p] for a in static), []).append(p)
    out = []
    for values, pts in members.items():
        base = spec.base_target()
        for a, v in zip(static, values, strict=True):
            base = set_field(base, a.path, v, a.mode)
        out.append(Group(values, base, np.asarray(pts)))
    return out


def geometry_axes(spec) -> list:
    """The axes that move a row's scenario or the robot's body radius."""
    return [
        a
        for a in spec.axes
        if parse_path(a.path).root == "scenario"
        or parse_path(a.path).attrs == ("robot", "radius_mm")
    ]


def row_geometries(spec, points):
    """``(key, rows, target)`` for each distinct scenario geometry of the rows.

    ``target`` is the base target of scenario ``s`` with the
    :func:`geometry_axes` values of its rows set (concrete); ``key`` is
    ``(s, values...)`` and ``rows`` the row indices that share it. Without
    geometry axes, one item per scenario.
    """
    relevant = geometry_axes(spec)
    num_sc = spec.num_scenarios
    if relevant:
        cols = np.stack([np.asarray(points[a.name], float) for a in relevant], 1)
        values, inverse = np.unique(cols, axis=0, return_inverse=True)
    else:
        values, inverse = np.zeros((1, 0)), np.zeros(num_points(points), int)
    order = np.argsort(inverse.reshape(-1), kind="stable")
    starts = np.searchsorted(inverse.reshape(-1)[order], np.arange(len(values)))
    for u, pts in enumerate(np.split(order, starts[1:])):
        for s in range(num_sc):
            t = spec.base_target(s)
            for a, v in zip(relevant, values[u], strict=True):
                t = set_field(t, a.path, v, a.mode)
            yield (s, *values[u].tolist()), pts * num_sc + s, t
