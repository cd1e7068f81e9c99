"""``python -m kdiff emulate`` and ``drive``: end to end over TCP, bad input."""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import subprocess
import sys

import numpy as np
import pytest

from kdiff import cli
from kdiff.cli import UsageError
from kdiff.cli.args import load_conclusions
from kdiff.io import trajectory_csv

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_drive_runs_against_a_tcp_emulator_and_writes_csv_and_log(tmp_path, capsys):
    proc = subprocess.Popen(
        [sys.executable, "-m", "kdiff", "emulate", "--listen", "127.0.0.1:0"]
        + ["--start", "0,0", "--target", "300,400", "--obstacle", "100,100"]
        + ["--time-scale", "4"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 120.0)
        assert ready, "the emulator printed no address within 120 s"
        url = proc.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:"), proc.stderr.read()
        run = tmp_path / "run.csv"
        code = cli.main(
            ["drive", "--port", url, "--target", "300,400", "--time-scale", "4"]
            + ["--trajectory", str(run), "--json", "--max-steps", "400"]
        )
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert code == 0 and summary["outcome"] == "reached"
        with open(run) as fh:
            assert tuple(next(csv.reader(fh))) == trajectory_csv.CSV_COLUMNS
        with open(str(run) + ".log.csv") as fh:
            log = list(csv.DictReader(fh))
        assert {"tx", "rx"} <= {r["kind"] for r in log}
        assert log[-1]["line"] == "d" and log[-2]["line"] == "D,0,0"
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["drive", "--port", "x", "--target", "1"], "--target"),
        (["drive", "--port", "x", "--target", "1,2", "--dt", "0"], "--dt"),
        (["drive", "--port", "x", "--target", "1,2", "--conclusions", "no.npz"], "no"),
        (["drive", "--port", "/nonexistent/tty", "--target", "1,2"], "--port"),
        (["drive", "--port", "x", "--target", "1,2", "--retries", "-1"], "--retries"),
        (["emulate", "--pty", "--listen", "h:1", "--start", "0,0"], "not allowed"),
        (["emulate", "--listen", "nohost", "--start", "0,0"], "--listen"),
        (["emulate", "--pty", "--start", "0,0", "--noise", "-1"], "--noise"),
        (["emulate", "--pty", "--start", "0,0", "--lag-s", "x"], "--lag-s"),
        (["emulate", "--pty", "--start", "0,0", "--obstacle", "0,0"], "--start"),
        (["emulate", "--pty", "--start", "0,0", "--arena", "800,600"], "--start"),
        (["emulate", "--pty", "--start", "9,9", "--arena", "800"], "--arena"),
        (["emulate", "--pty", "--start", "0,0", "--obstacle", "9,0,1,2,3"], "--obst"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_conclusions_load_from_a_plain_or_a_keyed_npz(tmp_path):
    avoid, goal = np.ones((27, 2)), np.zeros((9, 2))
    np.savez(tmp_path / "plain.npz", avoid=avoid, goal=goal)
    np.savez(tmp_path / "keyed.npz", **{"p/row1/avoid": avoid, "p/row1/goal": goal})
    for spec in (tmp_path / "plain.npz", f"{tmp_path / 'keyed.npz'}:p/row1"):
        a, g = load_conclusions(str(spec))
        assert a.shape == (27, 2) and g.shape == (9, 2)
    np.savez(tmp_path / "bad.npz", avoid=np.ones((3, 2)), goal=goal)
    with pytest.raises(UsageError, match=r"shape \(27, 2\)"):
        load_conclusions(str(tmp_path / "bad.npz"))
    with pytest.raises(UsageError, match="no array 'q/avoid'"):
        load_conclusions(f"{tmp_path / 'keyed.npz'}:q")


def test_calibrate_fits_a_wall_sweep_and_drive_takes_the_file(tmp_path, capsys):
    import kdiff
    from kdiff.hardware import emulator, ir, transport
    from kdiff.hardware.clock import RealClock

    cfg = kdiff.preset("khepera")
    wall = (35.0 + 500.0 + 0.5, 0.0, 1000.0)
    scenario = kdiff.make_scenario((0, 0, 0.0), (-300, 0), [wall], robot_radius_mm=35)
    params = emulator.EmulatorParams(ir_ambient_counts=40.0)
    emu = emulator.KheperaEmulator(cfg, scenario, params, RealClock(4.0))
    server = transport.serve_pty(emu)
    try:
        out, sweep = tmp_path / "ir.json", tmp_path / "sweep.csv"
        argv = ["calibrate", "--port", server.path, "--out", str(out)]
        argv += ["--sweep", str(sweep), "--steps", "14", "--step-mm", "5"]
        assert cli.main(argv + ["--samples", "2"]) == 0
    finally:
        server.stop()
    model = ir.load_ir_model(str(out))
    assert model.ambient[2] == pytest.approx(40.0, abs=1.0)
    with open(sweep) as fh:
        assert next(csv.reader(fh))[:2] == ["distance_mm", "ir0"]
    assert cli.main(["drive", "--port", "/nonexistent", "--target", "1,2",
                     "--ir-calibration", str(tmp_path / "no.json")]) == 2  # fmt: skip
    assert "--ir-calibration" in capsys.readouterr().err


@pytest.fixture
def no_serving(monkeypatch):
    """An emulate that gets past its checks fails at once instead of serving."""
    from kdiff.hardware import transport

    def refuse(*args, **kwargs):
        raise RuntimeError("started serving: the option was not refused")

    monkeypatch.setattr(transport, "serve_pty", refuse)
    monkeypatch.setattr(transport, "serve_tcp", refuse)


EMULATE = ["emulate", "--pty", "--start", "0,0"]
DRIVE = ["drive", "--port", "/nonexistent/tty", "--target", "1,2"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (EMULATE + ["--time-scale", "1e300"], "--time-scale"),
        (EMULATE + ["--time-scale", "1e-300"], "--time-scale"),
        (EMULATE + ["--baud", "1e300"], "--baud"),
        (EMULATE + ["--baud", "1"], "--baud"),
        (EMULATE + ["--noise", "1e300"], "--noise"),
        (EMULATE + ["--slip-sd", "5"], "--slip-sd"),
        (EMULATE + ["--ir-ambient-counts", "5000"], "--ir-ambient-counts"),
        (["emulate", "--listen", "127.0.0.1:99999", "--start", "0,0"], "0-65535"),
        (["emulate", "--listen", "::1:5000", "--start", "0,0"], "[::1]:PORT"),
        (DRIVE + ["--time-scale", "1e300"], "--time-scale"),
        (DRIVE + ["--baud", "1" + "0" * 30], "--baud"),
        (["calibrate", "--port", "x", "--out", "ir.json", "--baud", "1"], "--baud"),
        (["drive", "--port", "socket://127.0.0.1:99999", "--target", "1,2"], "65535"),
        (["calibrate", "--port", "socket://localhost:0", "--out", "ir.json"], "65535"),
    ],
)
def test_every_hardware_option_is_range_checked_at_start(
    argv, message, no_serving, capsys
):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert "Traceback" not in err and "debug|info" not in err


@pytest.mark.parametrize(
    "options, option",
    [
        (["--trajectory", "{dir}"], "--trajectory"),
        (["--trajectory", "/proc/kdiff-run.csv"], "--trajectory"),
        (["--trajectory", "/dev/null"], "--trajectory"),
        (["--log", "{dir}"], "--log"),
        (["--log", "/proc/kdiff-run.log.csv"], "--log"),
        (["--trajectory", "{dir}/run.csv"], "--trajectory"),  # its log: a directory
    ],
)
def test_drive_checks_every_output_before_the_robot_moves(
    tmp_path, options, option, capsys
):
    (tmp_path / "run.csv.log.csv").mkdir()
    argv = DRIVE + [o.format(dir=tmp_path) for o in options]
    assert cli.main(argv) == 2  # not "--port": refused before the port is opened
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"kdiff: error: {option}:"), err


@pytest.mark.parametrize(
    "options, option",
    [
        (["--out", "{dir}"], "--out"),
        (["--out", "/proc/kdiff-ir.json"], "--out"),
        (["--out", "{dir}/ir.json", "--sweep", "/proc/kdiff-sweep.csv"], "--sweep"),
    ],
)
def test_calibrate_checks_every_output_before_the_robot_moves(
    tmp_path, options, option, capsys
):
    argv = ["calibrate", "--port", "/nonexistent/tty"]
    assert cli.main(argv + [o.format(dir=tmp_path) for o in options]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"kdiff: error: {option}:"), err


def test_listen_takes_ipv6_in_brackets_and_the_tcp_server_serves_it():
    import kdiff
    from kdiff.cli.hardware import _listen
    from kdiff.hardware import client, emulator, transport
    from kdiff.hardware.clock import ManualClock

    assert _listen("[::1]:0") == ("::1", 0) and _listen("localhost:5") == (
        "localhost",
        5,
    )
    cfg = kdiff.preset("paper")
    sc = kdiff.make_scenario((0, 0), (100, 0))
    server = transport.serve_tcp(
        emulator.KheperaEmulator(cfg, sc, clock=ManualClock()), "::1"
    )
    try:
        assert server.url.startswith("socket://[::1]:")
        with client.KheperaClient.open(server.url, timeout_s=1.0) as c:
            assert c.version() == emulator.VERSION
    finally:
        server.stop()


def _wall_emulator(wall: bool):
    import kdiff
    from kdiff.hardware import emulator, transport
    from kdiff.hardware.clock import RealClock

    cfg = kdiff.preset("khepera")
    walls = [(35.0 + 500.0 + 0.5, 0.0, 1000.0)] if wall else []
    scenario = kdiff.make_scenario((0, 0, 0.0), (-300, 0), walls, robot_radius_mm=35)
    params = emulator.EmulatorParams(ir_ambient_counts=40.0)
    emu = emulator.KheperaEmulator(cfg, scenario, params, RealClock(4.0))
    return emu, transport.serve_pty(emu)


def test_calibrate_refuses_a_sweep_with_no_wall_in_view_and_stops_the_motors(
    tmp_path, capsys
):
    emu, server = _wall_emulator(wall=False)
    out = tmp_path / "ir.json"
    try:
        argv = ["calibrate", "--port", server.path, "--out", str(out)]
        code = cli.main(argv + ["--steps", "3", "--step-mm", "20", "--samples", "1"])
    finally:
        server.stop()
    err = capsys.readouterr().err
    assert code == 1 and "no sensor rose above its floor" in err and not out.exists()
    assert emu.mode == 1 and emu.target_mm_s == [0.0, 0.0]  # D,0,0 at the end
