"""The real-time runner: kdiff's controllers driving a Khepera II over the link.

Every sample period ``T`` (``config.robot.dt_s``), at ``t_k = t_0 + k T``:

0. (optionally) measure the IR floor in open space (``floor_samples``);
1. read the counters (``H``) and advance the odometry pose by the exact arc of
   the wheels' travel since the last read (:func:`kdiff.model.robot.step_arc`,
   wheel base ``config.robot.wheel_base_mm``);
2. read the eight proximity values (``N``; and the long-range sensor's ADC
   channel, ``I``, when the configuration has one) and turn them into the
   controllers' ``(d_g, d_a, d_d)`` (:mod:`kdiff.hardware.ir`);
3. if the odometry pose is within ``config.sim.goal_tolerance_mm`` of the
   target: stop the motors and end (*reached*); else compute the wheel speeds
   with :func:`kdiff.model.controllers.wheel_speeds` and
   :func:`kdiff.model.robot.command_wheel_speeds` (the same functions as
   :func:`kdiff.sim.rollout`) and send them (``D``, rounded to 8 mm/s units);
4. wait for ``t_{k+1}``. A cycle that ends after ``t_{k+1}`` is an *overrun*:
   it is counted, reported through ``on_overrun`` (with how late it ended)
   and the next cycle starts at once (the schedule is kept, none is skipped).

The run also ends at ``config.sim.max_steps`` cycles (*timeout*). The motors
are stopped on arrival, on Ctrl-C (``KeyboardInterrupt``), on any exception
(the exception is then re-raised), and when the link goes quiet: a command
that gets no reply after the client's retries raises
:class:`~kdiff.hardware.protocol.LinkTimeout`, which is one of those
exceptions (the stop is then best effort: one try).

Row ``k`` of the trajectory is what ``simulate`` writes
(:func:`kdiff.io.trajectory_csv.trajectory_rows`): the (odometry) pose at
``t_k``, the wheel speeds commanded there (as sent, i.e. quantised), the
three inputs and which controller acted;
:func:`kdiff.io.trajectory_csv.write_trajectory_csv` writes it in that format
and :func:`kdiff.io.trajectory_csv.read_trajectory_csv` reads such a file
back as a :class:`kdiff.sim.Trajectory` for :mod:`kdiff.viz.plotting`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from kdiff.hardware import ir, protocol
from kdiff.hardware.clock import RealClock
from kdiff.model import controllers, robot, sensors


@dataclasses.dataclass
class DriveResult:
    """What a run did.

    Attributes:
        outcome: ``"reached"``, ``"timeout"``, ``"interrupted"`` or ``"error"``.
        rows: trajectory rows ``(t_s, x, y, heading, vL, vR, dL, dF, dR,
            avoid)``, one per cycle (odometry pose).
        overruns: cycles that ended after their deadline.
        worst_cycle_s: the longest cycle's work time.
        path_length_mm: odometry path length.
        error: the exception that ended the run, if any.
        ir_model: the IR calibration the run used.
    """

    outcome: str
    rows: list = dataclasses.field(default_factory=list)
    overruns: int = 0
    worst_cycle_s: float = 0.0
    path_length_mm: float = 0.0
    error: BaseException | None = None
    ir_model: ir.IRModel | None = None

    @property
    def steps(self) -> int:
        return max(len(self.rows) - 1, 0)


@jax.jit
def _odometry(x, y, a, d_left_mm, d_right_mm, wheel_base_mm):
    params = robot.RobotParams(wheel_base_mm=wheel_base_mm, dt_s=1.0)
    p = robot.step_arc(robot.Pose(x, y, a), d_left_mm, d_right_mm, params)
    return p.x_mm, p.y_mm, p.heading_rad


@jax.jit
def _control(x, y, a, target, readings, ranges, ctrl, robot_params):
    pose = robot.Pose(x, y, a)
    v, w = controllers.wheel_speeds(pose, target, readings, ranges, ctrl)
    vl, vr = robot.command_wheel_speeds(v[0], v[1], robot_params)
    return vl, vr, w


def drive(
    client,
    config,
    start,
    target,
    ir_model: ir.IRModel | None = None,
    clock=None,
    on_overrun: Callable[[int, float], None] | None = None,
    floor_samples: int = 0,
) -> DriveResult:
    """Run the controllers on the robot from ``start`` to ``target``.

    Args:
        client: a :class:`kdiff.hardware.client.KheperaClient`.
        config: a :class:`kdiff.config.Config` (controllers, sensors, T).
        start: ``(x_mm, y_mm, heading_rad)``, the robot's pose at the start
            (the odometry's origin).
        target: ``(x_mm, y_mm)``.
        ir_model: the calibration of the IR sensors (default: the curve of
            :func:`kdiff.hardware.ir.default_ir_model` with no floor).
        clock: ``now()`` / ``sleep_until(t)`` (default: wall time).
        on_overrun: called with the cycle index and how late it ended, s.
        floor_samples: if > 0, first read this many proximity vectors, 20 ms
            apart, and re-measure the IR floor and threshold from them
            (:func:`kdiff.hardware.ir.calibrate_floor`): nothing may be within
            range of the sensors at the start.

    Returns:
        A :class:`DriveResult`; a KeyboardInterrupt (the command line turns
        SIGTERM and SIGHUP into one too) returns it with outcome
        ``"interrupted"`` after stopping the motors (``motors_stopped`` set on
        its ``error``). Any other exception is
        re-raised after the motors are stopped, with ``motors_stopped`` set on
        it (False when the stop was not acknowledged).
    """
    clock = RealClock() if clock is None else clock
    loop = _loop_constants(config, target)
    if ir_model is None:
        ir_model = ir.default_ir_model(range_mm=loop.ir_range)
    pose = tuple(float(v) for v in start)
    result = DriveResult(outcome="timeout")
    try:
        # Compile before the first deadline, not inside it.
        _odometry(*pose, 0.0, 0.0, loop.wheel_base)
        ranges_np = np.asarray(loop.mapping.ranges_mm, dtype=float)
        _control(*pose, loop.target, ranges_np, loop.ranges, *loop.params)
        client.stop()
        result.ir_model = _measure_floor(client, clock, ir_model, floor_samples)
        client.reset_counters()
        _run_cycles(client, clock, loop, result, pose, on_overrun)
    except KeyboardInterrupt as e:
        e.motors_stopped = client.stop_quietly()
        result.outcome, result.error = "interrupted", e
    except BaseException as e:
        # Recorded on the exception: after a disconnect the stop cannot reach
        # the robot, which then keeps its last speed (it has no link watchdog).
        e.motors_stopped = client.stop_quietly()
        raise
    return result


class _Loop(NamedTuple):
    """What every cycle of :func:`drive` reads, fixed for the run."""

    mapping: ir.SensorMapping  # the eight IR sensors -> the controllers' inputs
    ir_range: float  # the IR sensors' range, mm
    dt: float  # the sample period T, s
    wheel_base: float  # mm
    tolerance: float  # goal tolerance, mm
    target: np.ndarray  # shape=(2,), mm
    ranges: jax.Array  # the controllers' input ranges, mm
    params: tuple  # (controller params, robot params) for _control
    max_steps: int


def _loop_constants(config, target) -> _Loop:
    return _Loop(
        mapping=ir.mapping_for(config),
        ir_range=float(np.min(np.asarray(config.sensors.ranges_mm))),
        dt=float(config.robot.dt_s),
        wheel_base=float(config.robot.wheel_base_mm),
        tolerance=float(config.sim.goal_tolerance_mm),
        target=np.asarray(target, dtype=float),
        ranges=sensors.input_ranges(config.sensors),
        params=(config.controller, config.robot),
        max_steps=config.sim.max_steps,
    )


def _run_cycles(client, clock, loop: _Loop, result: DriveResult, pose, on_overrun):
    """Cycles 0..max_steps (module docstring), appended to ``result``."""
    model = result.ir_model
    x, y, a = pose
    last = (0, 0)
    t0 = clock.now()
    for k in range(loop.max_steps + 1):
        deadline = t0 + (k + 1) * loop.dt
        begin = clock.now()
        (x1, y1, a1), last = _read_odometry(client, (x, y, a), last, loop.wheel_base)
        result.path_length_mm += math.hypot(x1 - x, y1 - y)
        x, y, a = x1, y1, a1
        readings = _sense(client, loop.mapping, model, loop.ir_range)
        vl, vr, w = _control(x, y, a, loop.target, readings, loop.ranges, *loop.params)
        to_target = math.hypot(x - loop.target[0], y - loop.target[1])
        arrived = to_target <= loop.tolerance
        sent = _send(client, vl, vr, stop=arrived or k == loop.max_steps)
        result.rows.append(
            (k * loop.dt, x, y, a, *sent, *readings.tolist(), bool(float(w) > 0.5))
        )
        if arrived:
            result.outcome = "reached"
            return
        _keep_pace(result, clock, k, begin, deadline, on_overrun)


def _read_odometry(client, pose, last, wheel_base: float):
    """The pose moved by the wheel counters since ``last`` (the exact arc,
    :func:`kdiff.model.robot.step_arc`), and the counters read, ticks
    (differences across the 32-bit wrap: :func:`protocol.counter_delta`)."""
    counters = client.read_counters()
    d_left, d_right = (
        client.units.ticks_to_mm(protocol.counter_delta(new, old))
        for new, old in zip(counters, last, strict=True)
    )
    x, y, a = pose
    moved = _odometry(x, y, a, d_left, d_right, wheel_base)
    return tuple(float(v) for v in moved), counters


def _send(client, vl, vr, *, stop: bool) -> tuple[float, float]:
    """Command the wheel speeds (or stop); the speeds sent, mm/s."""
    if stop:
        client.stop()
        return (float(vl), float(vr))
    units = client.set_speed(float(vl), float(vr))
    return tuple(client.units.units_to_speed(u) for u in units)


def _measure_floor(client, clock, model: ir.IRModel, floor_samples: int):
    """The IR model with its floor re-measured from ``floor_samples`` reads,
    20 ms apart (:func:`kdiff.hardware.ir.calibrate_floor`); unchanged at 0.
    """
    if floor_samples <= 0:
        return model
    samples = []
    for _ in range(floor_samples):
        samples.append(client.read_proximity())
        clock.sleep_until(clock.now() + 0.02)
    return ir.calibrate_floor(model, samples)


def _sense(client, mapping, model: ir.IRModel, ir_range: float) -> np.ndarray:
    """The controllers' inputs, mm: the IR distances and the long-range one."""
    distances = ir.ir_distance(model, client.read_proximity())
    long_d = None
    if mapping.long_range is not None:
        counts = client.read_adc(mapping.long_range.channel)
        long_d = ir.long_range_distance(mapping.long_range, counts)
    return ir.controller_inputs(mapping, distances, ir_range, long_d)


def _keep_pace(result: DriveResult, clock, k: int, begin, deadline, on_overrun):
    """Record cycle ``k``'s duration and any overrun, then wait for its deadline."""
    end = clock.now()
    result.worst_cycle_s = max(result.worst_cycle_s, end - begin)
    if end > deadline:
        result.overruns += 1
        if on_overrun is not None:
            on_overrun(k, end - deadline)
    clock.sleep_until(deadline)
