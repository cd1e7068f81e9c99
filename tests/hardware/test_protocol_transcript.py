"""A literal byte transcript of the serial protocol, against the emulator.

Every command and every expected reply is written out as bytes here, from
shared/khepera/protocol.md (one ASCII command per line; the reply is the
command's letter in lower case, then comma-separated values, CR/LF
terminated; ``D,l,r`` and ``h,l,r``/``e,l,r`` are left then right; 1 speed
unit = 8 mm/s, 1 counter tick = 0.08 mm; ``B`` -> ``b,5.02,5.01``). The error
line ``z,Protocol error`` is not in protocol.md: it is the reply
kdiff/hardware/protocol.py documents (ERROR_REPLY) for a malformed command.
Nothing here goes through kdiff's parser or formatter: the emulator is
driven through its in-process link (:class:`transport.LoopbackPort`) with
the bytes a terminal would send, and what comes back is compared byte for
byte. The emulator is ideal (no lag, slip, noise, latency), on a manual clock.
"""

from __future__ import annotations

import pytest

import kdiff
from kdiff.hardware import emulator, transport
from kdiff.hardware.clock import ManualClock


@pytest.fixture(scope="module")
def link():
    """``(send, clock)``: ``send(bytes) -> every byte the robot wrote back``."""
    cfg = kdiff.preset("paper", max_steps=10)
    # Nothing within any sensor's 50 mm while turning on the spot at (0, 0).
    scene = kdiff.make_scenario((0.0, 0.0), (300.0, 400.0), [(1000.0, -1000.0)])
    clock = ManualClock()
    port = transport.LoopbackPort(
        emulator.KheperaEmulator(cfg, scene, emulator.EmulatorParams(), clock)
    )

    def send(data: bytes) -> bytes:
        port.write(data)
        return port.read(4096)

    return send, clock


def test_a_transcript_of_counters_and_speeds(link):
    send, clock = link
    assert send(b"G,0,0\r\n") == b"g\r\n"
    assert send(b"H\r\n") == b"h,0,0\r\n"
    assert send(b"D,10,-10\r\n") == b"d\r\n"  # left +10, right -10 units
    clock.sleep(0.1)
    # 10 units = 80 mm/s; in 0.1 s the left wheel runs 8 mm = 100 ticks of
    # 0.08 mm forward, the right wheel as many backward.
    assert send(b"H\r\n") == b"h,100,-100\r\n"
    assert send(b"E\r\n") == b"e,10,-10\r\n"
    # Lower-case command letter, LF only: the emulator accepts it too.
    assert send(b"d,5,7\n") == b"d\r\n"
    clock.sleep(0.1)
    # Left 5 units = 40 mm/s -> 4 mm = 50 ticks; right 7 units -> 70 ticks.
    assert send(b"E\r") == b"e,5,7\r\n"  # CR only
    assert send(b"H\r\n") == b"h,150,-30\r\n"
    assert send(b"G,-2,3\r\n") == b"g\r\n"
    assert send(b"D,0,0\r\n") == b"d\r\n"
    clock.sleep(0.1)
    assert send(b"H\r\n") == b"h,-2,3\r\n"
    assert send(b"E\r\n") == b"e,0,0\r\n"


def test_line_endings_and_several_commands_in_one_write(link):
    send, _ = link
    assert send(b"\r\n") == b""  # a blank line gets no reply
    assert send(b"B\r\n") == b"b,5.02,5.01\r\n"
    assert send(b"B\rB\nB\r\n") == b"b,5.02,5.01\r\n" * 3
    # A command is answered only once its line is complete.
    assert send(b"B") == b""
    assert send(b"\r\n") == b"b,5.02,5.01\r\n"


def test_proximity_with_nothing_in_range(link):
    send, _ = link
    assert send(b"N\r\n") == b"n,0,0,0,0,0,0,0,0\r\n"


@pytest.mark.parametrize(
    "line",
    [
        b"D,10\r\n",  # one argument missing
        b"D,1,2,3\r\n",  # one too many
        b"D,a,b\r\n",  # not integers
        b"D,200,0\r\n",  # beyond +-127 units
        b"X\r\n",  # no such command
        b"H,1\r\n",  # H takes none
    ],
)
def test_a_malformed_line_gets_the_error_reply_and_changes_nothing(link, line):
    send, clock = link
    assert send(b"D,3,-4\r\n") == b"d\r\n"
    assert send(b"G,7,8\r\n") == b"g\r\n"
    assert send(line) == b"z,Protocol error\r\n"
    clock.sleep(0.1)
    # Still the D,3,-4 before it: 3 units -> 2.4 mm = 30 ticks, -4 -> -40.
    assert send(b"E\r\n") == b"e,3,-4\r\n"
    assert send(b"H\r\n") == b"h,37,-32\r\n"
    assert send(b"D,0,0\r\n") == b"d\r\n"
