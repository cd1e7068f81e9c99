"""Clocks for the emulator and the runner: real (scaled) time and lockstep time.

:class:`RealClock` is wall time (monotonic, from its creation) times
``time_scale`` (faster than real time above 1; sleeps are scaled alike).
:class:`ManualClock` is virtual time in lockstep: the runner sets it when it
waits for the next period (``sleep_until``) and the emulator's link advances
it by the transmission times (``sleep``), so a run over it is deterministic
and as fast as the machine allows. Both have ``now()``, ``sleep(dt_s)`` and
``sleep_until(t_s)``, in seconds. ``time_scale`` is in :data:`TIME_SCALE_RANGE`:
the emulator's physics ticks every 10 ms of its clock, so far beyond 100 times
real time it could not keep up, and far below it sleeps for ever.
"""

from __future__ import annotations

import math
import threading
import time

TIME_SCALE_RANGE = (0.01, 100.0)


class ManualClock:
    """Virtual time in lockstep (module docstring); thread-safe."""

    def __init__(self, t0: float = 0.0):
        self._t = float(t0)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep(self, dt_s: float) -> None:
        with self._lock:
            self._t += max(dt_s, 0.0)

    def sleep_until(self, t_s: float) -> None:
        with self._lock:
            self._t = max(self._t, t_s)


class RealClock:
    """Wall time (monotonic) times ``time_scale``; sleeps are scaled alike."""

    def __init__(self, time_scale: float = 1.0):
        low, high = TIME_SCALE_RANGE
        if not (math.isfinite(time_scale) and low <= time_scale <= high):
            raise ValueError(
                f"time_scale must be in [{low:g}, {high:g}], got {time_scale!r}"
            )
        self.time_scale = time_scale
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.time_scale

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s / self.time_scale)

    def sleep_until(self, t_s: float) -> None:
        self.sleep(t_s - self.now())
