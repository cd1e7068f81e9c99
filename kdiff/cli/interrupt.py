"""Signals for the commands that move a robot: the motors stop on every one.

``drive`` and ``calibrate`` end the same way on SIGINT (Ctrl-C), SIGTERM (a
service manager, ``timeout``) and SIGHUP (a closed terminal)
(:class:`stop_signals`): the first signal raises :class:`Interrupted`, a
``KeyboardInterrupt``, where the program is, so the runner stops the motors
(``D,0,0``) as it does on Ctrl-C; every later signal is only recorded, so a
second Ctrl-C cannot cut the stop or the writing of the files short. After
its files the command prints one line on stderr and exits with ``128 + the
first signal's number`` (:attr:`Interrupted.exit_status`: 130 SIGINT, 143
SIGTERM, 129 SIGHUP), the shells' convention. Outside the block the old
handlers are back.

``simulate``, ``sweep`` and ``optimize`` keep Ctrl-C a KeyboardInterrupt but
never lose one (:func:`remembered_interrupts`): Python drops an exception
raised inside a garbage-collection callback, and JAX registers one.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupted(KeyboardInterrupt):
    """The first of :data:`SIGNALS` received inside :class:`stop_signals`."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class stop_signals:
    """Inside the block the first of :data:`SIGNALS` raises :class:`Interrupted`;
    after it (or after :meth:`hold`) signals are only recorded in ``received``."""

    def __init__(self):
        self.received: list[int] = []
        self._armed = True
        self._old = {}

    def _handle(self, signum, frame) -> None:
        self.received.append(signum)
        if self._armed:
            self._armed = False
            raise Interrupted(signum)

    def hold(self) -> None:
        """From now on a signal is recorded, not raised (the work is over)."""
        self._armed = False

    def __enter__(self) -> stop_signals:
        for sig in SIGNALS:
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


_CTRL_C = threading.Event()


@contextlib.contextmanager
def remembered_interrupts():
    """Ctrl-C raises KeyboardInterrupt as usual, and is remembered.

    Python drops an exception raised inside a garbage-collection callback
    (JAX registers one), so a Ctrl-C landing there would be lost and the
    command would run to its end and exit 0; :func:`check_interrupted`
    raises it again at the next safe point (a sweep's chunk, an optimiser's
    step, the command's end). Outside the main thread, or where SIGINT is
    ignored (a background job), nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.getsignal(signal.SIGINT)
    if old is signal.SIG_IGN or old is None:
        yield
        return

    def handler(signum, frame):
        _CTRL_C.set()
        raise KeyboardInterrupt

    def unraisable(info):  # the dropped Ctrl-C: no "Exception ignored" trace
        if not isinstance(info.exc_value, KeyboardInterrupt):
            old_hook(info)

    _CTRL_C.clear()
    old_hook, sys.unraisablehook = sys.unraisablehook, unraisable
    signal.signal(signal.SIGINT, handler)
    try:
        yield
        check_interrupted()
    finally:
        signal.signal(signal.SIGINT, old)
        sys.unraisablehook = old_hook
        _CTRL_C.clear()


def check_interrupted() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C came (:func:`remembered_interrupts`)."""
    if _CTRL_C.is_set():
        raise KeyboardInterrupt
