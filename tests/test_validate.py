"""Tests of kdiff.validate: which numbers are accepted, and the float32 ranges."""

from __future__ import annotations

import fractions
import math

import jax.numpy as jnp
import numpy as np
import pytest

from kdiff import validate

NUMBERS = [
    3,
    3.0,
    fractions.Fraction(3),
    *(t(3) for t in (np.float16, np.float32, np.float64, np.longdouble)),
    *(t(3) for t in (np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint64)),
    np.array(3.0),
    jnp.float32(3),
    jnp.bfloat16(3),
    jnp.int32(3),
    jnp.asarray(3.0),
]
INTEGERS = [
    3,
    *(t(3) for t in (np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint64)),
    np.array(3),
    jnp.int32(3),
    jnp.int8(3),
]
NOT_NUMBERS = [
    (True, "bool"),
    (np.bool_(False), "bool"),
    (jnp.bool_(True), "bool"),
    ("3", "'3'"),
    (b"3", "b'3'"),
    (None, "None"),
    (3 + 0j, r"\(3\+0j\)"),
    (np.array([1.0, 2.0]), r"shape \(2,\)"),
    ([3.0], r"\[3\.0\]"),
]


@pytest.mark.parametrize("value", NUMBERS, ids=lambda v: type(v).__name__)
def test_every_python_numpy_and_jax_number_is_accepted(value):
    v = validate.number("field", value, 0.0, 10.0)
    assert type(v) is float and v == 3.0


@pytest.mark.parametrize("value", INTEGERS, ids=lambda v: type(v).__name__)
def test_every_integer_width_is_accepted_as_an_integer(value):
    v = validate.integer("field", value, 1, 10)
    assert type(v) is int and v == 3


@pytest.mark.parametrize("value, shown", NOT_NUMBERS)
def test_bools_strings_and_arrays_are_rejected_naming_the_field(value, shown):
    with pytest.raises(ValueError, match=rf"^my\.field must be a number.*{shown}"):
        validate.number("my.field", value)


@pytest.mark.parametrize("value", [True, 5.0, np.float32(5), "5", None])
def test_an_integer_field_rejects_bools_and_floats(value):
    with pytest.raises(ValueError, match=r"^n must be an integer"):
        validate.integer("n", value, 1)


@pytest.mark.parametrize(
    "value, pattern",
    [
        (math.nan, "finite"),
        (math.inf, "finite"),
        (10**400, "finite"),  # beyond the float range
        (np.float32(np.inf), "finite"),
        (-1.0, r"in \[0, 10\] s, got -1\.0"),
        (11, r"in \[0, 10\] s, got 11"),
    ],
)
def test_non_finite_and_out_of_range_numbers_name_field_and_value(value, pattern):
    with pytest.raises(ValueError, match=rf"^dt_s must be .*{pattern}"):
        validate.number("dt_s", value, 0.0, 10.0, unit="s")


def test_an_open_lower_bound_excludes_it():
    assert validate.number("x", 1e-9, 0.0, low_open=True) == 1e-9
    with pytest.raises(ValueError, match=r"x must be > 0, got 0\.0"):
        validate.number("x", 0.0, 0.0, low_open=True)


@pytest.mark.parametrize(
    "limit, smallest",
    [
        (validate.COORD_LIMIT_MM, validate.MIN_STEP_MM),
        (validate.HEADING_LIMIT_RAD, validate.MIN_STEP_MM / validate.WHEEL_BASE_MM),
    ],
)
def test_each_limit_is_the_largest_power_of_two_resolving_the_smallest_change(
    limit, smallest
):
    assert math.log2(limit).is_integer()
    just_below = np.nextafter(np.float32(limit), np.float32(0))
    assert np.spacing(just_below) <= smallest / 16
    twice = np.nextafter(np.float32(2 * limit), np.float32(0))
    assert np.spacing(twice) > smallest / 16


def test_the_documented_ranges():
    assert validate.COORD_LIMIT_MM == 2.0**16
    assert validate.HEADING_LIMIT_RAD == 2.0**10
    assert validate.MIN_STEP_MM == pytest.approx(0.08)
    assert validate.DT_RANGE_S == (0.01, 1.0)
    assert validate.COORD_RESOLUTION_MM == np.spacing(
        np.nextafter(np.float32(validate.COORD_LIMIT_MM), np.float32(0))
    )


def test_the_smallest_step_is_kept_at_the_limit_and_lost_far_beyond():
    step = np.float32(validate.MIN_STEP_MM)
    for x in (np.float32(-validate.COORD_LIMIT_MM), np.float32(1000.0)):
        moved = (x + step) - x
        assert abs(moved - step) <= step / 32
    far = np.float32(1e8)
    assert far + step == far  # why --start 1e8,1e8 never moved


@pytest.mark.parametrize(
    "value, pattern",
    [
        ("12", r"^start must be a sequence of 2 numbers, got '12'"),
        ({"x": 1, "y": 2}, r"^start must be a sequence"),
        (np.zeros((2, 1)), r"^start must be a sequence.*shape \(2, 1\)"),
        ((1.0, True), r"^start\[1\] must be a number, not a bool"),
        ((1.0, "2"), r"^start\[1\] must be a number, got '2'"),
        ((1.0,), r"^start must have 2 numbers, got 1"),
    ],
)
def test_sequences_of_numbers_are_checked_element_by_element(value, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate.numbers_of("start", value, 2)


def test_sequences_may_be_numpy_or_jax_arrays():
    assert validate.numbers_of("p", np.array([1, 2], np.int16), 2) == (1.0, 2.0)
    assert validate.numbers_of("p", jnp.array([1.5, 2.0]), 2) == (1.5, 2.0)


@pytest.mark.parametrize(
    "value", [np.float32(0.01), jnp.float32(0.01), float(np.float32(0.01))]
)
def test_a_bound_accepts_its_own_float32_value_and_returns_the_bound(value):
    assert validate.number("dt_s", value, *validate.DT_RANGE_S) == 0.01
    assert validate.number("x", 1.00000001, 0.0, 1.0) == 1.0
    assert not validate.outside_float32(value, *validate.DT_RANGE_S)
    assert not validate.outside_float32([value, 0.5, 1.0], *validate.DT_RANGE_S)


@pytest.mark.parametrize("value", [np.float32(0.0099999), 0.0099, 1.0001])
def test_a_value_float32_tells_from_the_bound_is_still_refused(value):
    with pytest.raises(ValueError, match=r"dt_s must be in \[0.01, 1\]"):
        validate.number("dt_s", value, *validate.DT_RANGE_S)
    assert validate.outside_float32([0.5, value], *validate.DT_RANGE_S)


def test_an_open_bound_is_not_widened_by_float32():
    with pytest.raises(ValueError, match="> 0"):
        validate.number("x", 0.0, 0.0, low_open=True)
    assert validate.number("x", 1e-30, 0.0, low_open=True) == 1e-30


@pytest.mark.parametrize(
    "value, pattern",
    [
        (
            np.zeros((2, 2), complex),
            "must hold real floating-point numbers, got complex",
        ),
        (np.zeros((2, 2), bool), "got bool"),
        (np.zeros((2, 2), np.int32), "got int32"),
        (np.full((2, 2), "x"), "got <U1"),
        (np.full((2, 2), None), "got object"),
        (np.zeros((2, 3)), r"must have shape \(2, 2\), got shape \(2, 3\)"),
        (np.array([[0.0, 1e39], [0, 0]]), r"a\[0, 1\] = 1e\+39 overflows float32"),
        (np.array([[0.0, 0], [-np.inf, 0]]), r"a\[1, 0\] must be finite, got -inf"),
        ([[1.0], [1.0, 2.0]], "must be an array"),
    ],
)
def test_check_array_refuses_what_is_not_a_real_float32_array(value, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate.check_array("a", value, (2, 2))


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, jnp.bfloat16])
def test_check_array_takes_every_float_width_as_float64(dtype):
    a = validate.check_array("a", np.full((2, 2), 3.0).astype(dtype), (2, 2))
    assert a.dtype == np.float64 and np.all(a == 3)
    assert validate.check_array("a", np.float32(3.4e38)).shape == ()
