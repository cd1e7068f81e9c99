"""Designs: grids, random and Latin-hypercube samples, static axes crossed."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from kdiff import sweep

FRONT = "sensors.ranges_mm[1]"
WIDTHS = "controller.avoid.widths"


def test_grid_is_the_cartesian_product_with_the_first_axis_slowest():
    pts = sweep.grid(
        [
            sweep.Axis("robot.dt_s", values=(1, 2)),
            sweep.Axis("online.eps", low=0, high=1, num=3),
        ]
    )
    np.testing.assert_array_equal(pts["robot.dt_s"], [1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(pts["online.eps"], [0, 0.5, 1, 0, 0.5, 1])


def test_log_axis_is_geometric():
    a = sweep.Axis("online.eps", low=1e-3, high=1e-1, num=3, log=True)
    np.testing.assert_allclose(a.grid_values(), [1e-3, 1e-2, 1e-1])


@pytest.mark.parametrize("num", [1, 7, 32])
def test_latin_hypercube_puts_one_point_in_every_stratum(key, num):
    axes = [
        sweep.Axis("robot.dt_s", low=0.0, high=1.0),
        sweep.Axis("online.eps", low=2.0, high=4.0),
    ]
    pts = sweep.latin_hypercube(key, axes, num)
    for name, lo, hi in (("robot.dt_s", 0.0, 1.0), ("online.eps", 2.0, 4.0)):
        strata = np.floor((pts[name] - lo) / (hi - lo) * num).astype(int)
        np.testing.assert_array_equal(np.sort(strata), np.arange(num))


def test_random_designs_are_deterministic_in_the_key(key):
    axes = [sweep.Axis("robot.dt_s", low=0.01, high=0.1, log=True)]
    a = sweep.random_design(key, axes, 16)["robot.dt_s"]
    np.testing.assert_array_equal(a, sweep.random_design(key, axes, 16)["robot.dt_s"])
    assert np.all((a >= 0.01) & (a <= 0.1))
    assert not np.array_equal(
        a, sweep.random_design(jax.random.key(1), axes, 16)["robot.dt_s"]
    )


def test_static_axes_are_crossed_as_a_grid_with_a_sampled_design(tasks, cfg):
    s = sweep.SweepSpec(
        cfg,
        tasks(1),
        (
            sweep.Axis("sim.max_steps", values=(20, 30)),
            sweep.Axis("robot.dt_s", low=0.02, high=0.1),
        ),
        method="lhs",
        samples=4,
    )
    pts = sweep.design(s)
    np.testing.assert_array_equal(pts["sim.max_steps"], [20] * 4 + [30] * 4)
    np.testing.assert_array_equal(pts["robot.dt_s"][:4], pts["robot.dt_s"][4:])
