"""The client against the emulator: commands, units, and every link failure.

Each failure is a clear error naming the command and the reply, raised in
bounded time (short reply timeouts, never a hang), with the motors stopped
wherever the robot can still hear the stop.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from kdiff.hardware import protocol, runner, transport
from kdiff.hardware.clock import ManualClock


def test_every_command_of_a_turretless_khepera_is_answered(emulated):
    c, emu, clock = emulated()
    assert c.version() == ("5.02", "5.01")
    assert c.set_speed(40.0, -43.0) == (5, -5)
    clock.sleep(0.1)
    assert c.read_speed_mm_s() == (40.0, -40.0)
    left, right = c.read_counters()
    assert left == 50 and right == -50  # 40 mm/s for 0.1 s = 4 mm = 50 ticks
    c.set_counters(7, 8)
    assert c.read_counters() == (7, 8)
    assert c.read_proximity().shape == (8,) and c.read_ambient().shape == (8,)
    assert 0 <= c.read_adc(0) <= 1023
    c.set_led(0, 2)
    assert emu.leds == [1, 0]
    for line, reply in (("A,1,2,3", "a"), ("F,1,2,3", "f"), ("J,10,64,10,64", "j")):
        c.command(line)
        assert c.log.entries[-1][1:] == ("rx", reply)
    c.command("W,3,42")
    assert c.command("R,3") == (42,)
    c.command("P,0,0")
    c.move_to(100, 100)
    for _ in range(100):
        clock.sleep(0.02)
        if c.on_target():
            break
    assert c.on_target() and c.read_counters() == (100, 100)
    assert c.motion_status()[1] == 0  # position mode


@pytest.mark.parametrize(
    "line",
    ["T,1,2", "X", "D,1", "D,200,0", "P,300,0", "L,5,1", "I,99", "W,300,1", "H,,"],
)
def test_malformed_commands_get_the_error_reply_and_change_nothing(emulated, line):
    c, emu, _ = emulated()
    c.set_speed_units(3, 3)
    with pytest.raises(protocol.ReplyError, match="rejected") as info:
        c.command(line)
    assert info.value.reply == protocol.ERROR_REPLY and info.value.command == line
    assert emu.target_mm_s == [24.0, 24.0]


def test_out_of_range_speed_is_refused_by_the_client_before_sending(emulated):
    c, emu, _ = emulated()
    sent = len(c.log.entries)
    with pytest.raises(protocol.RangeError, match="D,200,0"):
        c.set_speed_units(200, 0)
    assert len(c.log.entries) == sent
    assert c.set_speed(5000.0, -5000.0) == (127, -127)  # mm/s are clipped


def test_a_garbled_reply_is_resynced_and_retried(emulated):
    c, _, _ = emulated(faults=transport.Faults(garble_at=(1,)))
    assert c.read_counters() == (0, 0)
    kinds = [k for _, k, _ in c.log.entries]
    assert kinds.count("tx") == 2 and "resync" in kinds


def test_a_missing_line_times_out_and_is_retried(emulated):
    c, _, _ = emulated(faults=transport.Faults(drop_at=(1,)))
    assert c.read_counters() == (0, 0)
    assert [k for _, k, _ in c.log.entries].count("timeout") == 1


def test_garbled_replies_past_the_retries_raise_naming_command_and_reply(emulated):
    c, _, _ = emulated(faults=transport.Faults(garble_at=(1, 2, 3)), retries=2)
    with pytest.raises(protocol.ReplyError) as info:
        c.read_counters()
    assert info.value.command == "H" and "#?" in info.value.reply
    assert "'H'" in str(info.value)


def test_a_silent_link_times_out_in_bounded_time(emulated):
    c, _, _ = emulated(faults=transport.Faults(silent_after=0), timeout_s=0.1)
    t = time.monotonic()
    with pytest.raises(protocol.LinkTimeout, match="'N'"):
        c.read_proximity()
    assert time.monotonic() - t < 5.0


def _start_pose(emu):
    return [float(v) for v in np.asarray(emu.scenario.start)]


@pytest.mark.parametrize(
    "faults, error",
    [
        (transport.Faults(silent_after=40), protocol.LinkTimeout),
        (transport.Faults(garble_at=tuple(range(40, 400))), protocol.ReplyError),
    ],
)
def test_a_failing_link_mid_run_stops_the_motors_and_raises(emulated, faults, error):
    c, emu, clock = emulated(faults=faults, timeout_s=0.1, retries=1)
    with pytest.raises(error) as info:
        runner.drive(c, emu.config, _start_pose(emu), (300.0, 400.0), clock=clock)
    assert emu.target_mm_s == [0.0, 0.0]
    assert c.log.entries[-1][1] in ("timeout", "rx", "resync", "error")
    # the stop reached the robot, but its acknowledgement did not come back
    assert info.value.motors_stopped is False
    assert ("tx", "D,0,0") in [e[1:] for e in c.log.entries[-6:]]


def test_a_disconnect_mid_run_raises_link_closed_after_trying_to_stop(emulated):
    c, emu, clock = emulated(faults=transport.Faults(close_after=40), timeout_s=0.1)
    with pytest.raises((protocol.LinkClosed, protocol.LinkTimeout)) as info:
        runner.drive(c, emu.config, _start_pose(emu), (300.0, 400.0), clock=clock)
    assert info.value.motors_stopped is False
    kind, line = c.log.entries[-1][1:]
    assert kind == "error" and "emergency stop D,0,0 failed" in line


class _InterruptingClock(ManualClock):
    def __init__(self, exc, after):
        super().__init__()
        self.exc, self.after, self.calls = exc, after, 0

    def sleep_until(self, t_s):
        self.calls += 1
        if self.calls == self.after:
            raise self.exc
        super().sleep_until(t_s)


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), RuntimeError("boom")])
def test_ctrl_c_and_any_exception_stop_the_motors(emulated, exc):
    c, emu, _ = emulated()
    clock = _InterruptingClock(exc, after=10)
    emu.clock = clock
    emu.t_s = clock.now()
    if isinstance(exc, KeyboardInterrupt):
        result = runner.drive(c, emu.config, _start_pose(emu), (300, 400), clock=clock)
        assert result.outcome == "interrupted" and len(result.rows) == 10
    else:
        with pytest.raises(RuntimeError, match="boom"):
            runner.drive(c, emu.config, _start_pose(emu), (300, 400), clock=clock)
    assert emu.target_mm_s == [0.0, 0.0]
