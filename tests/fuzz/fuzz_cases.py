"""Case generators and oracles of the fuzz suite (used by experiments/reliability.py).

Every case is one call of the CLI's ``main(argv)`` (in-process) or of a public
API constructor with values drawn from :func:`number_texts` /
:func:`api_values`: numbers at the float32 edges, the supported-range edges,
empty, unicode, huge, negative and NaN text. The oracle is the project's
promise: success with standard JSON (no NaN, no Infinity) or a clear error
naming the option or field (CLI: exit 2 and one stderr line), never a
traceback, a warning or another exception type.

Each checked case is recorded (suite, class, ok) to the JSON-lines file named
by ``$KDIFF_FUZZ_LOG`` when it is set, which is how
``experiments/reliability.py`` counts them.

Cost: a success runs a rollout, compiled once per (preset, obstacle slots,
max_steps); the generators keep those few (``--max-steps`` valid values map to
:data:`MAX_STEPS`, sensor/gate/integrator take their defaults or invalid
text), so the suite stays within about a minute on two cores.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import warnings

import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from kdiff import cli, validate

MAX_STEPS = "2"  # every successful CLI case runs this many steps
EXAMPLES = int(os.environ.get("KDIFF_FUZZ_EXAMPLES", "150"))

# Fixed, derandomized and unbounded in time per example: reproducible in CI.
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)

LIMIT = validate.COORD_LIMIT_MM
EDGE_TEXTS = [
    "0", "-0", "1", "-1", "0.5", "300", "-300",
    repr(LIMIT), repr(-LIMIT), repr(LIMIT + 0.01), repr(np.nextafter(LIMIT, 0)),
    "3.4028235e38", "3.4028236e38", "-3.4028235e38", "1.17549435e-38",
    "1e-45", "1.4e-45", "1e39", "-1e39", "1e308", "1e309", "-1e309", "1e300",
    "1e8", "0.01", "0.00999", "1.0000001", "100000", "100001",
    "100000000000", "2147483648", "9" * 40,
    "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "+inf",
]  # fmt: skip
GARBAGE_TEXTS = [
    "", " ", ",", "1,", ",1", "1,,2", "0x10", "1_0", "\u0661\u0662", "\uff11\uff12",
    "\u22125", "1e", "e5", ".", "-", "++1", "1 2", "\t3", "north", "\u00e9",
    "\U0001f916", "None", "True", "1j", "=", "1=2", "--start",
]  # fmt: skip


def number_texts():
    """One number as a user may type it (or fail to)."""
    return st.one_of(
        st.sampled_from(EDGE_TEXTS + GARBAGE_TEXTS),
        st.floats(width=32).map(repr),
        st.floats().map(repr),
        st.integers(-(10**12), 10**12).map(str),
        st.text(max_size=6),
    )


def plausible_texts():
    """A well-formed number near the supported ranges (and just beyond)."""
    return st.one_of(
        st.floats(-1.01 * LIMIT, 1.01 * LIMIT).map(repr),
        st.floats(-1000.0, 1000.0).map(lambda v: f"{v:.3f}"),
        st.floats(0.0, 2.0).map(repr),
        st.integers(-1000, 1000).map(str),
    )


def value_texts():
    """An option value: one to four comma-separated number texts, half of
    them well-formed pairs or triples (so that some runs succeed)."""
    return st.one_of(
        number_texts(),
        st.lists(number_texts(), min_size=1, max_size=4).map(",".join),
        st.lists(plausible_texts(), min_size=1, max_size=3).map(",".join),
        st.lists(plausible_texts(), min_size=2, max_size=2).map(",".join),
    )


def _valid_int(text: str) -> bool:
    try:
        return 1 <= int(text) <= validate.MAX_STEPS
    except ValueError:
        return False


def max_steps_texts():
    """--max-steps values; valid ones become MAX_STEPS (one compilation)."""
    return number_texts().map(lambda t: MAX_STEPS if _valid_int(t) else t)


def choice_texts(valid: list[str]):
    return st.one_of(st.sampled_from(valid), st.text(max_size=8), number_texts())


# option -> (value strategy, names an error line may give)
CLI_OPTIONS = {
    "--start": (value_texts, ("--start",)),
    "--target": (value_texts, ("--target",)),
    "--obstacle": (
        lambda: st.lists(value_texts(), min_size=1, max_size=2),
        ("--obstacle", "--start", "--target"),
    ),
    "--dt": (
        lambda: st.one_of(value_texts(), st.floats(0.01, 1.0).map(repr)),
        ("--dt",),
    ),
    "--max-steps": (max_steps_texts, ("--max-steps",)),
    "--preset": (
        lambda: choice_texts(["paper", "khepera"]),
        ("--preset", "--start", "--target"),
    ),
    "--sensor": (lambda: choice_texts(["short"]), ("--sensor",)),
    "--gate": (lambda: choice_texts(["hard"]), ("--gate",)),
    "--integrator": (lambda: choice_texts(["paper"]), ("--integrator",)),
}
BASE_ARGV = {"--start": "0,0", "--target": "300,0", "--max-steps": MAX_STEPS}


def record(suite: str, case_class: str, ok: bool) -> None:
    """Append one checked case to ``$KDIFF_FUZZ_LOG`` (if set)."""
    path = os.environ.get("KDIFF_FUZZ_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"suite": suite, "class": case_class, "ok": ok}) + "\n")


def _refuse(name):
    raise ValueError(f"non-standard JSON constant {name}")


def strict_json(text: str):
    """Parse standard JSON only (NaN, Infinity and -Infinity raise)."""
    return json.loads(text, parse_constant=_refuse)


def run_cli(argv: list[str]):
    """``cli.main(argv)`` in-process: (outcome, stdout, stderr, warnings).

    outcome is the exit status, or ``("SystemExit", code)`` /
    ``("raised", repr)`` when main did not return.
    """
    out, err = io.StringIO(), io.StringIO()
    with (
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
        warnings.catch_warnings(record=True) as caught,
    ):
        warnings.simplefilter("always")
        try:
            outcome = cli.main(argv)
        except SystemExit as e:
            outcome = ("SystemExit", e.code)
        except Exception as e:  # the oracle reports it
            outcome = ("raised", repr(e))
    return outcome, out.getvalue(), err.getvalue(), [str(w.message) for w in caught]


def check_cli(argv, names, trajectory: str | None = None) -> str:
    """The CLI oracle; returns "ok" or "error" (the outcome class), or raises
    AssertionError describing the broken promise.
    """
    outcome, out, err, caught = run_cli(argv)
    where = f"argv={argv!r} outcome={outcome!r} stdout={out!r} stderr={err!r}"
    assert not caught, f"warnings {caught}: {where}"
    assert "Traceback" not in err + out, where
    if outcome == 0:
        assert err == "", where
        if "--json" in argv:
            lines = out.splitlines()
            assert len(lines) == 1, where
            result = strict_json(lines[0])
            for key in ("path_length_mm", "time_s", "final_distance_mm"):
                assert isinstance(result[key], float) and math.isfinite(result[key])
            assert result["steps"] == int(MAX_STEPS) or result["reached"]
        else:
            assert out.split(":")[0] in ("reached", "collided", "timeout"), where
            assert "nan" not in out.lower(), where
        if trajectory:
            with open(trajectory) as fh:
                assert fh.readline().startswith("t_s,x_mm,"), where
        return "ok"
    assert outcome == 2, where
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("kdiff: error: "), where
    assert any(n in lines[0] for n in names), f"names none of {names}: {where}"
    if out:  # only a CSV that failed to be written comes after the summary
        assert lines[0].startswith("kdiff: error: --trajectory: cannot write"), where
    return "error"


# --- the public API -------------------------------------------------------

NUMBER_TYPES = (
    float, int, np.float16, np.float32, np.float64, np.int8, np.int32, np.int64,
    np.uint16, jnp.float32, jnp.bfloat16, jnp.int32,
)  # fmt: skip
EDGE_FLOATS = [
    0.0, -0.0, 1.0, 0.05, 2.0, 35.0, 300.0, LIMIT, -LIMIT, LIMIT + 1.0,
    float(np.nextafter(LIMIT, 0)), 3.4028235e38, 3.5e38, 1e39, 1e-45, 1e300,
    math.nan, math.inf, -math.inf, validate.HEADING_LIMIT_RAD, 1e8, 2**31,
]  # fmt: skip


def _convert(kind, x):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # overflow or NaN cast to an int width
        try:
            return kind(x)
        except (OverflowError, ValueError):
            return x


def api_scalars():
    """A scalar as NumPy and JAX users pass it, or something that is not one."""
    numbers = st.one_of(
        st.sampled_from(EDGE_FLOATS), st.floats(), st.integers(-(10**20), 10**20)
    )
    typed = st.tuples(st.sampled_from(NUMBER_TYPES), numbers).map(
        lambda p: _convert(*p)
    )
    return st.one_of(
        typed,
        st.sampled_from([True, False, np.bool_(True), None, "5", "", 1 + 2j, b"1"]),
        st.text(max_size=4),
    )


def api_points():
    """A point: sequences of scalars of length 0-4, strings, arrays, junk."""
    return st.one_of(
        st.lists(api_scalars(), min_size=0, max_size=4).map(tuple),
        st.lists(st.floats(-1.01 * LIMIT, 1.01 * LIMIT), min_size=2, max_size=3),
        st.lists(st.sampled_from(EDGE_FLOATS), min_size=2, max_size=3).map(np.array),
        st.sampled_from(["12", "", None, 5, {"x": 1}, np.zeros((2, 2))]),
    )


# --- files, batches and TOML values ----------------------------------------

DATA_FUZZ = settings(FUZZ, max_examples=max(1, EXAMPLES // 5))  # cheap: 30
ODD_DTYPES = (
    np.float16, np.float32, np.float64, np.int32, np.uint8, np.bool_,
    np.complex64, "U3", "S2", "datetime64[s]", object,
)  # fmt: skip
ARRAY_SHAPES = ((27, 2), (9, 2), (27, 3), (2, 27), (54,), (), (0,), (27, 2, 1))
ODD_FLOATS = [
    0.0, 1.0, -250.0, 3.4e38, -3.4028235e38, 3.5e38, 1e39, -1e39, 1e308,
    math.nan, math.inf, -math.inf, 1e-45,
]  # fmt: skip


@st.composite
def conclusion_arrays(draw):
    """One array a conclusion file may hold: mostly right, sometimes odd."""
    right = draw(st.booleans())
    shape = (27, 2) if right else draw(st.sampled_from(ARRAY_SHAPES))
    dtype = np.float64 if right else draw(st.sampled_from(ODD_DTYPES))
    fill = draw(st.one_of(st.sampled_from(ODD_FLOATS), st.floats(-300, 300)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NaN or inf cast to an integer width
        a = np.full(shape, fill)
        try:
            return a.astype(dtype)
        except (TypeError, ValueError, OverflowError):
            return a


def _npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@st.composite
def conclusion_file_bytes(draw):
    """The bytes of a file given as --conclusions: an archive of drawn arrays
    (keys missing or extra), then damaged or not (truncated, bit-flipped,
    replaced by random bytes, a plain .npy, empty)."""
    arrays = {}
    for key, shape in (("avoid", (27, 2)), ("goal", (9, 2))):
        kind = draw(st.sampled_from(["good", "good", "odd", "missing"]))
        if kind == "good":
            arrays[key] = np.full(shape, draw(st.floats(-300, 300)))
        elif kind == "odd":
            arrays[key] = draw(conclusion_arrays())
    if draw(st.booleans()):
        arrays["extra"] = draw(conclusion_arrays())
    data = _npz(arrays)
    damage = draw(st.sampled_from(["none", "cut", "flip", "random", "npy", "empty"]))
    if damage == "cut":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif damage == "flip":
        at = draw(st.integers(0, len(data) - 1))
        data = (
            data[:at]
            + bytes([data[at] ^ (1 << draw(st.integers(0, 7)))])
            + data[at + 1 :]
        )
    elif damage == "random":
        data = draw(st.binary(max_size=64))
    elif damage == "npy":
        buf = io.BytesIO()
        np.save(buf, np.zeros((27, 2)))
        data = buf.getvalue()
    elif damage == "empty":
        data = b""
    return damage, data


BATCH_FIELDS = ("start", "target", "centers", "sides", "heights")
BATCH_VALUES = ODD_FLOATS + [LIMIT, -LIMIT, LIMIT + 1, 2 * LIMIT, 1000.0, 1e5, -1.0]


@st.composite
def batch_changes(draw):
    """``(field, change)``: one change to one leaf of a batch of 4 scenarios
    with 3 slots: a value (NaN, inf, out of range), a shape (another batch
    size, a broadcastable (1, ...) leaf, a trailing axis), a dtype, a type."""
    field = draw(st.sampled_from(BATCH_FIELDS))
    kind = draw(
        st.sampled_from(["value", "value", "batch", "trailing", "dtype", "type"])
    )
    if kind == "value":
        where = (draw(st.integers(0, 3)), draw(st.integers(0, 1)))
        return field, ("value", where, draw(st.sampled_from(BATCH_VALUES)))
    if kind == "batch":
        return field, ("batch", draw(st.sampled_from([0, 1, 3, 5, 8])))
    if kind == "trailing":
        return field, ("trailing", draw(st.sampled_from([-1, 1])))
    if kind == "dtype":
        return field, ("dtype", draw(st.sampled_from(["int32", "bool", "complex64"])))
    return field, ("type", draw(st.sampled_from([None, "x", 3.0, [[0.0, 0.0]] * 4])))


def changed_batch(batch, field: str, change):
    """``batch`` with ``change`` (:func:`batch_changes`) applied to ``field``."""
    import dataclasses

    leaf = np.asarray(batch.sides if field == "heights" else getattr(batch, field))
    kind = change[0]
    if kind == "value":
        (i, j), value = change[1], change[2]
        leaf = leaf.astype(np.float64).copy()
        leaf.reshape(leaf.shape[0], -1)[i, j] = value
    elif kind == "batch":
        leaf = np.resize(leaf, (change[1],) + leaf.shape[1:])
    elif kind == "trailing":
        leaf = leaf[..., :-1] if change[1] < 0 else leaf[..., None]
    elif kind == "dtype":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            leaf = leaf.astype(change[1])
    else:
        leaf = change[1]
    return dataclasses.replace(batch, **{field: leaf})


TOML_BASE = {
    "base": {"preset": "paper", "max_steps": 5},
    "scenarios": {"random": 2, "seed": 0},
    "sweep": {"method": "grid", "seed": 0},
    "axis": [{"path": "robot.dt_s", "values": [0.01, 0.05]}],
}
TOML_KEYS = (
    ("base", "dt_s"), ("base", "max_steps"), ("base", "goal_tolerance_mm"),
    ("base", "sensor"), ("scenarios", "random"), ("scenarios", "seed"),
    ("scenarios", "num_obstacles"), ("scenarios", "arena_mm"),
    ("scenarios", "min_distance_mm"), ("scenarios", "lateral_std_mm"),
    ("sweep", "seed"), ("sweep", "chunk_size"), ("axis", "values"),
    ("axis", "low"), ("ga", "seed"), ("ga", "population_size"), ("online", "eps"),
)  # fmt: skip


def _nested(depth: int) -> list:
    """``[[...[0.01]...]]``, ``depth`` arrays deep."""
    value = 0.01
    for _ in range(depth):
        value = [value]
    return value


def toml_values():
    """A value TOML can hold: integers of any size, floats at the edges,
    strings, bools, arrays (nested up to 40 deep) and tables."""
    scalars = st.one_of(
        st.integers(-(2**70), 2**70),
        st.sampled_from([0, 1, -1, 2**32 - 1, 2**32, 2**63 - 1, 4096, 4097]),
        st.sampled_from(ODD_FLOATS + [0.01, float(np.float32(0.01)), -500.0]),
        st.floats(),
        st.text(max_size=4),
        st.booleans(),
    )
    nested = st.integers(1, 40).map(_nested)
    return st.one_of(
        scalars,
        st.lists(scalars, max_size=3),
        nested,
        st.dictionaries(st.text(max_size=3), scalars, max_size=2),
    )
