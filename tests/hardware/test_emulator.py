"""The emulator: ideal = simulate, whole runs over the pty, its imperfections."""

from __future__ import annotations

import csv
import dataclasses

import matplotlib
import numpy as np
import pytest

import kdiff
from kdiff import cli
from kdiff.hardware import client, emulator, ir, protocol, runner, transport
from kdiff.hardware.clock import ManualClock
from kdiff.io import trajectory_csv
from kdiff.viz import plotting

matplotlib.use("Agg")


def _ideal_reference(cfg, scenario):
    """``simulate`` with the robot's exact arc and its 8 mm/s speed commands."""
    robot = dataclasses.replace(cfg.robot, integrator="arc", quantize=True)
    return kdiff.rollout(dataclasses.replace(cfg, robot=robot), scenario)


@pytest.mark.parametrize("preset", ["paper", "khepera"])
def test_ideal_emulator_reproduces_simulate_within_the_quantisation(emulated, preset):
    cfg = kdiff.preset(preset, max_steps=400)
    c, emu, clock = emulated(cfg)
    start = [float(v) for v in np.asarray(emu.scenario.start)]
    result = runner.drive(c, cfg, start, (300.0, 400.0), clock=clock)
    traj, metrics = _ideal_reference(cfg, emu.scenario)
    steps = int(metrics.steps)
    assert result.outcome == "reached" and bool(metrics.reached)
    assert abs(result.steps - steps) <= 2
    n = min(result.steps, steps) + 1
    ours = np.array([r[1:3] for r in result.rows[:n]])
    ref = np.asarray(traj.poses)[:n, :2]
    # What is left is quantisation: counters in 0.08 mm ticks, and IR readings
    # in whole counts, which near the 50 mm range (under one count per mm) can
    # delay the switch to avoidance by one period; a few mm on the way, under
    # 2 mm at the end and on the path length.
    assert np.max(np.hypot(*(ours - ref).T)) < 10.0
    assert np.hypot(*(ours[-1] - ref[-1])) < 2.0
    length = float(metrics.path_length_mm)
    assert result.path_length_mm == pytest.approx(length, abs=2.0)
    assert emu.path_length_mm == pytest.approx(length, abs=2.0)
    assert not emu.collided and result.overruns == 0


def test_a_table2_run_over_the_pty_writes_simulates_csv_that_plots(emulated, tmp_path):
    cfg = kdiff.preset("khepera", max_steps=400)
    c, emu, clock = emulated(cfg, params=emulator.noisy_params(1.0, seed=1))
    start = [float(v) for v in np.asarray(emu.scenario.start)]
    result = runner.drive(c, cfg, start, (300.0, 400.0), clock=clock, floor_samples=10)
    assert np.allclose(result.ir_model.ambient, 60.0, atol=10.0)
    assert result.outcome == "reached" and not emu.collided
    path = tmp_path / "run.csv"
    trajectory_csv.write_trajectory_csv(str(path), result)
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == trajectory_csv.CSV_COLUMNS
    assert len(rows) == result.steps + 2
    assert {r[-1] for r in rows[1:]} == {"goal", "avoid"}
    traj = trajectory_csv.read_trajectory_csv(str(path))
    fig = plotting.trajectory_figure(traj, emu.scenario, cfg.robot.dt_s)
    plotting.save_figure(fig, str(tmp_path / "run.png"))
    assert (tmp_path / "run.png").stat().st_size > 0
    # odometry drifts from the emulator's true pose under slip and noise
    drift = np.hypot(*(np.array(result.rows[-1][1:3]) - emu.true_pose()[:2]))
    assert 0.0 < drift < 50.0
    kinds = {k for _, k, _ in c.log.entries}
    assert {"tx", "rx"} <= kinds and all(t >= 0 for t, _, _ in c.log.entries)


def test_the_simulate_csv_reads_back_as_the_same_trajectory(tmp_path):
    cfg = kdiff.preset("paper", max_steps=60)
    path = tmp_path / "sim.csv"
    code = cli.main(
        ["simulate", "--start", "0,0", "--target", "300,400", "--obstacle", "100,100"]
        + ["--max-steps", "60", "--trajectory", str(path)]
    )
    assert code == 0
    traj = trajectory_csv.read_trajectory_csv(str(path))
    ref, metrics = kdiff.rollout(
        cfg, kdiff.make_scenario((0, 0), (300, 400), [(100, 100)])
    )
    assert traj.poses.shape == (int(metrics.steps) + 1, 3)
    assert np.allclose(traj.poses, np.asarray(ref.poses)[: int(metrics.steps) + 1])
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a kdiff trajectory"):
        trajectory_csv.read_trajectory_csv(str(bad))


def test_speed_lag_slip_and_encoder_noise_each_act_alone(emulated):
    cases = {
        "lag_s": lambda e: e.wheel_mm_s[0] < 80.0,
        "slip_sd": lambda e: abs(e.pose[0] - 8.0) > 1e-3,
        "encoder_noise_ticks": lambda e: e.counters[0] != 100.0,
    }
    values = {"lag_s": 0.05, "slip_sd": 0.05, "encoder_noise_ticks": 1.0}
    for name, check in cases.items():
        c, emu, clock = emulated(
            scenario=kdiff.make_scenario((0, 0, 0.0), (500, 0)),
            params=emulator.EmulatorParams(**{name: values[name]}),
        )
        c.set_speed_units(10, 10)
        clock.sleep(0.1)
        c.read_counters()
        assert check(emu), name
    # ideal: exactly 80 mm/s for 0.1 s
    c, emu, clock = emulated(scenario=kdiff.make_scenario((0, 0, 0.0), (500, 0)))
    c.set_speed_units(10, 10)
    clock.sleep(0.1)
    assert c.read_counters() == (100, 100) and emu.pose[0] == pytest.approx(8.0)


def test_ir_noise_floor_and_the_20ms_refresh(emulated):
    params = emulator.EmulatorParams(
        ir_noise_counts=5.0, ir_ambient_counts=80.0, ir_refresh_s=0.02
    )
    c, emu, clock = emulated(params=params)
    first = c.read_proximity()
    clock.sleep(0.005)
    assert np.array_equal(c.read_proximity(), first)  # within one refresh
    clock.sleep(0.02)
    later = [c.read_proximity() for _ in range(1)]
    assert not np.array_equal(later[0], first)
    assert abs(float(np.mean(first)) - 80.0) < 15.0


def test_serial_latency_follows_the_baud_rate(emulated):
    c, _, clock = emulated(params=emulator.EmulatorParams(baud=9600.0))
    t = clock.now()
    c.read_proximity()
    reply = len("n," + ",".join(["0"] * 8))
    expected = protocol.line_time_s(1 + 2, 9600) + protocol.line_time_s(reply + 2, 9600)
    assert clock.now() - t == pytest.approx(expected)


def test_a_body_that_meets_an_obstacle_stalls_and_is_flagged(emulated):
    cfg = kdiff.preset("khepera")
    scenario = kdiff.make_scenario(
        (0, 0, 0.0), (500, 0), [(100, 0)], robot_radius_mm=35
    )
    c, emu, clock = emulated(cfg, scenario)
    c.set_speed_units(20, 20)
    clock.sleep(1.0)
    c.read_counters()
    assert emu.collided and emu.pose[0] < 100 - 25 - 35
    assert emu.wheel_mm_s == [0.0, 0.0]


def test_the_tcp_server_speaks_the_same_protocol():
    cfg = kdiff.preset("paper")
    emu = emulator.KheperaEmulator(
        cfg, kdiff.make_scenario((0, 0), (100, 0)), clock=ManualClock()
    )
    server = transport.serve_tcp(emu)
    try:
        with client.KheperaClient.open(server.url, timeout_s=0.5) as c:
            assert c.version() == emulator.VERSION
            assert c.read_counters() == (0, 0)
    finally:
        server.stop()


def test_calibration_sweep_against_a_wall_recovers_the_front_sensors(emulated):
    cfg = kdiff.preset("khepera")
    wall = (35.0 + 1000.0 / 2 + 0.5, 0.0, 1000.0)  # touching the rim at x = 35.5
    scenario = kdiff.make_scenario((0, 0, 0.0), (-300, 0), [wall], robot_radius_mm=35)
    params = emulator.EmulatorParams(ir_gain_spread=0.2, ir_ambient_counts=50.0, seed=3)
    c, emu, clock = emulated(cfg, scenario, params=params)
    d, r = ir.record_sweep(c, step_mm=4.0, num_steps=15, samples=2, clock=clock)
    fit = ir.fit_ir_model(d + 0.5, r)
    test_d = np.full(8, 20.0)
    truth = ir.ir_reading(emu.ir_model, test_d)
    for i in (2, 3):  # the front pair faces the wall
        assert abs(ir.ir_distance(fit, truth)[i] - 20.0) < 2.0
        assert fit.ambient[i] == pytest.approx(50.0, abs=1)


def test_long_front_sensor_on_the_adc_matches_simulate_in_the_ideal():
    from kdiff.hardware import gap

    cfg = kdiff.preset("khepera", "long", max_steps=400)
    # Table 1, row 1: the long sensor sees the obstacle from afar
    sc = kdiff.make_scenario((0, 0), (600, 500), [(350, 350)], robot_radius_mm=35)
    ours = gap.emulated_run(cfg, sc, emulator.EmulatorParams(), floor_samples=0)
    _, ref = _ideal_reference(cfg, sc)
    assert ours.reached and bool(ref.reached)
    assert ours.path_length_mm == pytest.approx(float(ref.path_length_mm), abs=2.0)
    assert ours.odometry_drift_mm < 0.1


def test_counters_wrap_at_32_bits_and_the_odometry_goes_through_the_wrap(emulated):
    c, emu, clock = emulated(scenario=kdiff.make_scenario((0, 0, 0.0), (500, 0)))
    top = protocol.COUNTER_MAX - 50
    c.set_counters(top, top)
    c.set_speed_units(10, 10)  # 100 ticks in 0.1 s: past the top
    clock.sleep(0.1)
    left, right = c.read_counters()
    assert left == right == protocol.COUNTER_MIN + 49
    assert protocol.counter_delta(left, top) == 100
    pose, counters = runner._read_odometry(c, (0.0, 0.0, 0.0), (top, top), 52.0)
    assert pose[0] == pytest.approx(8.0) and counters == (left, right)


@pytest.mark.parametrize(
    "field, value",
    [("slip_sd", 5.0), ("lag_s", 1e300), ("ir_noise_counts", 1e6), ("baud", 1e300)]
    + [("baud", 1.0), ("baud", 1e-300), ("speed_unit_mm_s", 1e300), ("tick_mm", 1e-9)],
)
def test_emulator_parameters_outside_their_range_are_refused(field, value):
    with pytest.raises(ValueError, match=f"EmulatorParams.{field} must be"):
        emulator.EmulatorParams(**{field: value})
    with pytest.raises(ValueError, match="noise level"):
        emulator.noisy_params(1e300)


def test_a_baud_rate_given_is_used_at_noise_level_0():
    assert emulator.noisy_params(0, baud=9600).baud == 9600
    assert emulator.noisy_params(0).baud == 0 and emulator.noisy_params(1).baud == 38400


def test_an_idle_spell_costs_nothing_however_long(emulated):
    import time

    params = emulator.EmulatorParams(lag_s=0.03, ir_refresh_s=0.02)
    c, emu, clock = emulated(params=params)
    c.set_speed_units(5, 5)
    clock.sleep(0.5)
    c.stop()
    clock.sleep(1.0)  # the lag settles to exactly 0
    c.read_counters()
    t = time.perf_counter()
    clock.sleep(1e7)  # days of emulated time
    assert c.read_counters() == c.read_counters()
    assert time.perf_counter() - t < 1.0
    assert emu.wheel_mm_s == [0.0, 0.0] and emu.t_s == pytest.approx(clock.now())
