"""Fuzz files, batches and values: a checked result or one line naming the field.

Conclusion files (fuzz_cases.conclusion_file_bytes: odd dtypes and shapes,
missing keys, truncated, bit-flipped, random, plain .npy, empty) load as
finite float32-range (27, 2) / (9, 2) arrays or are refused in one line
naming the file, from the API and from ``simulate --conclusions``. A batch
of scenarios with one leaf changed (fuzz_cases.batch_changes) gives finite
metrics or a ValueError naming ``scenarios.<field>``. A TOML sweep with one
value replaced builds or is refused in one line. Negative coordinates typed
as their own word (``--start -100,0``) run or are refused naming the option.
"""

from __future__ import annotations

import os
import tempfile

import jax
import numpy as np
from fuzz_cases import (
    DATA_FUZZ,
    LIMIT,
    MAX_STEPS,
    TOML_BASE,
    TOML_KEYS,
    batch_changes,
    changed_batch,
    check_cli,
    conclusion_file_bytes,
    record,
    toml_values,
)
from hypothesis import given
from hypothesis import strategies as st

import kdiff
from kdiff import sim, sweep, validate
from kdiff.io import conclusions

CFG = kdiff.preset(max_steps=2)
BATCH = kdiff.random_scenarios(jax.random.key(0), 4, num_obstacles=(3, 3))


def _write(data: bytes) -> str:
    fd, path = tempfile.mkstemp(suffix=".npz")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return path


@DATA_FUZZ
@given(case=conclusion_file_bytes())
def test_any_conclusion_file_loads_checked_or_is_refused_naming_it(case):
    damage, data = case
    path = _write(data)
    try:
        try:
            avoid, goal = conclusions.load_conclusions(path)
        except ValueError as e:
            ok = repr(path) in str(e) and "\n" not in str(e)
            record("files", f"api:{damage}:error", ok)
            assert ok, f"{damage}: {e!r}"
            return
        except Exception as e:
            record("files", f"api:{damage}", False)
            raise AssertionError(f"{damage}: {e!r} is not a ValueError") from e
        for a, shape in ((avoid, (27, 2)), (goal, (9, 2))):
            ok = a.shape == shape and a.dtype == np.float64
            ok = ok and bool(np.all(np.abs(a) <= validate.FLOAT32_MAX))
            record("files", f"api:{damage}:ok", ok)
            assert ok, (damage, a)
    finally:
        os.unlink(path)


@DATA_FUZZ
@given(case=conclusion_file_bytes())
def test_any_conclusions_file_runs_or_exits_2_naming_it(case):
    damage, data = case
    path = _write(data)
    argv = ["simulate", "--start", "0,0", "--target", "300,0"]
    argv += ["--max-steps", MAX_STEPS, "--conclusions", path]
    try:
        try:
            outcome = check_cli(argv, ("--conclusions",))
        except AssertionError:
            record("files", f"cli:{damage}", False)
            raise
        record("files", f"cli:{damage}:{outcome}", True)
    finally:
        os.unlink(path)


@DATA_FUZZ
@given(case=batch_changes(), entry=st.sampled_from(["metrics_batch", "rollout_batch"]))
def test_any_changed_batch_gives_finite_metrics_or_names_the_field(case, entry):
    field, change = case
    batch = changed_batch(BATCH, field, change)
    label = f"{field}:{change[0]}"
    try:
        out = getattr(sim, entry)(CFG, batch)
    except ValueError as e:
        ok = str(e).startswith("scenarios.") and "\n" not in str(e)
        record("batch", f"{label}:error", ok)
        assert ok, f"{case}: {e!r}"
        return
    except Exception as e:
        record("batch", label, False)
        raise AssertionError(f"{case}: {e!r} is not a ValueError") from e
    metrics = out if entry == "metrics_batch" else out[1]
    ok = metrics.path_length_mm.shape == (4,)
    ok = ok and bool(np.all(np.isfinite(np.asarray(metrics.path_length_mm))))
    record("batch", f"{label}:ok", ok)
    assert ok, (case, metrics)


@DATA_FUZZ
@given(key=st.sampled_from(TOML_KEYS), value=toml_values())
def test_any_toml_value_builds_a_sweep_or_is_refused_in_one_line(key, value):
    section, name = key
    doc = {
        k: (list(v) if isinstance(v, list) else dict(v)) for k, v in TOML_BASE.items()
    }
    if section == "axis":
        doc["axis"] = [dict(doc["axis"][0], **{name: value})]
    else:
        doc[section] = dict(doc.get(section, {}), **{name: value})
    label = f"{section}.{name}"
    try:
        sweep.spec_from_toml(doc)
    except sweep.SweepError as e:
        ok = "\n" not in str(e) and len(str(e)) < 400
        record("toml", f"{label}:error", ok)
        assert ok, f"{label}={value!r}: {e!r}"
        return
    except Exception as e:
        record("toml", label, False)
        raise AssertionError(f"{label}={value!r}: {e!r} is not a SweepError") from e
    record("toml", f"{label}:ok", True)


def _negative_lists(count: int):
    numbers = st.one_of(
        st.floats(-1.01 * LIMIT, 0.0).map(repr),
        st.integers(-1000, -1).map(str),
        st.sampled_from(["-0", "-.5", "-1e3", "-inf", "-nan", "-65536", "-65537"]),
    )
    return st.lists(numbers, min_size=count, max_size=count).map(",".join)


@DATA_FUZZ
@given(
    option=st.sampled_from(["--start", "--target", "--obstacle"]),
    value=st.one_of(_negative_lists(2), _negative_lists(3)),
)
def test_a_negative_coordinate_as_its_own_word_runs_or_names_its_option(option, value):
    argv = {"--start": "0,0", "--target": "300,0", option: value}
    words = ["simulate", "--max-steps", MAX_STEPS]
    for o, v in argv.items():
        words += [o, v]
    try:
        outcome = check_cli(words, (option, "--start", "--target"))
    except AssertionError:
        record("cli", f"negative {option}", False)
        raise
    record("cli", f"negative {option}:{outcome}", True)


@DATA_FUZZ
@given(dt=st.floats(float(np.float32(0.01)), 1.0, width=32))
def test_every_float32_period_in_range_is_accepted(dt):
    for value in (np.float32(dt), float(np.float32(dt))):
        cfg = kdiff.preset(dt_s=value)
        ok = 0.01 <= float(cfg.robot.dt_s) <= 1.0
        record("api", "dt_s float32:ok", ok)
        assert ok, (dt, cfg.robot.dt_s)
