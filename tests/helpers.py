"""Helpers shared by test files: the toy problem, a crash right after a
checkpoint, a free loopback port.

Test files import it as ``helpers`` (``tests/`` is on ``sys.path``: pytest
puts the directory of ``tests/conftest.py`` there before collecting). The
float64 contexts are fixtures, in ``tests/conftest.py``.

The toy problem is one configuration and one scenario for the optimiser
tests: files that build their compiled functions on it at the same sizes
compile the same programs, so after the first file the others read them
back from the run's persistent compilation cache (tests/conftest.py).
"""

from __future__ import annotations

import contextlib
import functools
import socket

import pytest

import kdiff
from kdiff.io import checkpoint

TOY_MAX_STEPS = 40  # long enough to reach the obstacle and turn away from it


@functools.cache
def toy_problem():
    """The paper preset over ``TOY_MAX_STEPS`` steps, from the origin to
    (60, 90) mm around an obstacle at (30, 40) mm: ``(config, scenario)``."""
    cfg = kdiff.preset("paper", max_steps=TOY_MAX_STEPS)
    sc = kdiff.make_scenario((0.0, 0.0), (60.0, 90.0), [(30.0, 40.0)])
    return cfg, sc


@contextlib.contextmanager
def crash_after_saves(monkeypatch, saves: int = 1):
    """Inside the block, the ``saves``-th ``checkpoint.save`` writes its file
    and then raises ``KeyboardInterrupt``: the run dies right after a
    checkpoint. The block must die so; afterwards ``save`` is the real one,
    for the resumed run."""
    original = checkpoint.save
    done = []

    def save_then_crash(*args, **kwargs):
        original(*args, **kwargs)
        done.append(None)
        if len(done) == saves:
            raise KeyboardInterrupt(f"simulated crash after checkpoint {saves}")

    monkeypatch.setattr(checkpoint, "save", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        yield
    monkeypatch.setattr(checkpoint, "save", original)


def free_port() -> int:
    """A loopback TCP port nobody listened on a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
