"""Fuzz the public constructors: a valid object, or a ValueError naming the field.

``make_scenario`` and ``preset`` get one argument drawn from
fuzz_cases.api_scalars / api_points (Python, NumPy and JAX numbers of many
widths at the float32 edges, bools, strings, None, arrays), the others valid.
An accepted scenario must simulate to finite metrics.
"""

from __future__ import annotations

import json
import math

import jax
import numpy as np
from fuzz_cases import FUZZ, api_points, api_scalars, record
from hypothesis import given
from hypothesis import strategies as st

import kdiff
from kdiff import config as config_mod

SCENARIO_BASE = {
    "start": (0.0, 0.0),
    "target": (300.0, 0.0),
    "obstacles": [(150.0, 50.0)],
    "num_slots": 2,
}
# field -> (strategy, names an error may give)
SCENARIO_FIELDS = {
    "start": (api_points, ("start",)),
    "target": (api_points, ("target",)),
    "obstacles": (
        lambda: st.one_of(
            st.lists(api_points(), max_size=2),
            st.sampled_from([None, "1,2", 5, np.zeros((2, 2))]),
        ),
        ("obstacle", "start", "target"),
    ),
    "heading_rad": (api_scalars, ("heading_rad",)),
    "num_slots": (api_scalars, ("num_slots",)),
    "robot_radius_mm": (api_scalars, ("robot_radius_mm", "robot radius")),
}
CFG = kdiff.preset(max_steps=2)
METRICS = jax.jit(kdiff.sim.metrics_only)


def _checked(case_class: str, build, names):
    try:
        obj = build()
    except ValueError as e:
        ok = any(str(e).startswith(n) or n in str(e) for n in names)
        record("api", f"{case_class}:error", ok)
        assert ok, f"{case_class}: {e!r} names none of {names}"
        return None
    except Exception as e:
        record("api", case_class, False)
        raise AssertionError(f"{case_class}: {e!r} is not a ValueError") from e
    return obj


def _finite_scenario(sc) -> bool:
    leaves = (sc.start, sc.target, sc.centers, sc.sides)
    return all(np.all(np.isfinite(np.asarray(x))) for x in leaves)


@st.composite
def one_fuzzed_scenario_field(draw):
    field = draw(st.sampled_from(sorted(SCENARIO_FIELDS)))
    strategy, names = SCENARIO_FIELDS[field]
    return field, draw(strategy()), names


@FUZZ
@given(case=one_fuzzed_scenario_field())
def test_make_scenario_returns_a_finite_scenario_or_names_the_field(case):
    field, value, names = case
    kwargs = dict(SCENARIO_BASE, **{field: value})
    sc = _checked(field, lambda: kdiff.make_scenario(**kwargs), names)
    if sc is None:
        return
    ok = _finite_scenario(sc) and sc.start.shape == (3,)
    if ok and sc.sides.shape == (2,):  # one compilation: CFG, two slots
        m = METRICS(CFG, sc)
        ok = all(
            math.isfinite(float(getattr(m, k)))
            for k in ("path_length_mm", "final_distance_mm", "mean_speed_mm_s")
        )
    record("api", f"{field}:ok", ok)
    assert ok, (field, value, sc)


def _choices(valid):
    return lambda: st.one_of(st.sampled_from(valid), st.text(max_size=8), api_scalars())


PRESET_FIELDS = {
    "dt_s": (api_scalars, ("dt_s",)),
    "max_steps": (api_scalars, ("max_steps",)),
    "goal_tolerance_mm": (api_scalars, ("goal_tolerance_mm",)),
    "name": (_choices(["paper", "khepera"]), ("preset",)),
    "sensor": (_choices(["short", "long"]), ("sensor",)),
    "layout": (_choices(["three", "ir8", None]), ("layout",)),
    "gate": (_choices(["hard", "smooth"]), ("gate",)),
    "integrator": (_choices(["paper", "arc"]), ("integrator",)),
}


@st.composite
def one_fuzzed_preset_field(draw):
    field = draw(st.sampled_from(sorted(PRESET_FIELDS)))
    strategy, names = PRESET_FIELDS[field]
    return field, draw(strategy()), names


@FUZZ
@given(case=one_fuzzed_preset_field())
def test_preset_returns_a_standard_json_config_or_names_the_field(case):
    field, value, names = case
    cfg = _checked(f"preset.{field}", lambda: kdiff.preset(**{field: value}), names)
    if cfg is None:
        return
    try:
        json.dumps(config_mod.to_dict(cfg), allow_nan=False)
        ok = True
    except ValueError:
        ok = False
    record("api", f"preset.{field}:ok", ok)
    assert ok, (field, value)
