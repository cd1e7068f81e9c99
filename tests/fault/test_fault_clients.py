"""Misbehaving clients of the emulator's servers: each one ends its own session,
never the server, and the next client is served as usual.

A client that stops reading, floods and closes, crashes mid-session (a TCP
reset), sends garbage or a line without end, or half-closes, on the TCP
server and on the pseudo-terminal; then a well-behaved client asks for the
version and the counters. Named cases first, then hypothesis' mixtures of
those behaviours (a few examples: each costs well under a second).
"""

from __future__ import annotations

import os
import socket
import struct
import time

import pytest
from fault_cases import record
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import kdiff
from kdiff.hardware import client, emulator, protocol, transport
from kdiff.hardware.clock import ManualClock

LINES = [b"B\r", b"N\r", b"H\r", b"D,5,-5\r\n", b"G,1_0,0\r", b"E\n", b"\r\n"]


@pytest.fixture(scope="module")
def emu():
    cfg = kdiff.preset("paper")
    scenario = kdiff.make_scenario((0, 0), (300, 400), [(100, 100)])
    return emulator.KheperaEmulator(cfg, scenario, clock=ManualClock())


@pytest.fixture
def tcp(emu):
    server = transport.serve_tcp(emu)
    server.send_timeout_s = 0.2  # a client that stops reading is dropped soon
    yield server
    server.stop()


@pytest.fixture
def pty(emu):
    server = transport.serve_pty(emu)
    server.stale_s = 0.1  # a dead client's unfinished line is dropped soon
    yield server
    server.stop()


def served(server, url: str) -> bool:
    """A well-behaved client gets its answers, and the server lives on."""
    try:
        with client.KheperaClient.open(url, timeout_s=2.0, retries=1) as c:
            ok = c.version() == emulator.VERSION and len(c.read_counters()) == 2
    except Exception:
        ok = False
    return ok and server.thread.is_alive() and getattr(server, "error", None) is None


def tcp_client(server, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket()
    if rcvbuf is not None:  # a small window: a client that stops reading
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect((server.host, server.port))
    return s


def reset(s: socket.socket) -> None:
    """Close with a TCP reset, as a crashed process's socket may end."""
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()


def act(s: socket.socket, actions) -> None:
    """Send/read as told, ignoring what the far end does about it."""
    for kind, data in actions:
        try:
            if kind == "send":
                s.sendall(data)
            elif kind == "read":
                s.settimeout(0.05)
                s.recv(4096)
        except OSError:
            pass


TCP_CASES = {
    "stops-reading": lambda s: (act(s, [("send", b"B\r" * 60000)]), time.sleep(0.5)),
    "floods-and-closes": lambda s: (act(s, [("send", b"N\rB\r" * 5000)]), s.close()),
    "crashes-mid-session": lambda s: (act(s, [("send", b"B\rH\r" * 500)]), reset(s)),
    "crashes-mid-line": lambda s: (act(s, [("send", b"D,5")]), reset(s)),
    "sends-garbage": lambda s: act(s, [("send", bytes(range(256)) * 64)]),
    "a-line-without-end": lambda s: act(s, [("send", b"D" * 100000)]),
    "half-closes": lambda s: (act(s, [("send", b"B\r")]), s.shutdown(socket.SHUT_WR)),
}


@pytest.mark.parametrize("case", sorted(TCP_CASES))
def test_a_misbehaving_tcp_client_ends_only_its_own_session(tcp, case):
    s = tcp_client(tcp, rcvbuf=4096)
    try:
        TCP_CASES[case](s)
    finally:
        s.close()
    ok = served(tcp, tcp.url)
    record("fault", f"emulator: TCP client that {case.replace('-', ' ')}", ok)
    assert ok, case


PTY_CASES = {
    "stops-reading": b"B\r" * 20000,
    "floods-and-closes": b"N\rB\rH\r" * 2000,
    "sends-garbage": bytes(range(256)) * 64,
    "a-line-without-end": b"D" * 100000,
}


@pytest.mark.parametrize("case", sorted(PTY_CASES))
def test_a_misbehaving_pty_client_ends_only_its_own_session(pty, case):
    fd = os.open(pty.path, os.O_RDWR | os.O_NOCTTY)
    try:
        data = PTY_CASES[case]
        for i in range(0, len(data), 1024):
            os.write(fd, data[i : i + 1024])
        time.sleep(0.3)
    finally:
        os.close(fd)
    ok = served(pty, pty.path)
    record("fault", f"emulator: pty client that {case.replace('-', ' ')}", ok)
    assert ok, case


ACTIONS = st.lists(
    st.tuples(st.just("send"), st.lists(st.sampled_from(LINES), max_size=300)).map(
        lambda t: (t[0], b"".join(t[1]))
    )
    | st.tuples(st.just("send"), st.binary(max_size=600))
    | st.tuples(st.just("read"), st.none()),
    max_size=6,
)
ENDINGS = st.sampled_from(["close", "reset", "shutdown", "leave open"])


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(actions=ACTIONS, ending=ENDINGS)
def test_any_mixture_of_client_behaviours_leaves_the_server_serving(
    tcp, actions, ending
):
    s = tcp_client(tcp, rcvbuf=4096)
    act(s, actions)
    if ending == "reset":
        reset(s)
    elif ending == "shutdown":
        s.shutdown(socket.SHUT_WR)
    elif ending == "close":
        s.close()
    else:  # "leave open": the next client waits for this one to be dropped
        time.sleep(0.05)
    s.close()
    ok = served(tcp, tcp.url)
    record("fault", "emulator: a mixture of client behaviours", ok)
    assert ok


NUMBERS = st.one_of(
    st.integers(protocol.COUNTER_MIN, protocol.COUNTER_MAX).map(str),
    st.integers().map(str),
    st.sampled_from(["1_0", "+1_0", "+5", " 5", "0x5", "5.0", "\u0665", "", "-"]),
    st.text(st.characters(blacklist_characters="\r\n,"), max_size=4),
)
PROTOCOL_LINES = st.builds(
    lambda letter, args: ",".join([letter, *args]),
    st.sampled_from([*protocol.ARGUMENTS, "T", "X", "d", ""]),
    st.lists(NUMBERS, max_size=5),
)


@settings(max_examples=40, deadline=None)
@given(st.lists(PROTOCOL_LINES, min_size=1, max_size=20))
def test_every_protocol_line_gets_its_reply_or_the_error_reply(emu, lines):
    for line in lines:
        reply = emu.handle(line)
        parsed = protocol.parse_command(line)
        ok = reply == protocol.ERROR_REPLY or (
            parsed is not None and reply.split(",")[0] == parsed[0].lower()
        )
        record("fault", "emulator: a random protocol line", ok)
        assert ok, (line, reply)
    emu.handle("G,0,0")  # back near the start for the next example
    emu.handle("D,0,0")


def test_a_bug_in_the_emulator_stops_the_server_and_is_kept(emu, monkeypatch):
    server = transport.serve_tcp(emu)
    monkeypatch.setattr(emu, "handle", lambda line: 1 / 0)
    try:
        s = tcp_client(server)
        s.sendall(b"B\r")
        server.thread.join(timeout=5)
        s.close()
    finally:
        server.stop()
    assert not server.thread.is_alive()
    assert isinstance(server.error, ZeroDivisionError)  # emulate: exit 1, one line
