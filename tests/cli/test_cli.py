"""Tests of ``python -m kdiff simulate``: JSON, CSV trajectory and input errors."""

from __future__ import annotations

import csv
import gc
import importlib
import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from kdiff import cli
from kdiff.cli import args, interrupt

main_module = importlib.import_module("kdiff.cli.main")  # the face's main is a function
HEADER = (
    "t_s,x_mm,y_mm,heading_rad,v_left_mm_s,v_right_mm_s,"
    "d_left_mm,d_front_mm,d_right_mm,controller"
)
METRIC_KEYS = {
    "path_length_mm",
    "reached",
    "collided",
    "steps",
    "time_s",
    "min_clearance_mm",
    "mean_speed_mm_s",
}
CONFIG_KEYS = {
    "preset",
    "dt_s",
    "wheel_base_mm",
    "robot_radius_mm",
    "goal_tolerance_mm",
    "sensor_ranges_mm",
}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = ["--start", "0,0", "--target", "300,400", "--obstacle", "100,100"]


def run_module(*args, cwd):
    env = dict(
        os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")
    )
    return subprocess.run(
        [sys.executable, "-m", "kdiff", "simulate", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=120,
    )


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """One complete run through ``python -m kdiff``: (json result, csv rows)."""
    tmp = tmp_path_factory.mktemp("cli")
    out = tmp / "traj.csv"
    proc = run_module(
        *SCENE, "--max-steps", "300", "--json", "--trajectory", str(out), cwd=tmp
    )
    assert proc.returncode == 0, proc.stderr
    with open(out, newline="") as fh:
        text = fh.read()
    return json.loads(proc.stdout), text


def test_module_run_prints_one_json_object_with_metrics_and_config(full_run):
    result, _ = full_run
    assert METRIC_KEYS <= set(result)
    assert CONFIG_KEYS <= set(result["config"])
    assert result["reached"] is True and result["collided"] is False
    assert isinstance(result["steps"], int) and 0 < result["steps"] < 300
    assert result["time_s"] == pytest.approx(result["steps"] * 0.05)
    assert result["mean_speed_mm_s"] == pytest.approx(
        result["path_length_mm"] / result["time_s"]
    )
    assert result["min_clearance_mm"] > 0.0
    c = result["config"]
    assert (c["preset"], c["dt_s"], c["wheel_base_mm"]) == ("paper", 0.05, 53.0)
    assert (c["robot_radius_mm"], c["goal_tolerance_mm"]) == (0.0, 2.0)
    assert c["sensor_ranges_mm"] == [50.0, 50.0, 50.0]


def test_csv_has_the_exact_header_and_one_row_per_pose(full_run):
    result, text = full_run
    lines = text.splitlines()
    assert lines[0] == HEADER
    rows = list(csv.DictReader(lines))
    assert len(rows) == result["steps"] + 1
    assert {r["controller"] for r in rows} == {"goal", "avoid"}
    first = rows[0]
    assert float(first["t_s"]) == 0.0
    assert (float(first["x_mm"]), float(first["y_mm"])) == (0.0, 0.0)
    assert float(first["heading_rad"]) == pytest.approx(math.atan2(400, 300), abs=1e-6)
    t = np.array([float(r["t_s"]) for r in rows])
    np.testing.assert_allclose(t, 0.05 * np.arange(len(rows)), atol=1e-9)
    last = rows[-1]
    assert math.hypot(float(last["x_mm"]) - 300, float(last["y_mm"]) - 400) <= 2.0


def test_csv_rows_follow_from_the_paper_kinematics(full_run):
    result, text = full_run
    rows = list(csv.DictReader(text.splitlines()))
    cols = ["x_mm", "y_mm", "heading_rad", "v_left_mm_s", "v_right_mm_s"]
    a = np.array([[float(r[c]) for c in cols] for r in rows])
    dt, wheel_base = 0.05, 53.0
    heading = a[:-1, 2] + dt * (a[:-1, 4] - a[:-1, 3]) / wheel_base
    forward = dt * 0.5 * (a[:-1, 3] + a[:-1, 4])
    np.testing.assert_allclose(heading, a[1:, 2], atol=1e-5)
    np.testing.assert_allclose(
        a[:-1, 0] + forward * np.cos(heading), a[1:, 0], atol=2e-4
    )
    np.testing.assert_allclose(
        a[:-1, 1] + forward * np.sin(heading), a[1:, 1], atol=2e-4
    )
    steps = np.hypot(np.diff(a[:, 0]), np.diff(a[:, 1]))
    assert steps.sum() == pytest.approx(result["path_length_mm"], rel=1e-5)


def test_csv_controller_column_is_avoid_only_when_a_sensor_sees_something(full_run):
    _, text = full_run
    for r in csv.DictReader(text.splitlines()):
        d = [float(r[c]) for c in ("d_left_mm", "d_front_mm", "d_right_mm")]
        assert all(0.0 <= v <= 50.0 for v in d)
        if r["controller"] == "avoid":
            assert min(d) < 50.0


def test_module_run_with_bad_input_exits_2_with_one_line_and_no_csv(tmp_path):
    out = tmp_path / "traj.csv"
    proc = run_module(
        "--start", "100,100", "--target", "300,0", "--obstacle", "100,100",
        "--trajectory", str(out), cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kdiff: error: --start")
    assert proc.stdout == ""
    assert not out.exists() and os.listdir(tmp_path) == []


def run_main(capsys, *args):
    rc = cli.main(["simulate", *args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_summary_line_reports_a_timeout(capsys):
    rc, out, err = run_main(capsys, *SCENE, "--max-steps", "5")
    assert rc == 0 and err == ""
    assert out.startswith("timeout: path ") and " in 5 steps (0.25 s)" in out


@pytest.mark.parametrize(
    "sensor, ranges", [("short", [50.0, 50.0, 50.0]), ("long", [50.0, 300.0, 50.0])]
)
def test_json_config_reports_the_sensor_ranges(capsys, sensor, ranges):
    rc, out, _ = run_main(
        capsys, *SCENE, "--sensor", sensor, "--max-steps", "5", "--json"
    )
    assert rc == 0
    result = json.loads(out)
    assert result["config"]["sensor_ranges_mm"] == ranges
    assert result["config"]["sensor"] == sensor
    assert result["steps"] == 5 and result["reached"] is False


@pytest.mark.parametrize(
    "args, option",
    [
        (
            ["--start", "100,100", "--target", "300,0", "--obstacle", "100,100"],
            "--start",
        ),
        (
            ["--start", "0,0", "--target", "100,110", "--obstacle", "100,100"],
            "--target",
        ),
        (["--start", "nan,0", "--target", "300,0"], "--start"),
        (["--start", "0,0", "--target", "300,inf"], "--target"),
        (["--start", "0,x", "--target", "300,0"], "--start"),
        (["--start", "0,0", "--target", "300"], "--target"),
        (["--start", "0,0"], "--target"),
        (
            ["--start", "0,0", "--target", "300,0", "--obstacle", "1,2,3,4,5"],
            "--obstacle",
        ),
        (
            ["--start", "0,0", "--target", "300,0", "--obstacle", "100,0,0"],
            "--obstacle",
        ),
        (["--start", "0,0", "--target", "300,0", "--dt", "0"], "--dt"),
        (["--start", "0,0", "--target", "300,0", "--dt", "fast"], "--dt"),
        (["--start", "0,0", "--target", "300,0", "--max-steps", "1.5"], "--max-steps"),
        (["--start", "0,0", "--target", "300,0", "--max-steps", "-3"], "--max-steps"),
        (["--start", "0,0", "--target", "300,0", "--preset", "turtle"], "--preset"),
    ],
)
def test_bad_input_exits_2_with_one_stderr_line_naming_the_option(
    capsys, tmp_path, args, option
):
    out = tmp_path / "traj.csv"
    rc, stdout, err = run_main(capsys, *args, "--trajectory", str(out))
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("kdiff: error: ") and option in lines[0]
    assert stdout == ""
    assert not out.exists()


def test_a_khepera_start_too_close_to_an_obstacle_is_rejected(capsys):
    # 20 mm from the face: fine for the particle, not for the 35 mm body.
    args = ["--start", "55,100", "--target", "-200,100", "--obstacle", "100,100"]
    rc, _, err = run_main(capsys, *args, "--preset", "khepera")
    assert rc == 2 and err.startswith("kdiff: error: --start") and "35.0 mm" in err


def test_a_missing_trajectory_directory_is_an_error_before_simulating(capsys, tmp_path):
    out = tmp_path / "missing" / "traj.csv"
    rc, _, err = run_main(capsys, *SCENE, "--trajectory", str(out))
    assert rc == 2 and err.startswith("kdiff: error: --trajectory")
    assert not (tmp_path / "missing").exists()


def test_start_heading_is_given_in_degrees(capsys, tmp_path):
    out = tmp_path / "traj.csv"
    args = ["--start", "0,0,90", "--target", "300,400", "--obstacle", "100,100"]
    rc, _, _ = run_main(capsys, *args, "--max-steps", "5", "--trajectory", str(out))
    assert rc == 0
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert len(rows) == 6
    assert float(rows[0]["heading_rad"]) == pytest.approx(math.pi / 2, abs=1e-6)


def strict_json(text):
    """Parse standard JSON only: Infinity, -Infinity and NaN raise."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize(
    "args, option, shown",
    [
        (["--start", "1e39,0"], "--start", "1e+39"),
        (["--start", "0,0,1e300"], "--start heading", "1e+300"),
        (["--dt", "1e39"], "--dt", "1e+39"),
        (["--dt", "1e-5"], "--dt", "1e-05"),
        (["--obstacle", "1e39,0"], "--obstacle", "1e+39"),
        (["--start", "1e8,1e8"], "--start", "100000000.0"),
        (["--max-steps", "100000000000"], "--max-steps", "100000000000"),
    ],
)
def test_values_float32_cannot_hold_or_resolve_exit_2_naming_option_and_value(
    capsys, args, option, shown
):
    base = {"--start": "0,0", "--target": "300,0", "--max-steps": "5"}
    base.update(dict(zip(args[::2], args[1::2], strict=True)))
    argv = [x for kv in base.items() for x in kv]
    rc, out, err = run_main(capsys, *argv)
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"kdiff: error: {option}")
    assert shown in lines[0]


def test_a_touching_khepera_start_is_refused_not_collided_after_0_steps(capsys):
    args = ["--preset", "khepera", "--start", "40,100", "--target=-200,100"]
    rc, out, err = run_main(capsys, *args, "--obstacle", "100,100")
    assert rc == 2 and out == ""
    assert err.startswith("kdiff: error: --start: start (40.0, 100.0) is inside")


def test_json_is_standard_and_an_infinite_clearance_is_null(capsys):
    rc, out, _ = run_main(capsys, "--start", "0,0", "--target", "300,0", "--json")
    assert rc == 0
    with pytest.raises(ValueError, match="Infinity"):
        strict_json('{"a": Infinity}')  # the parser used here is strict
    result = strict_json(out)
    assert result["min_clearance_mm"] is None  # no obstacle: infinite clearance
    assert result["reached"] is True and result["time_to_target_s"] > 0


def test_json_safe_maps_infinities_to_null_and_refuses_nan():
    assert args.json_safe({"a": [math.inf, 1.5], "b": -math.inf}) == {
        "a": [None, 1.5],
        "b": None,
    }
    with pytest.raises(RuntimeError, match="NaN"):
        args.json_safe({"a": math.nan})


def test_a_trajectory_path_that_is_a_directory_exits_2_before_simulating(
    capsys, tmp_path
):
    rc, out, err = run_main(capsys, *SCENE, "--trajectory", str(tmp_path))
    assert rc == 2 and out == ""
    assert err.startswith("kdiff: error: --trajectory:") and "is a directory" in err
    assert len(err.strip().splitlines()) == 1


def test_a_trajectory_path_below_a_file_exits_2(capsys, tmp_path):
    (tmp_path / "file").write_text("x")
    out_path = tmp_path / "file" / "traj.csv"
    rc, out, err = run_main(capsys, *SCENE, "--trajectory", str(out_path))
    assert rc == 2 and out == "" and "is not a directory" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_trajectory_directory_exits_2(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        rc, out, err = run_main(capsys, *SCENE, "--trajectory", str(locked / "t.csv"))
    finally:
        locked.chmod(0o700)
    assert rc == 2 and out == "" and "not writable" in err


UNDER_A_FILE = [  # (argv before the output path, the output option); no robot
    (["simulate", *SCENE, "--trajectory"], "--trajectory"),
    (["drive", "--port", "/nonexistent/tty", "--target", "1,2", "--trajectory"], None),
    (["drive", "--port", "/nonexistent/tty", "--target", "1,2", "--log"], None),
    (["calibrate", "--port", "/nonexistent/tty", "--out"], None),
    (["calibrate", "--port", "/nonexistent/tty", "--out", "x.json", "--sweep"], None),
]


@pytest.mark.parametrize("argv,option", UNDER_A_FILE)
def test_an_output_path_under_a_regular_file_exits_2_even_as_root(
    capsys, tmp_path, argv, option
):
    """No permission bits involved (root cannot create a file inside a file):
    refused before running, on one line naming the option, nothing written.
    The hardware commands refuse it before opening the port (whose own error
    would name --port)."""
    option = option or argv[-1]
    afile = tmp_path / "afile"
    afile.write_text("keep\n")
    rc = cli.main([*argv, str(afile / "out.csv")])
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert rc == 2 and captured.out == ""
    assert len(lines) == 1 and lines[0].startswith(f"kdiff: error: {option}: ")
    assert str(afile / "out.csv") in lines[0] and "Traceback" not in captured.err
    assert lines[0].endswith("is not a directory")
    assert os.listdir(tmp_path) == ["afile"] and afile.read_text() == "keep\n"


@pytest.mark.parametrize("argv,option", UNDER_A_FILE)
def test_an_output_path_that_is_a_directory_exits_2_before_running(
    capsys, tmp_path, argv, option
):
    option = option or argv[-1]
    rc = cli.main([*argv, str(tmp_path)])
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert rc == 2 and captured.out == "" and len(lines) == 1
    assert lines[0] == f"kdiff: error: {option}: {str(tmp_path)!r} is a directory"
    assert os.listdir(tmp_path) == []


def test_a_failed_csv_write_keeps_the_summary_and_leaves_no_file(
    capsys, tmp_path, monkeypatch
):
    def disk_full(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", disk_full)  # inside the atomic write
    out_path = tmp_path / "traj.csv"
    rc, out, err = run_main(
        capsys, *SCENE, "--max-steps", "5", "--json", "--trajectory", str(out_path)
    )
    assert rc == 2
    assert strict_json(out)["steps"] == 5  # the result was printed first
    lines = err.strip().splitlines()
    assert lines == [
        f"kdiff: error: --trajectory: cannot write {str(out_path)!r}: "
        "No space left on device"
    ]
    assert os.listdir(tmp_path) == []  # no partial CSV, no temporary file


def test_a_trajectory_name_with_a_nul_byte_exits_2(capsys, tmp_path):
    rc, out, err = run_main(capsys, *SCENE, "--trajectory", str(tmp_path / "a\0b"))
    assert rc == 2 and out == "" and "not a valid file name" in err


def test_an_error_naming_a_raw_argument_with_a_line_break_stays_one_line(capsys):
    code = cli.main(["simulate", "--start=0", "--target=0", "--\r=1", "--x\ny=2"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.splitlines()) == 1
    assert "\\r" in err


def test_plot_draws_the_run_as_a_compact_png(capsys, tmp_path):
    plot = tmp_path / "run.png"
    rc, out, err = run_main(capsys, *SCENE, "--max-steps", "150", "--plot", str(plot))
    assert rc == 0 and err == "" and out.startswith("reached: ")
    data = plot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 150_000
    assert os.listdir(tmp_path) == ["run.png"]  # no temporary left


@pytest.mark.parametrize("where", ["missing/run.png", "."])
def test_an_unusable_plot_path_exits_2_before_simulating(capsys, tmp_path, where):
    path = tmp_path / where
    rc, out, err = run_main(capsys, *SCENE, "--plot", str(path))
    assert rc == 2 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("kdiff: error: --plot")


@pytest.mark.parametrize(
    "argv",
    [
        ["--start", "-100,0", "--target", "300,400"],
        ["--start", "-100,-50,-90", "--target", "-300,-400", "--obstacle", "-200,-200"],
        ["--start", "0,0", "--target", "-.5,-1e2", "--obstacle", "-100,-100,5e1"],
        ["--start", "0,0", "--target", "300,0", "--arena", "-500,-500,500,500"],
        ["--start=-100,0", "--target", "300,400"],
    ],
)
def test_negative_coordinates_are_values_not_options(capsys, argv):
    rc, out, err = run_main(capsys, *argv, "--max-steps", "2")
    assert rc == 0 and err == "" and out.startswith("timeout:"), err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--start", "-inf,0", "--target", "3,0"], "--start: '-inf' is not a finite"),
        (["--start", "0,0", "--target", "300,0", "--dt", "-0.05"], "--dt must be in"),
        (["--start", "-", "--target", "3,0"], "--start: expected 2 or 3"),
    ],
)
def test_a_bad_negative_value_is_refused_naming_its_option(capsys, argv, message):
    rc, out, err = run_main(capsys, *argv)
    assert rc == 2 and out == "" and len(err.splitlines()) == 1
    assert message in err, err


def _conclusion_files(tmp_path):
    """name -> (file, what the refusal says): the CLI face of tests/io's set."""
    good = {"avoid": np.zeros((27, 2)), "goal": np.zeros((9, 2))}
    files = {}
    for name, change, says in (
        ("overflow", {"avoid": np.full((27, 2), 1e39)}, "overflows float32"),
        ("complex", {"goal": np.zeros((9, 2), complex)}, "real floating"),
        ("bool", {"avoid": np.zeros((27, 2), bool)}, "real floating"),
        ("strings", {"avoid": np.full((27, 2), "1")}, "real floating"),
    ):
        np.savez(tmp_path / f"{name}.npz", **(good | change))
        files[name] = (tmp_path / f"{name}.npz", says)
    np.save(tmp_path / "plain.npy", good["avoid"])
    files["plain"] = (tmp_path / "plain.npy", "plain .npy")
    (tmp_path / "empty.npz").write_bytes(b"")
    files["empty"] = (tmp_path / "empty.npz", "is empty")
    raw = (tmp_path / "overflow.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 3])
    files["truncated"] = (tmp_path / "cut.npz", "corrupt or truncated")
    return files


@pytest.mark.parametrize(
    "name", ["overflow", "complex", "bool", "strings", "plain", "empty", "truncated"]
)
def test_a_bad_conclusions_file_exits_2_in_one_line_naming_it(capsys, tmp_path, name):
    path, says = _conclusion_files(tmp_path)[name]
    rc, out, err = run_main(capsys, *SCENE, "--conclusions", str(path))
    assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
    assert err.startswith("kdiff: error: --conclusions: ") and str(path) in err
    assert says in err and "Traceback" not in err


def _ctrl_c_in_a_gc_callback(phase, info):
    if phase == "start":  # as a SIGINT that lands while JAX's gc callback runs
        signal.getsignal(signal.SIGINT)(signal.SIGINT, None)


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler for one test, whatever the run inherited:
    a background job (``nohup make test &``) starts with SIGINT ignored, and
    then :func:`kdiff.cli.interrupt.remembered_interrupts` rightly changes
    nothing (test_an_ignored_sigint_stays_ignored)."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


@pytest.mark.usefixtures("python_sigint")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_python_drops_in_a_gc_callback_is_not_lost():
    with pytest.raises(KeyboardInterrupt):
        with interrupt.remembered_interrupts():
            gc.callbacks.append(_ctrl_c_in_a_gc_callback)
            try:
                gc.collect()  # the KeyboardInterrupt raised here is dropped
            finally:
                gc.callbacks.remove(_ctrl_c_in_a_gc_callback)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    interrupt.check_interrupted()  # forgotten once handled


@pytest.mark.usefixtures("python_sigint")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_dropped_ctrl_c_during_simulate_exits_130_in_one_line(capsys, monkeypatch):
    real = args.simulation_config

    def config_then_dropped_ctrl_c(*a):
        gc.callbacks.append(_ctrl_c_in_a_gc_callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(_ctrl_c_in_a_gc_callback)
        return real(*a)

    monkeypatch.setattr(main_module, "simulation_config", config_then_dropped_ctrl_c)
    rc, _, err = run_main(capsys, *SCENE, "--max-steps", "2")
    assert rc == 130 and err == "kdiff: interrupted\n"


def test_an_ignored_sigint_stays_ignored():
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with interrupt.remembered_interrupts():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
