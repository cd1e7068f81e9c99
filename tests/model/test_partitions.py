"""Finer partitions: rule counts, the 3-set defaults, the fitted start."""

from __future__ import annotations

import numpy as np
import pytest

import kdiff
from kdiff.model import controllers, partitions


def test_three_sets_are_the_papers_defaults_exactly():
    c, w = partitions.avoid_sets([50.0, 300.0, 50.0], 3)
    paper = controllers.default_avoid_params((50.0, 300.0, 50.0))
    np.testing.assert_array_equal(np.float32(c), paper.centers)
    np.testing.assert_array_equal(np.float32(w), paper.widths)
    c, w = partitions.goal_sets(3)
    goal = controllers.default_goal_params()
    np.testing.assert_array_equal(np.float32(c), goal.centers)
    np.testing.assert_array_equal(np.float32(w), goal.widths)


def test_fitting_the_three_set_partition_recovers_its_conclusions():
    paper = kdiff.preset("paper").controller
    fitted = partitions.finer_controller(paper, [50.0, 50.0, 50.0], 3)
    np.testing.assert_allclose(
        fitted.avoid.conclusions, paper.avoid.conclusions, atol=1e-3
    )
    np.testing.assert_allclose(
        fitted.goal.conclusions, paper.goal.conclusions, atol=1e-3
    )


@pytest.mark.parametrize("n, rules", [(3, 27), (5, 125), (7, 343)])
def test_the_avoidance_rules_grow_as_the_cube_of_the_sets(n, rules):
    c, w = partitions.avoid_sets([50.0, 50.0, 50.0], n)
    assert c.shape == w.shape == (3, n)
    assert partitions.firing(c, w, np.zeros((1, 3))).shape == (1, rules)
    assert np.all(np.diff(c, axis=1) > 0)


@pytest.mark.parametrize("n, bound", [(5, 6.0), (7, 4.0)])
def test_a_finer_controller_starts_close_to_the_papers_surface(n, bound):
    paper = kdiff.preset("paper", "long")
    fine = partitions.finer_controller(paper.controller, [50.0, 300.0, 50.0], n)
    err = partitions.start_error(fine, paper.controller, [50.0, 300.0, 50.0])
    assert err["avoid"]["max_mm_s"] < bound
    assert err["avoid"]["rms_mm_s"] < bound / 3
    assert err["goal"]["max_mm_s"] < 12.0 and err["goal"]["rms_mm_s"] < 4.0
    assert fine.avoid.conclusions.shape == (n**3, 2)
    assert fine.goal.conclusions.shape == (n**2, 2)


def test_the_preset_offers_five_and_seven_sets_and_refuses_others():
    cfg = kdiff.preset("paper", sets_per_input=5)
    assert cfg.controller.avoid.centers.shape == (3, 5)
    assert cfg.controller.goal.conclusions.shape == (25, 2)
    with pytest.raises(ValueError, match="sets_per_input"):
        kdiff.preset("paper", sets_per_input=4)


def test_the_surface_error_of_a_controller_against_itself_is_zero():
    paper = kdiff.preset("paper").controller
    grid = partitions.input_grid([[0.0, 50.0]] * 3, 5)
    assert grid.shape == (125, 3)
    err = partitions.surface_error(paper.avoid, paper.avoid, grid)
    assert err == {"rms_mm_s": 0.0, "max_mm_s": 0.0}
