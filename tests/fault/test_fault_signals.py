"""A running ``drive`` killed by each signal stops the robot and leaves whole files.

The emulator runs in this process (a TCP server on a real clock), so its
commanded and actual wheel speeds can be read while ``python -m kdiff drive``
(a child process) drives it towards a far target. Once the wheels turn, the
child gets SIGINT, SIGINT twice (a second Ctrl-C 20 ms after the first),
SIGTERM or SIGHUP. Afterwards the emulated robot's wheels must be at 0
(``D,0,0`` went out), the exit status 128 + the signal, stderr one line
without a traceback, and the log and trajectory CSVs whole (they parse, the
log ends with the stop and its reply). A Ctrl-C during start-up (the imports)
is one line too. ``calibrate`` killed mid-sweep stops the robot likewise and
writes no fit.
"""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from fault_cases import ROOT, record

import kdiff
from kdiff.hardware import emulator, transport
from kdiff.hardware.clock import RealClock
from kdiff.io import trajectory_csv

CASES = {
    "SIGINT": (signal.SIGINT,),
    "SIGINT-twice": (signal.SIGINT, signal.SIGINT),
    "SIGTERM": (signal.SIGTERM,),
    "SIGHUP": (signal.SIGHUP,),
}


# On a loaded machine drive warns of each control cycle that ended after its
# deadline (a real-time fact, one line each): not part of how it stops.
_LATE_CYCLE = re.compile(r"^kdiff: warning: cycle \d+ ended .* deadline.*\n", re.M)


def _without_late_cycles(err: str) -> str:
    return _LATE_CYCLE.sub("", err)


@pytest.fixture(scope="module")
def robot():
    cfg = kdiff.preset("paper")
    scenario = kdiff.make_scenario((0, 0), (3000, 4000), [])
    emu = emulator.KheperaEmulator(cfg, scenario, clock=RealClock())
    server = transport.serve_tcp(emu)
    yield emu, server
    server.stop()


def drive(url: str, out: str) -> subprocess.Popen:
    argv = ["drive", "--port", url, "--target", "3000,4000", "--max-steps", "2000"]
    return subprocess.Popen(
        [sys.executable, "-m", "kdiff", *argv, "--trajectory", out],
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=ROOT),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def moving(emu) -> bool:
    """The robot's wheels turn, or are told to (its physics brought up to now)."""
    with emu.lock:
        emu.advance(emu.clock.now())
        return any(v != 0.0 for v in emu.target_mm_s + emu.wheel_mm_s)


def whole_files(out: str) -> tuple[list, bool]:
    """The log's rows, and whether the log ends with the stop and its reply
    and the trajectory parses with at least two rows."""
    try:
        with open(out + ".log.csv", newline="") as fh:
            log = list(csv.DictReader(fh))
        rows = trajectory_csv.read_trajectory_csv(out).poses.shape[0]
    except (OSError, ValueError):
        return [], False
    lines = [r["line"] for r in log if r["kind"] in ("tx", "rx")]
    return log, lines[-2:] == ["D,0,0", "d"] and rows >= 2


@pytest.mark.parametrize("case", sorted(CASES))
def test_drive_killed_by_a_signal_stops_the_robot(robot, tmp_path, case):
    emu, server = robot
    with emu.lock:
        emu.reset()
    out = str(tmp_path / "run.csv")
    proc = drive(server.url, out)
    try:
        deadline = time.monotonic() + 120
        while not moving(emu):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "drive never moved the robot"
            time.sleep(0.05)
        time.sleep(0.3)  # a few cycles in
        for sig in CASES[case]:
            proc.send_signal(sig)
            time.sleep(0.02)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.1)  # the stop's effect, on the emulator's clock
    stopped = not moving(emu)
    status = proc.returncode == 128 + CASES[case][0]
    err = _without_late_cycles(err)
    quiet = err.count("\n") == 1 and "Traceback" not in err and "interrupted" in err
    log, files = whole_files(out)
    record("fault", "drive: killed by a signal, the robot stops", stopped)
    record("fault", "drive: killed by a signal, whole files and one line", bool(files))
    assert stopped, f"{case}: the robot still moves: {emu.target_mm_s}"
    assert status, (case, proc.returncode)
    assert quiet, err
    assert files, log[-4:]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_calibrate_killed_by_a_signal_stops_the_robot_and_writes_nothing(tmp_path, sig):
    cfg = kdiff.preset("khepera")
    wall = (35.0 + 500.0 + 0.5, 0.0, 1000.0)  # touching the front at the start
    scenario = kdiff.make_scenario((0, 0, 0.0), (-300, 0), [wall], robot_radius_mm=35)
    emu = emulator.KheperaEmulator(cfg, scenario, clock=RealClock())
    server = transport.serve_tcp(emu)
    out = tmp_path / "ir.json"
    argv = ["calibrate", "--port", server.url, "--out", str(out), "--steps", "40"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "kdiff", *argv, "--step-mm", "2"],
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=ROOT),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not moving(emu):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "calibrate never moved the robot"
            time.sleep(0.02)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        time.sleep(0.1)
        stopped = not moving(emu) and emu.mode == 1  # D,0,0: speed mode, at 0
    finally:
        if proc.poll() is None:
            proc.kill()
        server.stop()
    err = _without_late_cycles(err)
    ok = proc.returncode == 128 + sig and err.count("\n") == 1 and not out.exists()
    record("fault", "calibrate: killed by a signal, the robot stops", stopped)
    record("fault", "calibrate: killed by a signal, one line, nothing written", ok)
    assert stopped, (emu.mode, emu.wheel_mm_s)
    assert ok and "Traceback" not in err, (proc.returncode, err)


START_UP = {
    "drive": ["drive", "--port", "socket://127.0.0.1:9", "--target", "1,2"],
    "calibrate": ["calibrate", "--port", "socket://127.0.0.1:9", "--out", "x.json"],
    "sweep": ["sweep", "experiments/sweeps/example.toml", "--out", "{tmp}/sweep"],
}


def _wait_for_imports(proc, timeout_s: float = 60.0) -> None:
    """Until the child has begun importing kdiff's dependencies (numpy's
    extension mapped, Linux): a loaded machine can take longer than the
    delays below just to start the interpreter, and a Ctrl-C before any
    kdiff code runs is Python's own (stated in docs/hardware.md)."""
    maps = f"/proc/{proc.pid}/maps"
    deadline = time.monotonic() + timeout_s
    while os.path.exists(maps) and time.monotonic() < deadline:
        try:
            with open(maps) as f:
                if "numpy" in f.read():
                    return
        except OSError:
            return
        time.sleep(0.01)


@pytest.mark.parametrize("command", sorted(START_UP))
@pytest.mark.parametrize("delay_s", [0.3, 1.0])
def test_ctrl_c_during_start_up_is_one_line(tmp_path, command, delay_s):
    argv = [a.format(tmp=tmp_path) for a in START_UP[command]]
    proc = subprocess.Popen(
        [sys.executable, "-m", "kdiff", *argv],
        cwd=tmp_path if command == "calibrate" else ROOT,
        env=dict(os.environ, PYTHONPATH=ROOT),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_for_imports(proc)
    time.sleep(delay_s)  # in the imports (JAX)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    ok = err.count("\n") <= 1 and "Traceback" not in err
    record("fault", f"{command}: Ctrl-C during start-up, one line", ok)
    assert ok and proc.returncode in (130, -signal.SIGINT), (proc.returncode, err)
