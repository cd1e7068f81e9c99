"""Methods side by side at equal budgets (kdiff.studies.compare) and Table 2 at toy
size.
"""

from __future__ import annotations

import csv

import jax
import numpy as np
import pytest

import kdiff
from experiments import table2
from kdiff.analysis import lower_bound as shortest_path
from kdiff.optim.genetic import default_ga_params
from kdiff.studies import compare


def test_budgets_take_their_ga_settings_from_the_one_default():
    budgets = compare.Budgets()
    assert budgets.ga_params == default_ga_params(population_size=32)
    assert compare.METHODS == (
        "unoptimised",
        "online_gradient",
        "full_horizon_gradient",
        "ga",
    )


@pytest.mark.slow
def test_compare_methods_at_toy_budgets():
    cfg = kdiff.preset("paper", max_steps=140)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    budgets = compare.Budgets(
        online_eps=(0.0, 0.01),
        online_episodes=1,
        full_horizon_iterations=2,
        ga_generations=1,
        ga_params=default_ga_params(population_size=4),
        ga_seeds=2,
        evosax=False,
    )
    res = compare.compare_methods(
        jax.random.key(0), cfg, sc, budgets, progress=lambda *_: None
    )
    plain = kdiff.sim.metrics_only(cfg, sc)
    np.testing.assert_allclose(
        res["unoptimised"].distance_mm, plain.path_length_mm, rtol=1e-6
    )
    # eps = 0 is in the grid, so the online rule is never worse than no rule.
    assert res["online_gradient"].distance_mm <= res["unoptimised"].distance_mm + 1e-3
    assert res["online_gradient"].robot_steps == 2 * cfg.sim.max_steps
    assert len(res["ga"]) == 2
    assert res["ga_history"]["best_cost"].shape == (2, 1)
    assert set(compare.METHODS) <= set(res)
    for r in [res["unoptimised"], res["full_horizon_gradient"], *res["ga"]]:
        assert r.reached and not r.collided
        assert r.cost <= res["unoptimised"].cost + 1e-3


@pytest.mark.slow
def test_table2_runs_end_to_end_at_toy_size(tmp_path):
    table2.main(["--quick", "--presets", "paper", "--out", str(tmp_path)])
    with open(tmp_path / "table2.csv") as fh:
        rows = list(csv.DictReader(fh))
    required = {
        "preset",
        "target_x_mm",
        "target_y_mm",
        "obstacle_x_mm",
        "obstacle_y_mm",
        "method",
        "distance_mm",
        "reached",
        "collided",
        "lower_bound_mm",
        "excess_pct",
        "robot_steps_spent",
        "paper_mm",
    }
    assert required <= set(rows[0])
    methods = {r["method"] for r in rows}
    assert {
        "unoptimised",
        "online_gradient",
        "full_horizon_gradient",
        "ga",
        "batched_gradient",
        "memetic_gradient",
        "gradient_ga",
        "warm_gradient_ga",
    } <= methods
    spent = {r["method"]: r["robot_steps_spent"] for r in rows}
    assert (
        spent["ga"]
        == spent["batched_gradient"]
        == spent["memetic_gradient"]
        == spent["gradient_ga"]
        == spent["warm_gradient_ga"]
    )
    ga_row = next(r for r in rows if r["method"] == "ga")
    assert int(ga_row["seeds"]) == 5
    with open(tmp_path / "table2_protocol.csv") as fh:
        protocol = list(csv.DictReader(fh))
    assert {"200", spent["ga"], "wall=GA"} == {r["budget"] for r in protocol}
    assert {
        "batched_gradient",
        "memetic_gradient",
        "gradient_ga",
        "gradient_ga_random",
        "warm_gradient_ga",
    } == {r["method"] for r in protocol}
    assert spent["gradient_ga_random"] == spent["ga"]
    assert (tmp_path / "table2_tuning.csv").stat().st_size > 50
    with open(tmp_path / "table2_long.csv") as fh:
        long = list(csv.DictReader(fh))
    # One record per row, of the best gradient method at Table 2's budget.
    assert len(long) == 1 and long[0]["method"] in table2.GRADIENTS
    # 4 generations of the toy GA (6, 2 elites): (6 + 4 * 4) rollouts of 40.
    assert {r["budget"] for r in long} == {str((6 + 4 * 4) * 40)}
    for r in long:
        assert int(r["gradient_robot_steps"]) <= int(r["budget"])
        assert float(r["best_found_excess_pct"]) <= min(
            float(r["ga_excess_pct"]), float(r["gradient_excess_pct"])
        )
    assert "### The long budget" in (tmp_path / "table2.md").read_text()
    saved = np.load(tmp_path / "table2_conclusions.npz")
    assert "paper/row1/full_horizon_gradient/avoid" in saved.files
    for name in ["table2.md", "table2_provenance.json"]:
        assert (tmp_path / name).stat().st_size > 100
    for name in ["table2_fig12.png", "table2_convergence.png"]:
        size = (tmp_path / name).stat().st_size
        assert 1000 < size < 1_000_000


def test_table2_lower_bound_is_the_visibility_graph_length_minus_the_tolerance():
    lb = table2.lower_bound_mm((100.0, 200.0), (100.0, 100.0), 0.0, 2.0)
    np.testing.assert_allclose(lb, np.hypot(100.0, 200.0) - 2.0, rtol=1e-9)
    direct = shortest_path.shortest_path_length(
        (0.0, 0.0), (300.0, 400.0), np.array([[100.0, 100.0]]), np.array([50.0]), 0.0
    )
    assert direct > 500.0


def test_table2_writes_rows_and_removes_an_earlier_runs_file_when_it_has_none(
    tmp_path,
):
    path = tmp_path / "table2_long.csv"
    table2._write_rows(str(path), [{"row": 1, "difference": (0.5, -1.0, 2.0)}])
    lines = path.read_text().splitlines()
    assert lines == ["row,difference", "1,0.5000 -1.0000 2.0000"]
    table2._write_rows(str(path), [])  # e.g. --long-generations 0
    assert not path.exists()


def test_the_long_budget_section_without_paper_rows_states_no_paper_verdict():
    from experiments.report import table2 as report

    row = {
        "preset": "khepera",
        "row": 1,
        "method": "warm_gradient_ga",
        "budget": 2000,
        "ga_median": 10.0,
        "gradient_median": 9.0,
        "difference": (-1.0, -2.0, -0.5),
        "ga_excess_pct": 2.0,
        "gradient_excess_pct": 1.0,
        "best_found_excess_pct": 0.5,
    }
    text = "\n".join(report.long_budget([row], 1000))
    assert "(2.0x the budget above)" in text
    assert "**1 of 1** rows (1 with the whole paired interval below zero" in text
    assert "`paper`" not in text and "nan" not in text
    row["difference"] = (np.nan, np.nan, np.nan)  # no two seeds both finite
    assert "| n/a |" in "\n".join(report.long_budget([row], 1000))
