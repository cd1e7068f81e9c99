"""Dotted field paths into a :class:`~kdiff.sweep.target.SweepTarget`.

A path names one numeric field, or one element of an array field::

    robot.dt_s                    Config fields need no prefix ("config." is ok)
    sensors.ranges_mm[1]          the front ray of the paper's three-ray layout
    controller.avoid.widths       a whole array: mode "set" fills it, "scale"
                                  multiplies it (a width scale factor)
    controller.avoid.conclusions[3,0]
    scenario.target[0]            the scenario being evaluated in that row
    online.eps                    the online rule's step (evaluator "online")
    ga.mutation_std, ga.population_size   GA settings (evaluator "ga"; the GA's
                                  own are ga.params.*, spelled flat too)

:func:`resolve` finds the field and says whether it is *static* (a pytree meta
field: an outer loop of the sweep) or traced; :func:`set_field` returns a copy
with the field set or scaled, traceably for data fields. :func:`apply_point`
assigns a whole row in the documented order: every axis outside
``controller.*``, then the derived-field hooks (:data:`DERIVED`), then the
``controller.*`` axes.

The default hook ``"avoid_universe"`` keeps the avoidance memberships
consistent with the sensor ranges
(:func:`kdiff.model.controllers.rescale_avoid_sets`): when a range changes, the
centres and widths of that input's Gaussian sets are multiplied by
``new_range / base_range``. A width scale factor on
``controller.avoid.widths`` then multiplies the rescaled widths.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from kdiff.model import controllers, sensors
from kdiff.sweep.checks import SweepError
from kdiff.sweep.target import ROOTS, SweepTarget, canonical_attrs

MODES = ("set", "scale")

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
    return FieldPath(text.strip(), root, canonical_attrs(root, attrs), index)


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


def _walk(target: SweepTarget, path: FieldPath) -> tuple[Any, bool]:
    """The value a path names and whether its last step is a static field."""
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
    return obj, static


def resolve(target: SweepTarget, path: FieldPath | str) -> FieldInfo:
    """Find the field a path names and check it can be swept.

    Raises:
        SweepError: unknown field, a group rather than a number, a non-numeric
            field, an index on a static field, or an index of the wrong length
            or out of range; the message names the path.
    """
    path = parse_path(path) if isinstance(path, str) else path
    obj, static = _walk(target, path)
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


def _static_value(info: FieldInfo, value: Any, mode: str):
    """A static field's new value, of the field's own type (int stays int)."""
    number = value * info.value if mode == "scale" else value
    kind = type(info.value)
    if kind is int:
        if float(number) != int(number):
            raise SweepError(
                f"field {info.path.text!r} is an integer, got {float(number)!r}"
            )
        number = int(number)
    return kind(number)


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
    attrs = (path.root, *path.attrs)
    if info.static:
        new = _static_value(info, value, mode)
        return _replace_at(target, attrs, lambda _: new)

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

    return _replace_at(target, attrs, update)


def keep_avoid_universe(target: SweepTarget, base: SweepTarget) -> SweepTarget:
    """Move the avoidance memberships with the sensor ranges of ``target``.

    The sets follow each input's universe ``[0, R]`` (``R`` from
    :func:`kdiff.model.sensors.input_ranges`) as
    :func:`kdiff.model.controllers.rescale_avoid_sets` defines it: the default sets
    of the base ranges become the default sets of the new ones. Exact
    (multiplication by 1.0) where a range is unchanged.
    """
    ctrl = target.config.controller
    avoid = controllers.rescale_avoid_sets(
        ctrl.avoid,
        sensors.input_ranges(base.config.sensors),
        sensors.input_ranges(target.config.sensors),
    )
    ctrl = dataclasses.replace(ctrl, avoid=avoid)
    return dataclasses.replace(
        target, config=dataclasses.replace(target.config, controller=ctrl)
    )


DERIVED: dict[str, Callable[[SweepTarget, SweepTarget], SweepTarget]] = {
    "avoid_universe": keep_avoid_universe,
}


def apply_point(
    base: SweepTarget, axes: Sequence, values: dict, derive: Sequence[str]
) -> SweepTarget:
    """Assign a row's values: non-controller axes, derived hooks, controller.

    ``axes`` are :class:`~kdiff.sweep.designs.Axis` objects; ``values`` maps
    their names to the row's (concrete or traced) values.
    """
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
