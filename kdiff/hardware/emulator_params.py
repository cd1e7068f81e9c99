"""The emulated Khepera II's imperfections: :class:`EmulatorParams`.

Every imperfection at zero (the defaults) is kdiff's ideal simulator behind
the protocol; :func:`noisy_params` is a realistic robot (:data:`REALISTIC`)
scaled by one noise level. Read by :class:`kdiff.hardware.emulator.KheperaEmulator`
(whose module docstring says what each one does to the physics, the sensing
and the link), re-exported there.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from kdiff.hardware import protocol

PHYSICS_DT_S = 0.01
NOISE_MAX = 10.0  # the largest noise level of noisy_params
# The supported range of each parameter (baud: 0 or protocol.BAUD_MIN..MAX):
# beyond them the emulator is no model of a Khepera II (a slip sd above 1 runs
# wheels backwards; a huge lag or noise overflows the pose).
RANGES = {
    "speed_unit_mm_s": (0.1, 100.0),
    "tick_mm": (1e-3, 10.0),
    "physics_dt_s": (1e-4, 0.1),
    "lag_s": (0.0, 10.0),
    "slip_sd": (0.0, 1.0),
    "encoder_noise_ticks": (0.0, 1000.0),
    "ir_noise_counts": (0.0, 1023.0),
    "ir_gain_spread": (0.0, 1.0),
    "ir_refresh_s": (0.0, 1.0),
}


@dataclasses.dataclass(frozen=True)
class EmulatorParams:
    """The robot's imperfections; every one at zero is the ideal simulator.

    Attributes:
        speed_unit_mm_s: true wheel speed of one ``D`` unit (8; KiKS: 8.2).
        tick_mm: true wheel travel per counter tick (0.08).
        lag_s: time constant of the onboard speed controller (0: immediate).
        slip_sd: relative sd of the ground speed around the wheel speed.
        encoder_noise_ticks: sd of counter noise per physics tick.
        ir_noise_counts: sd of the IR reading noise, counts.
        ir_ambient_counts: IR floor, counts (scalar or per sensor).
        ir_gain_spread: relative sd of the per-sensor IR gains (drawn once).
        ir_refresh_s: proximity refresh period (0: sampled at each ``N``).
        baud: serial line rate for the latency (0: no latency).
        physics_dt_s: physics tick.
        ambient_light: what ``O`` reads (the robot's dark-room level).
        seed: seed of every random draw.
        error_reply: the reply to a malformed command.
    """

    speed_unit_mm_s: float = 8.0
    tick_mm: float = 0.08
    lag_s: float = 0.0
    slip_sd: float = 0.0
    encoder_noise_ticks: float = 0.0
    ir_noise_counts: float = 0.0
    ir_ambient_counts: float | tuple[float, ...] = 0.0
    ir_gain_spread: float = 0.0
    ir_refresh_s: float = 0.0
    baud: float = 0.0
    physics_dt_s: float = PHYSICS_DT_S
    ambient_light: int = 450
    seed: int = 0
    error_reply: str = protocol.ERROR_REPLY

    def __post_init__(self):
        for name, (low, high) in RANGES.items():
            v = getattr(self, name)
            if not (math.isfinite(v) and low <= v <= high):
                raise ValueError(
                    f"EmulatorParams.{name} must be in [{low:g}, {high:g}], got {v!r}"
                )
        if self.baud != 0 and not (protocol.BAUD_MIN <= self.baud <= protocol.BAUD_MAX):
            raise ValueError(
                f"EmulatorParams.baud must be 0 (no latency) or in "
                f"[{protocol.BAUD_MIN}, {protocol.BAUD_MAX}], got {self.baud!r}"
            )
        amb = np.asarray(self.ir_ambient_counts, dtype=float)
        if not np.all(np.isfinite(amb)) or np.any(amb < 0) or np.any(amb > 1023):
            raise ValueError(
                "EmulatorParams.ir_ambient_counts must be in [0, 1023], "
                f"got {self.ir_ambient_counts!r}"
            )


# A realistic Khepera II at noise level 1 (our reading of protocol.md): 30 ms
# speed lag, 2 % slip, half a tick of encoder noise per 10 ms, IR noise of
# 10 counts (Enki: 20, Webots: 1 %) on a floor of 60 (pykhepera: 40-150),
# 10 % gain spread, 20 ms refresh, 38400 baud.
REALISTIC = dict(
    lag_s=0.03,
    slip_sd=0.02,
    encoder_noise_ticks=0.5,
    ir_noise_counts=10.0,
    ir_ambient_counts=60.0,
    ir_gain_spread=0.1,
    ir_refresh_s=0.02,
)


def noisy_params(level: float, seed: int = 0, baud: float | None = None, **overrides):
    """:data:`REALISTIC` scaled by ``level`` in ``[0, NOISE_MAX]`` (0: ideal).

    The refresh period and the baud rate are properties of the robot, not
    noise: they are on for any ``level > 0`` (38400 baud unless ``baud`` is
    given). A ``baud`` given is used at any level, 0 included.
    """
    if not (math.isfinite(level) and 0 <= level <= NOISE_MAX):
        raise ValueError(f"noise level must be in [0, {NOISE_MAX:g}], got {level!r}")
    values = {k: v * level for k, v in REALISTIC.items()}
    if level > 0:
        values["ir_refresh_s"] = REALISTIC["ir_refresh_s"]
        values["baud"] = 38400.0
    if baud is not None:
        values["baud"] = baud
    values.update(overrides)
    return EmulatorParams(seed=seed, **values)
