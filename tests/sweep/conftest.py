"""Shared pieces of the sweep tests: small tasks, a base config, one sweep.

Sweeps are tiny (a few rows of 30-60 steps) and use explicit scenarios, so
that no test pays for compiling the random scenario sampler. The base sweep
and its table are session fixtures, computed once for every file using them.
Device-count tests (fake CPU devices, several processes) are in
``test_sweep_sharding.py``, the experiments at ``--quick`` in
``test_sweep_experiments.py``.
"""

from __future__ import annotations

import pytest
from sweep_specs import TASKS

import kdiff
from kdiff import sweep
from kdiff.world.scenario import make_scenario, stack


def _tasks(n: int = 3):
    """A batch of ``n`` small tasks with one obstacle roughly in the way."""
    return stack([make_scenario(s, t, o) for s, t, o in TASKS[:n]])


@pytest.fixture(scope="session")
def tasks():
    """``tasks(n)``: a batch of the first ``n`` (<= 4) small tasks."""
    return _tasks


@pytest.fixture(scope="session")
def cfg():
    return kdiff.preset("paper", "long", max_steps=40)


@pytest.fixture(scope="session")
def spec(cfg):
    """Three front ranges x two width scales, on three tasks: 18 rows."""
    return sweep.SweepSpec(
        cfg,
        _tasks(3),
        (
            sweep.Axis("sensors.ranges_mm[1]", values=(50.0, 150.0, 300.0)),
            sweep.Axis("controller.avoid.widths", values=(0.5, 1.0), mode="scale"),
        ),
    )


@pytest.fixture(scope="session")
def result(spec):
    return sweep.run_sweep(spec, progress=False)
