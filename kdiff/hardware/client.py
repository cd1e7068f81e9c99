"""A Khepera II client on pyserial: one method per command, units converted.

The port is a pyserial URL (``serial.serial_for_url``): ``/dev/ttyUSB0`` for
the robot, ``socket://HOST:PORT`` for the TCP emulator, or the pseudo-terminal
path ``python -m kdiff emulate --pty`` prints. The line format is 8 data bits,
no parity, 2 stop bits; the baud rate is the robot's jumper setting (38400 by
default, the Player driver's; the Python drivers use 9600).

Every command is one transaction (:meth:`KheperaClient.command`): discard any
stale input, send the line, read one reply line within ``timeout_s``, check it
(:func:`kdiff.hardware.protocol.parse_reply`). A reply that does not parse (a
garbled line) makes the client *resync*: it drains whatever else is arriving
until the line is quiet for one character time, then sends the command again.
A missing reply (timeout) is retried the same way. After ``retries`` retries
it raises the last error (:class:`~kdiff.hardware.protocol.LinkTimeout` or
:class:`~kdiff.hardware.protocol.ReplyError`); a ``z`` reply (the robot
rejected the command) and a closed link
(:class:`~kdiff.hardware.protocol.LinkClosed`) are raised at once. Every error
names the command and the reply. All commands the runner uses are idempotent,
so a retry after a lost reply is safe.

``log(t_s, kind, line)`` is called for every line sent (``"tx"``) and
received (``"rx"``), and for every timeout, resync and error, with the
monotonic time of the event (:class:`CommandLog` keeps them).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from kdiff.hardware import protocol
from kdiff.hardware.protocol import (
    LinkClosed,
    LinkTimeout,
    ProtocolError,
    ReplyError,
    Units,
)

DEFAULT_BAUD = 38400
DEFAULT_TIMEOUT_S = 0.2
DEFAULT_RETRIES = 2


class CommandLog:
    """Timestamped record of a session: ``(t_s, kind, line)`` tuples."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self.t0 = clock()
        self.entries: list[tuple[float, str, str]] = []

    def __call__(self, t_s: float, kind: str, line: str) -> None:
        self.entries.append((t_s - self.t0, kind, line))

    def write(self, path: str) -> None:
        """CSV ``t_s,kind,line``, one event per row (atomic)."""
        from kdiff.io.provenance import write_csv_atomic

        write_csv_atomic(
            path,
            ("t_s", "kind", "line"),
            ((f"{t:.6f}", k, line) for t, k, line in self.entries),
        )


def open_port(url: str, baud: int = DEFAULT_BAUD, timeout_s: float = DEFAULT_TIMEOUT_S):
    """Open a pyserial port from a URL (8 data bits, no parity, 2 stop bits)."""
    import serial

    _check_url_port(url)
    try:
        return serial.serial_for_url(
            url,
            baudrate=baud,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_TWO,
            timeout=timeout_s,
            write_timeout=timeout_s,
        )
    except (serial.SerialException, ValueError, OSError) as e:
        raise LinkClosed(f"cannot open port {url!r}: {e}", "", None) from None


def _check_url_port(url: str) -> None:
    """A :class:`LinkClosed` naming the port of a network URL (``socket://``,
    ``rfc2217://``) outside 1-65535 (pyserial's own message is about logging)."""
    import urllib.parse

    scheme, _, rest = url.partition("://")
    if not rest or scheme not in ("socket", "rfc2217"):
        return
    try:
        port = urllib.parse.urlsplit(url).port
    except ValueError:
        port = -1
    if port is None or not 1 <= port <= 65535:
        netloc = rest.split("/", 1)[0].split("?", 1)[0]
        raise LinkClosed(
            f"cannot open port {url!r}: {netloc!r} has no port in 1-65535", "", None
        )


class KheperaClient:
    """The protocol over an open pyserial port (or anything with its API).

    Args:
        port: a pyserial ``Serial`` (see :func:`open_port`).
        units: conversion factors at the boundary.
        timeout_s: how long to wait for one reply line.
        retries: how many times to resend after a timeout or a garbled reply.
        log: ``log(t_s, kind, line)`` callback, or None.
    """

    def __init__(
        self,
        port,
        units: Units = Units(),
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        log: Callable[[float, str, str], None] | None = None,
    ):
        if not (timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries!r}")
        self.port = port
        self.units = units
        self.timeout_s = timeout_s
        self.retries = retries
        self._log = log

    @classmethod
    def open(cls, url: str, baud: int = DEFAULT_BAUD, **kwargs) -> KheperaClient:
        """Open ``url`` (see the module docstring) and wrap it."""
        timeout_s = kwargs.get("timeout_s", DEFAULT_TIMEOUT_S)
        return cls(open_port(url, baud, timeout_s), **kwargs)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        try:
            self.port.close()
        except Exception:  # closing a dead link must not mask the first error
            pass

    # -- transactions ------------------------------------------------------

    def _note(self, kind: str, line: str) -> None:
        if self._log is not None:
            self._log(time.monotonic(), kind, line)

    def _io(self, fn, command: str):
        import serial

        try:
            return fn()
        except (serial.SerialException, OSError) as e:
            self._note("error", f"{command}: link closed: {e}")
            raise LinkClosed(f"serial link closed: {e}", command) from None

    def _set_timeout(self, timeout_s: float, command: str) -> None:
        # pyserial reconfigures the port on every assignment: only when it changes
        if self.port.timeout != timeout_s:
            self._io(lambda: setattr(self.port, "timeout", timeout_s), command)

    def _read_line(self, command: str) -> str | None:
        self._set_timeout(self.timeout_s, command)
        raw = self._io(lambda: self.port.read_until(b"\n"), command)
        if not raw.endswith(b"\n"):
            self._note("timeout", raw.decode("ascii", "replace"))
            return None
        line = raw.decode("ascii", "replace").strip()
        self._note("rx", line)
        return line

    def _resync(self, command: str) -> None:
        """Drain the input until it is quiet (garbled or late lines)."""
        self._set_timeout(0.02, command)
        drained = b""
        for _ in range(100):
            chunk = self._io(lambda: self.port.read(256), command)
            if not chunk:
                break
            drained += chunk
        self._io(self.port.reset_input_buffer, command)
        self._note("resync", drained.decode("ascii", "replace"))

    def command(self, line: str):
        """Send one command line and return its parsed reply (module docstring)."""
        last: ProtocolError | None = None
        for _attempt in range(self.retries + 1):
            self._io(self.port.reset_input_buffer, line)
            self._note("tx", line)
            self._io(lambda: self.port.write(line.encode("ascii") + b"\r\n"), line)
            reply = self._read_line(line)
            if reply is None:
                last = LinkTimeout(f"no reply within {self.timeout_s} s", line)
                continue
            try:
                return protocol.parse_reply(line, reply)
            except ReplyError as e:
                if reply.startswith("z"):
                    self._note("error", str(e))
                    raise
                last = e
                self._resync(line)
        self._note("error", str(last))
        raise last

    # -- the commands ------------------------------------------------------

    def version(self) -> tuple[str, ...]:
        """``B``: BIOS and protocol versions, e.g. ``("5.02", "5.01")``."""
        return self.command("B")

    def set_speed_units(self, left: int, right: int) -> None:
        """``D``: wheel speeds in robot units (a RangeError beyond +-127)."""
        self.command(protocol.encode_speed(left, right, self.units))

    def set_speed(self, v_left_mm_s: float, v_right_mm_s: float) -> tuple[int, int]:
        """``D`` from mm/s (rounded to units, clipped); returns the units sent."""
        left = self.units.speed_to_units(v_left_mm_s)
        right = self.units.speed_to_units(v_right_mm_s)
        self.set_speed_units(left, right)
        return left, right

    def stop(self) -> None:
        self.set_speed_units(0, 0)

    def stop_quietly(self) -> bool:
        """Best-effort ``D,0,0``, errors swallowed; True if it was acknowledged.

        The input is drained first (the late reply of a transaction cut short
        by a signal), and a garbled reply or a timeout gets one retry. A
        ``KeyboardInterrupt`` during it (a second Ctrl-C) makes it try once
        more, then it is re-raised.
        """
        retries, self.retries = self.retries, min(self.retries, 1)
        try:
            self._resync("D,0,0")
            self.stop()
            return True
        except KeyboardInterrupt:
            self._note("error", "emergency stop D,0,0 interrupted: once more")
            self.stop_quietly()
            raise
        except Exception as e:
            self._note("error", f"emergency stop D,0,0 failed: {e}")
            return False
        finally:
            self.retries = retries

    def read_speed_mm_s(self) -> tuple[float, float]:
        """``E``: measured wheel speeds in mm/s."""
        left, right = self.command("E")
        return self.units.units_to_speed(left), self.units.units_to_speed(right)

    def read_counters(self) -> tuple[int, int]:
        """``H``: position counters in ticks."""
        return self.command("H")

    def read_counters_mm(self) -> tuple[float, float]:
        left, right = self.read_counters()
        return self.units.ticks_to_mm(left), self.units.ticks_to_mm(right)

    def set_counters(self, left: int, right: int) -> None:
        """``G``: set the position counters (ticks)."""
        self.command(protocol.encode("G", (left, right)))

    def reset_counters(self) -> None:
        self.set_counters(0, 0)

    def move_to(self, left_ticks: int, right_ticks: int) -> None:
        """``C``: position control to the given counter values."""
        self.command(protocol.encode("C", (left_ticks, right_ticks)))

    def motion_status(self) -> tuple[int, ...]:
        """``K``: (on target, mode, error) for the left then the right wheel."""
        return self.command("K")

    def on_target(self) -> bool:
        status = self.motion_status()
        return bool(status[0] and status[3])

    def read_proximity(self) -> np.ndarray:
        """``N``: the eight proximity readings (0-1023), shape (8,)."""
        return np.array(self.command("N"), dtype=int)

    def read_ambient(self) -> np.ndarray:
        """``O``: the eight ambient-light readings, shape (8,)."""
        return np.array(self.command("O"), dtype=int)

    def read_adc(self, channel: int) -> int:
        """``I,ch``: one 10-bit ADC channel (0-1023 = 0-4.096 V)."""
        return self.command(protocol.encode("I", (channel,)))[0]

    def set_led(self, led: int, action: int) -> None:
        """``L,n,action``: LED 0/1 off (0), on (1), toggle (2)."""
        self.command(protocol.encode("L", (led, action)))
