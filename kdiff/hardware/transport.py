"""Links to the emulator: a pseudo-terminal, a local TCP socket, in-process.

Each reads command lines (CR or LF terminated, blank lines ignored) and
writes the emulator's reply lines (CR/LF terminated). At the emulator's baud
rate each command first waits for its own transmission time and then the
reply's on the emulator's clock (11 bits a character): that is the serial
latency. :class:`PtyServer` (:func:`serve_pty`) and :class:`TcpServer`
(:func:`serve_tcp`) serve from a daemon thread, one client at a time, until
stopped, whatever a client does: one that closes, resets or crashes ends its
session, one that stops reading is dropped when a reply has waited
:data:`SEND_TIMEOUT_S` (a pty loses the replies that do not fit, as a serial
line with nobody listening does), and a line longer than :data:`MAX_LINE` characters is
discarded unanswered, as is an unfinished line on a pty that has been quiet
for :data:`STALE_S` (the pty outlives its clients) and, as a UART overruns,
a pty's input beyond :data:`MAX_BACKLOG` bytes ahead of the replies; the next
client is served as usual. An error that is
not the client's (a bug) stops the server and is kept in ``.error``.
:class:`LoopbackPort` is the subset of pyserial's ``Serial`` the
client uses, answered in the caller's thread (experiments).

:class:`Faults` makes any of them garble, drop or withhold replies, or close
the link, at given commands, for the client's error-handling tests.
"""

from __future__ import annotations

import dataclasses
import fcntl
import os
import select
import socket
import struct
import termios
import threading
from typing import TYPE_CHECKING

from kdiff.hardware import protocol

if TYPE_CHECKING:
    from kdiff.hardware.emulator import KheperaEmulator

SEND_TIMEOUT_S = 2.0  # a client that reads nothing for this long is dropped
MAX_LINE = 256  # longest command line kept (the longest real one has 40)
STALE_S = 1.0  # a pty's unfinished line, quiet this long, is dropped
MAX_BACKLOG = 1024  # bytes a pty client may send ahead (one command at a time)


def _pending(fd: int) -> int:
    """Bytes waiting to be read on ``fd``."""
    return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0" * 4))[0]


@dataclasses.dataclass(frozen=True)
class Faults:
    """Line faults injected by a server, for tests of the client's handling.

    Attributes:
        garble_at: command numbers (1-based) whose reply is garbled.
        drop_at: command numbers whose reply is never sent (a missing line).
        silent_after: after this many commands, answer nothing (the link goes
            quiet one way: commands still reach the robot and act).
        close_after: after this many commands, close the link (the far end
            is gone: nothing reaches the robot any more).
    """

    garble_at: tuple[int, ...] = ()
    drop_at: tuple[int, ...] = ()
    silent_after: int | None = None
    close_after: int | None = None


class _LineServer:
    """Reads command lines from a byte stream, writes replies (shared code)."""

    def __init__(self, emulator: KheperaEmulator, faults: Faults = Faults()):
        self.emulator = emulator
        self.faults = faults
        self.stop_event = threading.Event()
        self.count = 0
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.send_timeout_s = SEND_TIMEOUT_S

    def _start(self, target) -> None:
        def run():
            try:
                target()
            except BaseException as e:  # not the client's doing: keep it
                self.error = e

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def _replies(self, buffer: bytearray):
        """Complete lines in ``buffer`` -> (reply bytes or None, close?)."""
        while True:
            cut = [i for i in (buffer.find(b"\r"), buffer.find(b"\n")) if i >= 0]
            if not cut:
                if len(buffer) > MAX_LINE:  # no terminator in sight: noise
                    buffer.clear()
                return
            if min(cut) > MAX_LINE:
                del buffer[: min(cut) + 1]
                continue
            end = min(cut)
            raw = bytes(buffer[:end])
            del buffer[: end + 1]
            line = raw.decode("ascii", "replace").strip()
            if not line:
                continue
            self.count += 1
            f = self.faults
            if f.close_after is not None and self.count > f.close_after:
                yield None, True
                return
            silent = f.silent_after is not None and self.count > f.silent_after
            baud = self.emulator.params.baud
            clock = self.emulator.clock
            clock.sleep(protocol.line_time_s(len(raw) + 2, baud))
            reply = self.emulator.handle(line)
            clock.sleep(protocol.line_time_s(len(reply) + 2, baud))
            if silent or self.count in f.drop_at:
                continue
            if self.count in f.garble_at:
                reply = reply[: max(1, len(reply) // 2)] + "\x7f#?"
            yield (reply + "\r\n").encode("ascii", "replace"), False

    def stop(self) -> None:
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join(timeout=2.0)


class PtyServer(_LineServer):
    """The emulator behind a pseudo-terminal; :attr:`path` is the device."""

    def __init__(self, emulator, faults: Faults = Faults()):
        import tty

        super().__init__(emulator, faults)
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no CR/LF translation
        os.set_blocking(self.master, False)  # a full line drops, never blocks
        self.stale_s = STALE_S
        self.path = os.ttyname(self._slave)

    def _run(self) -> None:
        buffer = bytearray()
        quiet = 0  # polls without a byte
        try:
            while not self.stop_event.is_set():
                ready, _, _ = select.select([self.master], [], [], 0.05)
                if not ready:
                    quiet += 1
                    if quiet * 0.05 >= self.stale_s:  # a dead client's half line
                        buffer.clear()
                    continue
                try:
                    if _pending(self.master) > MAX_BACKLOG:  # a flood: overrun
                        while os.read(self.master, 65536):
                            pass
                    data = os.read(self.master, MAX_BACKLOG)
                except OSError:  # BlockingIOError once drained
                    buffer.clear()
                    continue
                quiet = 0
                buffer += data
                for reply, close in self._replies(buffer):
                    if close:
                        return
                    self._write(reply)
        finally:
            for fd in (self.master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def _write(self, reply: bytes) -> None:
        """Write what the line takes now; the rest is lost (nobody reads the far
        end, whose buffer is full), as on a serial line without flow control."""
        try:
            os.write(self.master, reply)
        except OSError:  # BlockingIOError: full
            pass

    def start(self) -> PtyServer:
        self._start(self._run)
        return self


class TcpServer(_LineServer):
    """The emulator on a TCP socket, one client at a time (``host`` an IPv4 or
    IPv6 address, or a name of an IPv4 one; :attr:`url` for pyserial)."""

    def __init__(self, emulator, host="127.0.0.1", port=0, faults=Faults()):
        super().__init__(emulator, faults)
        ipv6 = ":" in host  # an IPv6 address such as ::1 (no brackets)
        family = socket.AF_INET6 if ipv6 else socket.AF_INET
        self.sock = socket.create_server((host, port), family=family)
        self.sock.settimeout(0.05)
        self.host, self.port = self.sock.getsockname()[:2]
        where = f"[{self.host}]" if ipv6 else self.host
        self.url = f"socket://{where}:{self.port}"

    def _serve(self, conn) -> bool:
        """One client's session; True if a fault closed the link for good."""
        buffer = bytearray()
        with conn:
            while not self.stop_event.is_set():
                conn.settimeout(0.05)
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:  # reset by the peer, or any other end
                    return False
                if not data:
                    return False
                buffer += data
                for reply, close in self._replies(buffer):
                    if close:
                        return True
                    conn.settimeout(self.send_timeout_s)
                    try:
                        conn.sendall(reply)
                    except OSError:  # gone, or not reading: drop the client
                        return False
        return False

    def _run(self) -> None:
        with self.sock:
            while not self.stop_event.is_set():
                try:
                    conn, _ = self.sock.accept()
                except TimeoutError:
                    continue
                except OSError:  # a connection aborted before it was accepted
                    continue
                if self._serve(conn):
                    return

    def start(self) -> TcpServer:
        self._start(self._run)
        return self


class LoopbackPort(_LineServer):
    """An in-process link: the subset of pyserial's ``Serial`` the client uses.

    Writes are answered at once (after the link's transmission times on the
    emulator's clock), so experiments run the client and the emulator without
    a pseudo-terminal or a thread; line handling and faults are the servers'.
    """

    def __init__(self, emulator, faults: Faults = Faults()):
        super().__init__(emulator, faults)
        self.timeout = None
        self._inbox = bytearray()
        self._outbox = bytearray()
        self.closed = False

    def _check(self) -> None:
        if self.closed:
            raise OSError("loopback link closed")

    def write(self, data: bytes) -> int:
        self._check()
        self._inbox += data
        for reply, close in self._replies(self._inbox):
            if close:
                self.closed = True
                return len(data)
            self._outbox += reply
        return len(data)

    def read_until(self, expected: bytes = b"\n") -> bytes:
        self._check()
        end = self._outbox.find(expected)
        end = len(self._outbox) if end < 0 else end + len(expected)
        out = bytes(self._outbox[:end])
        del self._outbox[:end]
        return out

    def read(self, size: int = 1) -> bytes:
        self._check()
        out = bytes(self._outbox[:size])
        del self._outbox[:size]
        return out

    def reset_input_buffer(self) -> None:
        self._check()
        self._outbox.clear()

    def close(self) -> None:
        self.closed = True


def serve_pty(emulator, faults: Faults = Faults()) -> PtyServer:
    """Start serving on a new pseudo-terminal (a daemon thread)."""
    return PtyServer(emulator, faults).start()


def serve_tcp(emulator, host="127.0.0.1", port=0, faults=Faults()) -> TcpServer:
    """Start serving on ``host:port`` (0: any free port; see ``.url``)."""
    return TcpServer(emulator, host, port, faults).start()
