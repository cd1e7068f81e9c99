"""Simulation versus robot: one scenario through the emulator, measured.

:func:`emulated_run` drives the emulator (:mod:`kdiff.hardware.emulator`)
with the runner (:mod:`kdiff.hardware.runner`) over an in-process link
(:class:`~kdiff.hardware.transport.LoopbackPort`, lockstep clock, so a run
costs milliseconds per period whatever ``T``) and measures it the way
:class:`kdiff.sim.Metrics` measures a simulation, from the emulator's *true*
state: path length, minimum body clearance, collided (the body touched an
obstacle), the true distance to the target at the end, steps; reached is the
runner's arrival (its odometry within the goal tolerance, no collision), what
a robot knows; and the odometry drift, the distance between the
runner's odometry pose and the true pose at the end (and the heading error).
:func:`simulated_run` is the ideal simulation (:func:`kdiff.sim.rollout`) of
the same configuration and scenario, in the same record.

The runner measures the IR floor at the start (``floor_samples``, in open
space: :func:`kdiff.hardware.ir.calibrate_floor`), as one would on the robot;
the curve itself is the uncalibrated default, so a per-sensor gain spread is
part of the gap.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from kdiff import sim
from kdiff.hardware import client as client_mod
from kdiff.hardware import emulator, runner, transport
from kdiff.hardware.clock import ManualClock


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """One run's measurements (mm, s, rad).

    Attributes:
        reached: the runner arrived (by odometry) without a collision.
        collided: the body touched an obstacle (true state).
        steps: sample periods taken.
        path_length_mm: true path length.
        min_clearance_mm: smallest gap between the body and an obstacle.
        final_distance_mm: true distance to the target at the end.
        odometry_drift_mm: |odometry position - true position| at the end
            (0 for a simulation).
        heading_drift_rad: |odometry heading - true heading| at the end.
        overruns: runner cycles past their deadline (0 for a simulation).
    """

    reached: bool
    collided: bool
    steps: int
    path_length_mm: float
    min_clearance_mm: float
    final_distance_mm: float
    odometry_drift_mm: float = 0.0
    heading_drift_rad: float = 0.0
    overruns: int = 0


def emulated_run(
    config,
    scenario,
    params: emulator.EmulatorParams,
    floor_samples: int = 10,
) -> RunRecord:
    """Drive ``scenario`` (unbatched) on an emulated robot (module docstring)."""
    clock = ManualClock()
    emu = emulator.KheperaEmulator(config, scenario, params, clock)
    port = transport.LoopbackPort(emu)
    c = client_mod.KheperaClient(port, timeout_s=1.0, retries=0)
    start = [float(v) for v in np.asarray(scenario.start)]
    target = np.asarray(scenario.target, dtype=float)
    result = runner.drive(
        c, config, start, target, clock=clock, floor_samples=floor_samples
    )
    x, y, a = emu.true_pose()
    odo = result.rows[-1][1:4]
    final = math.hypot(x - target[0], y - target[1])
    heading_err = math.remainder(odo[2] - a, 2 * math.pi)
    return RunRecord(
        reached=result.outcome == "reached" and not emu.collided,
        collided=emu.collided,
        steps=result.steps,
        path_length_mm=emu.path_length_mm,
        min_clearance_mm=emu.min_clearance_mm,
        final_distance_mm=final,
        odometry_drift_mm=math.hypot(odo[0] - x, odo[1] - y),
        heading_drift_rad=abs(heading_err),
        overruns=result.overruns,
    )


_rollout = jax.jit(sim.rollout)


def simulated_run(config, scenario) -> RunRecord:
    """The ideal simulation of the same configuration and scenario."""
    _, m = _rollout(config, scenario)
    return RunRecord(
        reached=bool(m.reached),
        collided=bool(m.collided),
        steps=int(m.steps),
        path_length_mm=float(m.path_length_mm),
        min_clearance_mm=float(m.min_clearance_mm),
        final_distance_mm=float(m.final_distance_mm),
    )
