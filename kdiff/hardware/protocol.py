"""The Khepera II serial protocol: command lines, reply lines and units.

Facts from ``shared/khepera/protocol.md`` (K-Team "Khepera2 User Manual"
v1.1, section 6.2, and the drivers it cites). The link is ASCII, one command
per line: an upper-case letter, then comma-separated integer arguments
(``D,5,-5``), terminated by CR (we send ``\\r\\n``; the robot accepts either).
The robot answers with the same letter in lower case, then its values
(``N`` -> ``n,v0,...,v7``), terminated by CR/LF. 8 data bits, no parity, 2 stop
bits: 11 bits on the wire per character.

Units at the boundary (our choices where sources disagree, each a parameter of
:class:`Units`):

- speed (``D``, ``E``): 1 unit = 1 encoder pulse per 10 ms = 8 mm/s
  (RoadNarrows; KiKS measured 8.2 mm/s), integers in ``[-127, 127]``.
- position counters (``G``, ``H``, ``C``): 1 tick = 0.08 mm of wheel travel
  (RoadNarrows, pykhepera; Player's 1/12 mm is the other value), 32-bit signed
  registers that wrap (two's complement, :func:`wrap_counter`; our choice:
  protocol.md gives the width, not the overflow): readers take differences
  modulo 2**32 (:func:`counter_delta`), which is exact for under 171 m a read.

Converting a speed in mm/s rounds to the nearest unit and clips to +-127: the
controllers' outputs are continuous, the robot's commands are not. Sending a
raw out-of-range unit value is a :class:`RangeError` before anything is sent.

Numbers on the line (both ways) are an optional ``-`` and ASCII decimal
digits that fit a 32-bit signed register (:func:`parse_int`): no ``+``,
spaces, ``_`` or other digits (our reading of protocol.md's "integer"
values, the syntax every driver it cites writes).

Malformed commands: the robot answers an unknown command letter or a command
with the wrong number or kind of arguments with :data:`ERROR_REPLY`
(``z,Protocol error``). That line is our recollection of the K-Team BIOS, not
listed in protocol.md's sources, so it is a parameter of the emulator; the
client treats any reply whose letter is not the command's, ``z`` included, as
a :class:`ReplyError`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence

ERROR_REPLY = "z,Protocol error"
MAX_SPEED_UNITS = 127
COUNTER_MIN, COUNTER_MAX = -(2**31), 2**31 - 1
BITS_PER_CHAR = 11  # 1 start, 8 data, 2 stop bits
NUM_IR = 8
ADC_FULL_SCALE_V = 4.096
ADC_MAX = 1023
# Line rates kdiff accepts (our bounds, around the jumper settings of 9600 and
# 38400 in protocol.md): below, one command takes seconds; above, no UART.
BAUD_MIN, BAUD_MAX = 300, 1_000_000
_INTEGER = re.compile(r"-?[0-9]+")

# Number of integer values each command's reply carries (None: free length).
REPLY_VALUES = {
    "A": 0,
    "B": None,  # version strings, e.g. b,5.02,5.01
    "C": 0,
    "D": 0,
    "E": 2,
    "F": 0,
    "G": 0,
    "H": 2,
    "I": 1,
    "J": 0,
    "K": 6,
    "L": 0,
    "N": NUM_IR,
    "O": NUM_IR,
    "P": 0,
    "R": 1,
    "W": 0,
}
# Number of integer arguments each command takes.
ARGUMENTS = {
    "A": 3,
    "B": 0,
    "C": 2,
    "D": 2,
    "E": 0,
    "F": 3,
    "G": 2,
    "H": 0,
    "I": 1,
    "J": 4,
    "K": 0,
    "L": 2,
    "N": 0,
    "O": 0,
    "P": 2,
    "R": 1,
    "W": 2,
}


class ProtocolError(Exception):
    """A command that did not get the reply it should have.

    Attributes:
        command: the command line sent (without the terminator).
        reply: the reply line received, or None if none came.
    """

    def __init__(self, message: str, command: str, reply: str | None = None):
        self.command = command
        self.reply = reply
        got = "no reply" if reply is None else f"reply {reply!r}"
        super().__init__(f"{message} (command {command!r}, {got})")


class ReplyError(ProtocolError):
    """A reply that does not parse as the answer to the command."""


class LinkTimeout(ProtocolError):
    """No complete reply line within the timeout, after every retry."""


class LinkClosed(ProtocolError):
    """The serial link closed (or the far end went away) mid-command."""


class RangeError(ProtocolError, ValueError):
    """A command argument outside what the robot accepts (never sent)."""


@dataclasses.dataclass(frozen=True)
class Units:
    """Conversion factors at the protocol boundary (see the module docstring).

    Attributes:
        speed_unit_mm_s: wheel speed of one ``D``/``E`` unit (8 mm/s).
        tick_mm: wheel travel per position-counter tick (0.08 mm).
        max_speed_units: largest speed magnitude the robot accepts (127).
    """

    speed_unit_mm_s: float = 8.0
    tick_mm: float = 0.08
    max_speed_units: int = MAX_SPEED_UNITS

    def __post_init__(self):
        for name in ("speed_unit_mm_s", "tick_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Units.{name} must be finite and > 0, got {v!r}")
        if not (1 <= self.max_speed_units <= MAX_SPEED_UNITS):
            raise ValueError(
                f"Units.max_speed_units must be in [1, {MAX_SPEED_UNITS}], "
                f"got {self.max_speed_units!r}"
            )

    def speed_to_units(self, v_mm_s: float) -> int:
        """Nearest speed unit, clipped to ``+-max_speed_units``."""
        if not math.isfinite(v_mm_s):
            raise ValueError(f"wheel speed must be finite, got {v_mm_s!r} mm/s")
        u = round(v_mm_s / self.speed_unit_mm_s)
        return max(-self.max_speed_units, min(self.max_speed_units, u))

    def units_to_speed(self, units: int) -> float:
        return units * self.speed_unit_mm_s

    def ticks_to_mm(self, ticks: int) -> float:
        return ticks * self.tick_mm

    def mm_to_ticks(self, mm: float) -> int:
        return round(mm / self.tick_mm)


def encode(letter: str, args: Sequence[int] = ()) -> str:
    """The command line for ``letter`` and integer ``args`` (no terminator).

    Raises:
        ValueError: for an unknown letter or the wrong number of arguments.
    """
    if letter not in ARGUMENTS:
        raise ValueError(f"unknown Khepera II command {letter!r}")
    if len(args) != ARGUMENTS[letter]:
        raise ValueError(
            f"command {letter} takes {ARGUMENTS[letter]} arguments, got {len(args)}"
        )
    return ",".join([letter, *(str(int(a)) for a in args)])


def encode_speed(left_units: int, right_units: int, units: Units = Units()) -> str:
    """``D,l,r``; a :class:`RangeError` if a value is beyond the robot's range."""
    line = f"D,{left_units},{right_units}"
    for side, u in (("left", left_units), ("right", right_units)):
        if not isinstance(u, int) or abs(u) > units.max_speed_units:
            raise RangeError(
                f"{side} speed {u!r} units is outside +-{units.max_speed_units}",
                line,
            )
    return line


def parse_int(text: str) -> int | None:
    """A value on the line (module docstring), or None if it is not one."""
    if not _INTEGER.fullmatch(text) or len(text.lstrip("-").lstrip("0")) > 10:
        return None
    value = int(text)
    return value if COUNTER_MIN <= value <= COUNTER_MAX else None


def wrap_counter(ticks: int) -> int:
    """``ticks`` as the robot's 32-bit signed counter holds it (wrapped)."""
    return (int(ticks) - COUNTER_MIN) % 2**32 + COUNTER_MIN


def counter_delta(new: int, old: int) -> int:
    """The travel from counter value ``old`` to ``new``, ticks, across a wrap."""
    return wrap_counter(new - old)


def parse_command(line: str) -> tuple[str, tuple[int, ...]] | None:
    """The robot's side: ``(letter, args)`` of a command line, None if malformed.

    Malformed: empty, a letter not in the protocol table, an argument that is
    not a line integer (:func:`parse_int`: ``1_0``, ``+5``, `` 5`` and
    ``4294967296`` are not), missing/extra arguments. ``B``'s reply has no
    arguments to parse.
    """
    parts = line.strip().split(",")
    letter = parts[0].upper()
    if letter not in ARGUMENTS or len(parts) - 1 != ARGUMENTS[letter]:
        return None
    args = tuple(parse_int(p) for p in parts[1:])
    if None in args:
        return None
    return letter, args


def parse_reply(command: str, reply: str) -> tuple[int, ...] | tuple[str, ...]:
    """Check a reply line against its command; return its values.

    ``B`` returns its version strings; every other command its integers.

    Raises:
        ReplyError: naming the command and the reply when the letter is not
            the command's in lower case (a ``z`` error reply included), or the
            values are not the right number of integers.
    """
    letter = command[:1].upper()
    parts = reply.strip().split(",")
    if parts[0] != letter.lower():
        if parts[0] == "z":
            raise ReplyError("the robot rejected the command", command, reply)
        raise ReplyError("reply does not answer the command", command, reply)
    values = parts[1:]
    want = REPLY_VALUES.get(letter)
    if want is None:
        return tuple(values)
    if len(values) != want:
        raise ReplyError(f"expected {want} values", command, reply)
    parsed = tuple(parse_int(v) for v in values)
    if None in parsed:
        raise ReplyError("non-integer value in reply", command, reply)
    return parsed


def line_time_s(num_chars: int, baud: float) -> float:
    """Time to send ``num_chars`` characters at ``baud`` (0: instantaneous)."""
    return 0.0 if baud <= 0 else num_chars * BITS_PER_CHAR / baud


def adc_to_volts(value: int) -> float:
    """A 10-bit ADC reading (``I``) in volts (0-4.096 V)."""
    return value * ADC_FULL_SCALE_V / (ADC_MAX + 1)
