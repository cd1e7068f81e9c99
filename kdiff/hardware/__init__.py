"""Section 6 made real: drive a Khepera II over its serial protocol.

Modules, one idea each: :mod:`kdiff.hardware.protocol` (command and reply
lines, units at the boundary, the errors), :mod:`kdiff.hardware.client` (the
pyserial client: timeouts, retries, resync), :mod:`kdiff.hardware.ir` (IR
response curve and its calibrated inverse, calibration fit, the mapping of
the eight sensors to the controllers' inputs, the long-range ADC sensor),
:mod:`kdiff.hardware.emulator` (a protocol-exact Khepera II on kdiff's
physics), :mod:`kdiff.hardware.transport` (its pseudo-terminal, TCP and
in-process links, fault injection), :mod:`kdiff.hardware.clock` (real,
scaled and lockstep time), :mod:`kdiff.hardware.runner` (the real-time
runner), :mod:`kdiff.hardware.gap` (an emulated run measured beside the ideal
simulation), :mod:`kdiff.cli.hardware` (``python -m kdiff emulate``,
``drive`` and ``calibrate``). The client needs the optional extra
``kdiff[hardware]`` (pyserial); the emulator and the IR model need only kdiff.
"""

from kdiff.hardware.client import KheperaClient, open_port
from kdiff.hardware.clock import ManualClock, RealClock
from kdiff.hardware.emulator import KheperaEmulator
from kdiff.hardware.emulator_params import REALISTIC, EmulatorParams, noisy_params
from kdiff.hardware.gap import RunRecord, emulated_run, simulated_run
from kdiff.hardware.ir import (
    IRModel,
    LongRangeModel,
    SensorMapping,
    calibrate_floor,
    controller_inputs,
    default_ir_model,
    fit_ir_model,
    ir_distance,
    ir_reading,
    load_ir_model,
    save_ir_model,
)
from kdiff.hardware.protocol import (
    LinkClosed,
    LinkTimeout,
    ProtocolError,
    RangeError,
    ReplyError,
    Units,
    encode,
    parse_command,
    parse_reply,
)
from kdiff.hardware.runner import DriveResult, drive
from kdiff.hardware.transport import (
    Faults,
    LoopbackPort,
    PtyServer,
    TcpServer,
    serve_pty,
    serve_tcp,
)

__all__ = [
    "DriveResult",
    "EmulatorParams",
    "Faults",
    "IRModel",
    "KheperaClient",
    "KheperaEmulator",
    "LinkClosed",
    "LinkTimeout",
    "LongRangeModel",
    "LoopbackPort",
    "ManualClock",
    "ProtocolError",
    "PtyServer",
    "REALISTIC",
    "RangeError",
    "RealClock",
    "ReplyError",
    "RunRecord",
    "SensorMapping",
    "TcpServer",
    "Units",
    "calibrate_floor",
    "controller_inputs",
    "default_ir_model",
    "drive",
    "emulated_run",
    "encode",
    "fit_ir_model",
    "ir_distance",
    "ir_reading",
    "load_ir_model",
    "noisy_params",
    "open_port",
    "parse_command",
    "parse_reply",
    "save_ir_model",
    "serve_pty",
    "serve_tcp",
    "simulated_run",
]
