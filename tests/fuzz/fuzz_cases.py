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
