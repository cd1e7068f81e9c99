"""TOML sweep specifications: ``python -m kdiff sweep CONFIG.toml --out DIR``.

See ``experiments/sweeps/example.toml`` for the format. Sections: ``[base]``
(the keyword arguments of :func:`kdiff.config.preset`, ``preset`` naming the
preset), ``[scenarios]`` (``random = N`` with the options of
:func:`kdiff.world.random_scenarios`, or a ``[[scenarios.list]]`` of
explicit tasks), ``[sweep]`` (the options of
:class:`~kdiff.sweep.spec.SweepSpec`), ``[[axis]]`` (one per
:class:`~kdiff.sweep.designs.Axis`), ``[online]`` and ``[ga]`` (the evaluator
settings). Every error is one line naming the section, the key and the value.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax

from kdiff import config as config_mod
from kdiff.config import Config
from kdiff.sweep.checks import (
    MAX_SCENARIOS,
    MAX_SEED,
    SweepError,
    check_int,
    number,
)
from kdiff.sweep.designs import Axis
from kdiff.sweep.spec import SweepSpec
from kdiff.sweep.target import FLAT_FIELDS, GASettings, OnlineSettings
from kdiff.world.scenario import Scenario

SECTIONS = ("base", "scenarios", "sweep", "axis", "online", "ga")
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
_BASE_NUMBERS = ("dt_s", "max_steps", "goal_tolerance_mm")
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


MAX_DEPTH = 16  # arrays and tables in arrays and tables: deeper is no sweep


def _check_depth(doc: dict) -> None:
    """Refuse a document nested deeper than :data:`MAX_DEPTH` (one line naming
    the key), without recursion: no ``maximum recursion depth`` traceback."""
    todo = [(doc, "", 0)]
    while todo:
        value, where, depth = todo.pop()
        if depth > MAX_DEPTH:
            raise SweepError(
                f"{where or 'the document'}: arrays or tables nested deeper "
                f"than {MAX_DEPTH} levels"
            )
        if isinstance(value, dict):
            items = ((f"{where}.{k}" if where else str(k), v) for k, v in value.items())
        elif isinstance(value, list):
            items = ((where, v) for v in value)
        else:
            continue
        todo.extend((v, w, depth + 1) for w, v in items)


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


def _base_config(doc: dict) -> Config:
    base = _section(doc, "base")
    _unknown("base", base, _BASE_KEYS)
    for k, v in base.items():
        if isinstance(v, bool):  # TOML's true is no step count (preset reads 1)
            kind = "a number" if k in _BASE_NUMBERS else "a name"
            raise SweepError(f"[base].{k} must be {kind}, got {str(v).lower()}")
    kwargs = {("name" if k == "preset" else k): v for k, v in base.items()}
    try:
        return config_mod.preset(**kwargs)
    except (TypeError, ValueError) as e:
        raise SweepError(f"[base]: {e}") from None


def _scenario_list(sc_doc: dict, radius: float) -> Scenario:
    from kdiff.world.scenario import make_scenario, stack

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
    return stack(scs)


def _random_scenarios(sc_doc: dict, radius: float) -> Scenario:
    from kdiff.world.sampler import random_scenarios

    num = sc_doc.get("random", 8)
    kwargs = {}
    for key in ("arena_mm", "min_distance_mm", "lateral_std_mm"):
        if key in sc_doc:
            kwargs[key] = number(f"[scenarios].{key}", sc_doc[key])
    if "num_obstacles" in sc_doc:
        n_obs = sc_doc["num_obstacles"]
        if (
            not isinstance(n_obs, list)
            or len(n_obs) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in n_obs)
        ):
            raise SweepError(
                f"[scenarios].num_obstacles must be [lo, hi] integers, got {n_obs!r}"
            )
        kwargs["num_obstacles"] = tuple(n_obs)
    seed = sc_doc.get("seed", 0)
    check_int("[scenarios].random", num, 1, MAX_SCENARIOS)
    check_int("[scenarios].seed", seed, 0, MAX_SEED)
    try:
        return random_scenarios(
            jax.random.key(seed), num, robot_radius_mm=radius, **kwargs
        )
    except (ValueError, RuntimeError) as e:
        raise SweepError(f"[scenarios]: {e}") from None


def _scenarios(doc: dict, cfg: Config) -> Scenario:
    sc_doc = _section(doc, "scenarios")
    _unknown("scenarios", sc_doc, _SCENARIO_KEYS)
    radius = float(cfg.robot.radius_mm)
    if "list" in sc_doc:
        return _scenario_list(sc_doc, radius)
    return _random_scenarios(sc_doc, radius)


def _settings(doc: dict, name: str, known: Sequence[str], build):
    sec = _section(doc, name)
    _unknown(name, sec, known)
    if "adapt" in sec and isinstance(sec["adapt"], list):
        sec = sec | {"adapt": tuple(sec["adapt"])}
    try:
        return build(**sec)
    except (TypeError, ValueError) as e:
        raise SweepError(f"[{name}]: {e}") from None


def _axes(doc: dict) -> tuple[Axis, ...]:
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
    return tuple(axes)


def _sweep_options(doc: dict) -> dict:
    kwargs = dict(_section(doc, "sweep"))
    _unknown("sweep", kwargs, _SWEEP_KEYS)
    if "derive" in kwargs:
        if not isinstance(kwargs["derive"], list):
            raise SweepError(f"[sweep].derive must be a list, got {kwargs['derive']!r}")
        kwargs["derive"] = tuple(kwargs["derive"])
    return kwargs


def spec_from_toml(doc: dict) -> SweepSpec:
    """Build a :class:`SweepSpec` from a parsed TOML document.

    Raises SweepError (one line naming the field and the value) for unknown
    sections, keys or field paths, non-numeric values, empty or invalid
    ranges, wrong shapes, seeds outside ``[0, 2^32 - 1]``, counts beyond
    their bounds (:mod:`kdiff.sweep.checks`) and nesting deeper than
    :data:`MAX_DEPTH`.
    """
    _check_depth(doc)
    for k in doc:
        if k not in SECTIONS:
            raise SweepError(f"unknown section [{k}] (known: {', '.join(SECTIONS)})")
    cfg = _base_config(doc)
    scenarios = _scenarios(doc, cfg)
    online_fields = [f.name for f in dataclasses.fields(OnlineSettings)]
    online_s = _settings(doc, "online", online_fields, OnlineSettings)
    ga_s = _settings(doc, "ga", FLAT_FIELDS, GASettings.from_flat)
    options = _sweep_options(doc)
    return SweepSpec(
        config=cfg,
        scenarios=scenarios,
        axes=_axes(doc),
        online=online_s,
        ga=ga_s,
        **options,
    )


def load_toml(path: str) -> SweepSpec:
    """Read a TOML sweep file (see :func:`spec_from_toml`)."""
    import tomllib

    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise SweepError(f"invalid TOML: {e}") from None
        except RecursionError:  # tomllib parses nested arrays recursively
            raise SweepError(
                f"invalid TOML: arrays or tables nested too deep (over "
                f"{MAX_DEPTH} levels)"
            ) from None
        except UnicodeDecodeError as e:
            raise SweepError(
                f"not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset "
                f"{e.start}); TOML files are UTF-8"
            ) from None
    return spec_from_toml(doc)
