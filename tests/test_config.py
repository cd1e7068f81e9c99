"""Tests of preset() and config.check(): numbers of every width, float32 ranges."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import config as config_mod
from kdiff import validate


@pytest.mark.parametrize(
    "dt_s",
    [0.05, np.float64(0.05), np.float32(0.05), np.float16(0.05), jnp.float32(0.05)],
)
def test_preset_accepts_a_period_of_any_float_width(dt_s):
    cfg = kdiff.preset(dt_s=dt_s)
    assert type(cfg.robot.dt_s) is float
    assert cfg.robot.dt_s == pytest.approx(0.05, rel=1e-3)


@pytest.mark.parametrize("max_steps", [7, np.int8(7), np.uint16(7), jnp.int32(7)])
def test_preset_accepts_a_step_budget_of_any_integer_width(max_steps):
    cfg = kdiff.preset(max_steps=max_steps)
    assert type(cfg.sim.max_steps) is int and cfg.sim.max_steps == 7


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"max_steps": True}, r"^max_steps must be an integer, not a bool: True"),
        ({"max_steps": 5.0}, r"^max_steps must be an integer, got 5\.0"),
        (
            {"max_steps": 10**11},
            r"^max_steps must be an int <= 100000, got 100000000000",
        ),
        ({"dt_s": "0.05"}, r"^dt_s must be a number, got '0\.05'"),
        ({"dt_s": True}, r"^dt_s must be a number, not a bool"),
        ({"dt_s": 1e39}, r"^dt_s must be in \[0\.01, 1\] s, got 1e\+39"),
        ({"dt_s": 1e-3}, r"^dt_s must be in \[0\.01, 1\] s, got 0\.001"),
        ({"goal_tolerance_mm": np.bool_(True)}, r"^goal_tolerance_mm .* bool"),
        ({"goal_tolerance_mm": 0.0}, r"^goal_tolerance_mm must be in \(0, 131072\]"),
    ],
)
def test_preset_rejects_bools_strings_and_out_of_range_values_by_name(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        kdiff.preset(**kwargs)


@pytest.mark.parametrize("max_steps", [True, 0, 100_001, 2.0])
def test_sim_params_check_the_step_budget_on_every_rebuild(max_steps):
    with pytest.raises(ValueError, match=r"^SimParams\.max_steps"):
        config_mod.SimParams(max_steps=max_steps)


def _replace_robot(cfg, **fields):
    return dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, **fields))


@pytest.mark.parametrize(
    "fields, pattern",
    [
        ({"wheel_base_mm": 1e39}, r"robot\.wheel_base_mm must be finite"),
        ({"max_wheel_speed_mm_s": 1e39}, r"robot\.max_wheel_speed_mm_s"),
        ({"dt_s": 5.0}, r"robot\.dt_s must be in \[0\.01, 1\] s, got 5\.0"),
        ({"dt_s": np.array([0.05, 1e-4])}, r"robot\.dt_s must be in"),
    ],
)
def test_validate_rejects_what_float32_cannot_hold_or_resolve(fields, pattern):
    with pytest.raises(ValueError, match=pattern):
        config_mod.check(_replace_robot(kdiff.preset(), **fields))


@pytest.mark.parametrize("dt_s", validate.DT_RANGE_S)
def test_the_ends_of_the_period_range_give_finite_metrics(dt_s):
    cfg = kdiff.preset(dt_s=dt_s, max_steps=4)
    sc = kdiff.make_scenario((0, 0), (300, 400), [(100, 100)])
    _, m = jax.jit(kdiff.rollout)(cfg, sc)
    for name in ("path_length_mm", "time_s", "mean_speed_mm_s", "final_distance_mm"):
        assert np.isfinite(float(getattr(m, name))), name
    assert float(m.path_length_mm) > 0.0


@pytest.mark.parametrize("dt_s", [np.float32(0.01), jnp.float32(0.01), np.float32(1)])
def test_preset_accepts_the_float32_value_of_a_period_bound(dt_s):
    cfg = kdiff.preset(dt_s=dt_s)
    assert float(cfg.robot.dt_s) in (0.01, 1.0)
    robot = dataclasses.replace(cfg.robot, dt_s=jnp.asarray([0.01, 0.05], jnp.float32))
    config_mod.check(dataclasses.replace(cfg, robot=robot))  # a sweep's leaf
    robot = dataclasses.replace(cfg.robot, dt_s=jnp.asarray([0.0099, 0.05]))
    with pytest.raises(ValueError, match="robot.dt_s must be in"):
        config_mod.check(dataclasses.replace(cfg, robot=robot))
