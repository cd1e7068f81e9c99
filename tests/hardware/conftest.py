"""Fixtures: an emulated Khepera II on a pseudo-terminal, in lockstep time."""

from __future__ import annotations

import contextlib

import pytest
import serial  # noqa: F401 - the dev extra's pyserial: fail loudly without it

import kdiff
from kdiff.hardware import client, emulator, transport
from kdiff.hardware.clock import ManualClock

# Table 2, row 1 (kdiff/data/table2_optimization.csv).
TABLE2_ROW1 = dict(start=(0.0, 0.0), target=(300.0, 400.0), obstacle=(100.0, 100.0))


@pytest.fixture
def emulated():
    """``emulated(cfg, scenario, params, faults) -> (client, emulator, clock)``.

    Everything started is stopped and closed at teardown; the client's reply
    timeout is short so a broken link fails fast instead of hanging.
    """
    with contextlib.ExitStack() as stack:

        def start(
            cfg=None,
            scenario=None,
            params=emulator.EmulatorParams(),
            faults=transport.Faults(),
            timeout_s=0.3,
            retries=2,
        ):
            cfg = kdiff.preset("paper", max_steps=400) if cfg is None else cfg
            if scenario is None:
                scenario = kdiff.make_scenario(
                    TABLE2_ROW1["start"],
                    TABLE2_ROW1["target"],
                    [TABLE2_ROW1["obstacle"]],
                    robot_radius_mm=float(cfg.robot.radius_mm),
                )
            clock = ManualClock()
            emu = emulator.KheperaEmulator(cfg, scenario, params, clock)
            server = transport.serve_pty(emu, faults)
            stack.callback(server.stop)
            log = client.CommandLog()
            c = client.KheperaClient.open(
                server.path, timeout_s=timeout_s, retries=retries, log=log
            )
            stack.callback(c.close)
            c.log = log
            return c, emu, clock

        yield start
