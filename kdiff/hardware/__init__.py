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
simulation), :mod:`kdiff.hardware.cli` (``python -m kdiff emulate``,
``drive`` and ``calibrate``). The client needs the optional extra
``kdiff[hardware]`` (pyserial); the emulator and the IR model need only kdiff.
"""
