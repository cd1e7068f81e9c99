"""Protocol lines and units: encoding, parsing, and the errors they raise."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdiff.hardware import protocol
from kdiff.hardware.protocol import RangeError, ReplyError, Units


@given(st.floats(-5000, 5000))
def test_speed_units_round_to_the_nearest_unit_and_clip_at_127(v):
    u = Units().speed_to_units(v)
    assert -127 <= u <= 127
    if abs(v) <= 126 * 8:
        assert abs(u * 8.0 - v) <= 4.0 + 1e-9


def test_ticks_are_eight_hundredths_of_a_mm():
    units = Units()
    assert units.ticks_to_mm(1250) == pytest.approx(100.0)
    assert units.mm_to_ticks(100.0) == 1250


def test_out_of_range_speed_is_refused_before_sending_naming_the_command():
    with pytest.raises(RangeError, match=r"200 units.*'D,200,0'"):
        protocol.encode_speed(200, 0)
    with pytest.raises(ValueError):
        Units().speed_to_units(float("nan"))


def test_units_validate_their_fields():
    with pytest.raises(ValueError, match="speed_unit_mm_s"):
        Units(speed_unit_mm_s=0.0)
    with pytest.raises(ValueError, match="max_speed_units"):
        Units(max_speed_units=200)


def test_replies_parse_to_integers_and_versions():
    assert protocol.parse_reply("H", "h,12,-3") == (12, -3)
    assert protocol.parse_reply("N", "n,1,2,3,4,5,6,7,8") == tuple(range(1, 9))
    assert protocol.parse_reply("B", "b,5.02,5.01") == ("5.02", "5.01")
    assert protocol.parse_reply("D,1,1", "d") == ()


@pytest.mark.parametrize(
    "command, reply, message",
    [
        ("H", "e,1,2", "does not answer"),
        ("H", "h,1", "expected 2 values"),
        ("N", "n,1,2,x,4,5,6,7,8", "non-integer"),
        ("D,1,1", protocol.ERROR_REPLY, "rejected"),
        ("H", "h,1\x7f#?", "expected 2 values"),
    ],
)
def test_bad_replies_raise_naming_command_and_reply(command, reply, message):
    with pytest.raises(ReplyError, match=message) as info:
        protocol.parse_reply(command, reply)
    assert info.value.command == command and info.value.reply == reply
    assert repr(command) in str(info.value) and repr(reply) in str(info.value)


@pytest.mark.parametrize("line", ["", "X", "T,1,2", "D,1", "D,a,b", "H,1", "D,1,2,3"])
def test_malformed_commands_do_not_parse(line):
    assert protocol.parse_command(line) is None


def test_commands_parse_case_insensitively_with_integer_arguments():
    assert protocol.parse_command("d,5,-5\r") == ("D", (5, -5))
    assert protocol.encode("I", (3,)) == "I,3"
    with pytest.raises(ValueError, match="takes 2 arguments"):
        protocol.encode("D", (1,))


def test_line_time_counts_eleven_bits_a_character():
    assert protocol.line_time_s(38, 38400) == pytest.approx(38 * 11 / 38400)
    assert protocol.line_time_s(38, 0) == 0.0


# -- the line's number syntax and the 32-bit registers -------------------------

INT32 = st.integers(protocol.COUNTER_MIN, protocol.COUNTER_MAX)
LINE_INTEGER = re.compile(r"-?[0-9]+")


@pytest.mark.parametrize(
    "line",
    ["D,1_0,+1_0", "D,+5,5", "D, 5,5", "D,5 ,5", "D,\u0665,5", "D,5,5.0", "D,0x5,5"]
    + ["G,2147483648,0", "G,-2147483649,0", "G,1" + "0" * 5000 + ",0", "D,,5"],
)
def test_only_the_protocols_integers_parse(line):
    assert protocol.parse_command(line) is None
    with pytest.raises(ReplyError, match="non-integer"):
        protocol.parse_reply("H", "h," + line.partition(",")[2])


@settings(max_examples=60, deadline=None)
@given(st.text(st.characters(codec="utf-8"), max_size=14) | INT32.map(str))
def test_a_value_parses_exactly_when_it_is_a_32_bit_line_integer(text):
    value = protocol.parse_int(text)
    syntax = LINE_INTEGER.fullmatch(text) is not None
    if value is None:
        assert not syntax or not (
            protocol.COUNTER_MIN <= int(text) <= protocol.COUNTER_MAX
        )
    else:
        assert syntax and value == int(text)
        assert protocol.parse_command(f"G,{text},{text}") == ("G", (value, value))


@settings(max_examples=40, deadline=None)
@given(INT32, st.integers(-(2**20), 2**20))
def test_counters_wrap_as_32_bit_registers_and_deltas_cross_the_wrap(start, travel):
    end = protocol.wrap_counter(start + travel)
    assert protocol.COUNTER_MIN <= end <= protocol.COUNTER_MAX
    assert protocol.counter_delta(end, start) == travel


def test_the_wrap_is_twos_complement():
    assert protocol.wrap_counter(protocol.COUNTER_MAX + 1) == protocol.COUNTER_MIN
    assert protocol.wrap_counter(protocol.COUNTER_MIN - 1) == protocol.COUNTER_MAX
    assert protocol.counter_delta(protocol.COUNTER_MIN + 4, protocol.COUNTER_MAX) == 5
