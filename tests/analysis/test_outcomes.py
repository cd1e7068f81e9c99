"""Outcome summaries of many runs (kdiff.analysis.outcomes): rates, classes, gaps."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from kdiff.analysis import outcomes as success
from kdiff.analysis import stats
from kdiff.world.scenario import make_scenario, stack


def test_classify_separates_success_collision_and_the_two_timeouts():
    metrics = {
        "reached": np.array([True, False, False, False]),
        "collided": np.array([False, True, False, False]),
        "final_distance_mm": np.array([1.0, 200.0, 10.0, 200.0]),
    }
    np.testing.assert_array_equal(success.classify(metrics), [-1, 0, 1, 2])


def test_min_obstacle_gap_is_the_distance_between_the_closest_squares():
    batch = stack(
        [
            # Faces 100 - 25 - 25 = 50 mm apart along x; the third is far away.
            make_scenario((0, 0), (600, 0), [(200, 0), (300, 0), (300, 400)]),
            # Diagonal: corner-to-corner gap sqrt(30^2 + 40^2) = 50 mm.
            make_scenario((0, 0), (600, 0), [(200, 0), (280, 90)]),
            make_scenario((0, 0), (600, 0), [(200, 0), (230, 10)]),  # overlap
            make_scenario((0, 0), (600, 0), [(200, 0)]),  # one square
        ]
    )
    np.testing.assert_allclose(
        success.min_obstacle_gap(batch), [50.0, 50.0, 0.0, np.inf]
    )


def test_agreement_of_a_sample_with_itself_always_holds():
    flags = np.array([True] * 90 + [False] * 10)
    metrics = {
        "reached": flags,
        "collided": ~flags & (np.arange(100) % 2 == 0),
        "final_distance_mm": np.where(flags, 1.0, 100.0),
        "mean_speed_mm_s": np.linspace(40.0, 60.0, 100),
        "time_to_target_s": np.where(flags, 5.0, np.inf),
        "path_length_mm": np.full(100, 300.0),
    }
    row = success.summarise(jax.random.key(0), metrics, np.full(20, 250.0))
    assert row["success"] == stats.wilson_interval(90, 100)
    assert row["excess"].estimate == pytest.approx(20.0)
    checks = success.agreement(row, row, metrics, metrics)
    assert len(checks) == 4 and all(iv.contains(0.0) for _, iv in checks)


def test_outcome_cells_fill_every_shared_column_and_leave_missing_stats_blank():
    reached = np.array([True] * 3 + [False] * 2)
    metrics = {
        "reached": reached,
        "collided": np.array([False] * 3 + [True, False]),
        "final_distance_mm": np.where(reached, 1.0, 100.0),
        "mean_speed_mm_s": np.array([40.0, 50.0, 60.0, 0.0, 0.0]),
        "time_to_target_s": np.where(reached, 5.0, np.inf),
        "path_length_mm": np.full(5, 300.0),
    }
    row = success.summarise(jax.random.key(0), metrics, np.full(5, 250.0))
    cells = success.outcome_cells(row)
    assert set(cells) == set(success.RATE_COLUMNS + success.EXCESS_COLUMNS)
    assert (cells["n"], cells["successes"], cells["collisions"]) == (5, 3, 1)
    assert cells["timeouts"] == 1 and cells["timeout_rate"] == "0.2"
    assert cells["mean_speed_mm_s"] == "50" and cells["excess_n"] == 3
    assert float(cells["mean_excess_pct"]) == pytest.approx(20.0)
    blank = success.outcome_cells(success.summarise(jax.random.key(0), metrics, None))
    assert blank["excess_n"] == 0 and blank["mean_excess_pct"] == ""
