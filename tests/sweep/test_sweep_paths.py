"""Field paths: parsing, resolving, setting fields, the derived-field hooks."""

from __future__ import annotations

import numpy as np
import pytest

from kdiff import sweep
from kdiff.model import controllers, sensors

FRONT = "sensors.ranges_mm[1]"
WIDTHS = "controller.avoid.widths"


def test_parse_path_reads_dotted_names_and_indices():
    p = sweep.parse_path("controller.avoid.conclusions[3, 0]")
    assert (p.root, p.attrs, p.index) == (
        "config",
        ("controller", "avoid", "conclusions"),
        (3, 0),
    )
    assert sweep.parse_path("config.robot.dt_s").attrs == ("robot", "dt_s")
    assert sweep.parse_path("online.eps").root == "online"
    assert sweep.parse_path("scenario.target[0]").index == (0,)


@pytest.mark.parametrize(
    "text", ["", "robot.", "robot..dt_s", "a[1", "a[x]", "3abc", "online"]
)
def test_parse_path_rejects_malformed_paths(text):
    with pytest.raises(sweep.SweepError):
        sweep.parse_path(text)


def test_resolve_names_the_unknown_field_and_lists_the_known_ones(spec):
    with pytest.raises(sweep.SweepError, match="robot has no field 'speed'.*dt_s"):
        sweep.resolve(spec.base_target(), "robot.speed")


def test_resolve_tells_static_from_traced_fields(spec):
    base = spec.base_target()
    assert sweep.resolve(base, "sim.max_steps").static
    assert sweep.resolve(base, "ga.population_size").static
    assert not sweep.resolve(base, "robot.dt_s").static
    assert not sweep.resolve(base, "online.eps").static
    assert sweep.resolve(base, WIDTHS).shape == (3, 3)


@pytest.mark.parametrize(
    "path, match",
    [
        ("robot.integrator", "not numeric"),
        ("controller.gate", "not numeric"),
        ("controller.avoid", "group"),
        ("sensors.ranges_mm[3]", "out of range"),
        ("sensors.ranges_mm[0,0]", "index"),
        ("sim.max_steps[0]", "takes no index"),
    ],
)
def test_resolve_rejects_fields_that_cannot_be_swept(spec, path, match):
    with pytest.raises(sweep.SweepError, match=match):
        sweep.resolve(spec.base_target(), path)


def test_set_field_sets_an_element_and_scales_an_array(spec):
    base = spec.base_target()
    t = sweep.set_field(base, FRONT, 120.0)
    np.testing.assert_allclose(t.config.sensors.ranges_mm, [50.0, 120.0, 50.0])
    t = sweep.set_field(base, WIDTHS, 2.0, "scale")
    np.testing.assert_allclose(
        t.config.controller.avoid.widths, 2.0 * base.config.controller.avoid.widths
    )
    assert sweep.set_field(base, "sim.max_steps", 25.0).config.sim.max_steps == 25
    with pytest.raises(sweep.SweepError, match="integer"):
        sweep.set_field(base, "sim.max_steps", 2.5)


def test_avoid_universe_hook_gives_the_default_sets_of_the_new_ranges(spec, cfg):
    base = spec.base_target()
    t = sweep.keep_avoid_universe(sweep.set_field(base, FRONT, 180.0), base)
    new_ranges = np.asarray(sensors.input_ranges(t.config.sensors))
    default = controllers.default_avoid_params(tuple(new_ranges))
    np.testing.assert_allclose(t.config.controller.avoid.centers, default.centers)
    np.testing.assert_allclose(t.config.controller.avoid.widths, default.widths)


def test_avoid_universe_hook_rescales_only_the_changed_input(spec):
    base = spec.base_target()
    t = sweep.keep_avoid_universe(sweep.set_field(base, FRONT, 150.0), base)
    old, new = base.config.controller.avoid, t.config.controller.avoid
    np.testing.assert_allclose(new.centers[1], np.asarray(old.centers[1]) * 0.5)
    np.testing.assert_allclose(new.widths[1], np.asarray(old.widths[1]) * 0.5)
    np.testing.assert_array_equal(new.centers[::2], old.centers[::2])
