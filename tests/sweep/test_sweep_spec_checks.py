"""Validation of a sweep specification before anything is traced."""

from __future__ import annotations

import pytest

from kdiff import sweep

FRONT = "sensors.ranges_mm[1]"
WIDTHS = "controller.avoid.widths"


@pytest.mark.parametrize(
    "axes, kwargs, match",
    [
        ([(FRONT, {"values": (-5.0, 50.0)})], {}, r"sensors.ranges_mm\[1\].*-5.0"),
        ([(WIDTHS, {"values": (0.0,), "mode": "scale"})], {}, "widths"),
        ([("online.eps", {"values": (-1.0,)})], {}, "online.eps.*-1"),
        ([("robot.dt_s", {"values": (float("nan"),)})], {}, "must be a finite number"),
        ([("ga.population_size", {"values": (2,)})], {"evaluator": "ga"}, "elites"),
        ([("robot.dt_s", {"values": (0.05,)})], {"method": "lhs"}, "samples"),
        ([("robot.dt_s", {"values": (0.05,)})], {"method": "sobol"}, "method"),
        ([("robot.dt_s", {"values": (0.05,), "name": "steps"})], {}, "clash"),
        (
            [("robot.dt_s", {"values": (0.05,)}), ("robot.dt_s", {"values": (0.1,)})],
            {},
            "unique",
        ),
    ],
)
def test_bad_specifications_raise_naming_the_field_before_tracing(
    tasks, cfg, axes, kwargs, match
):
    with pytest.raises(sweep.SweepError, match=match):
        axes = tuple(sweep.Axis(path, **kw) for path, kw in axes)
        sweep.SweepSpec(cfg, tasks(1), axes, **kwargs)


def test_axis_needs_values_or_a_range():
    with pytest.raises(sweep.SweepError, match="give values"):
        sweep.Axis("robot.dt_s")
    with pytest.raises(sweep.SweepError, match="empty range"):
        sweep.Axis("robot.dt_s", low=1.0, high=0.5)
    with pytest.raises(sweep.SweepError, match="needs num"):
        sweep.Axis("robot.dt_s", low=0.1, high=0.5).grid_values()


def test_ga_budget_fixes_the_generations_per_population_size():
    s = sweep.GASettings.from_flat(
        population_size=8, num_elites=2, budget_robot_steps=40 * 32
    )
    assert s.generations(40) == (32 - 8) // 6
    assert (
        sweep.GASettings.from_flat(
            population_size=4, budget_robot_steps=40 * 32
        ).generations(40)
        == 14
    )
    with pytest.raises(sweep.SweepError, match="less than one population"):
        sweep.GASettings.from_flat(
            population_size=64, budget_robot_steps=40 * 32
        ).generations(40)
