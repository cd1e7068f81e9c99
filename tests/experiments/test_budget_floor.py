"""experiments/budget_floor.py end to end at toy size, and its report."""

from __future__ import annotations

import argparse
import csv
import json
import os

import pytest

from experiments import budget_floor


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("budget_floor")
    lines = budget_floor.main(["--out", str(out), "--quick"])
    return out, lines


def test_quick_run_writes_every_file_and_nothing_half_written(quick_run):
    out, lines = quick_run
    for name in ("budget_floor.csv", "budget_floor.md", "budget_floor_provenance.json"):
        assert (out / name).stat().st_size > 0, name
    prov = json.loads((out / "budget_floor_provenance.json").read_text())
    assert prov["settings"]["quick"] is True and "git" in prov
    assert not [p for p in os.listdir(out) if p.startswith(".tmp")]
    with open(out / "budget_floor.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == budget_floor.COLUMNS
    assert len(rows) == len(lines) == 2  # two seeds, the toy run ends before 371,280
    for r in rows:
        lb, best = float(r["lower_bound_mm"]), float(r["best_cost_mm"])
        assert 0 < lb <= best
        assert float(r["excess_pct"]) == pytest.approx(100 * (best / lb - 1), rel=1e-4)


def test_the_report_reads_each_budget_and_counts_the_rows_at_the_target():
    lines = [
        {
            "row": 2,
            "seed": s,
            "budget": b,
            "robot_steps": n,
            "best_cost_mm": c,
            "lower_bound_mm": 100.0,
            "excess_pct": c - 100.0,
        }
        for s, off in ((0, 0.0), (1, 0.2))
        for b, n, c in ((371_280, 371_280, 101.0 + off), ("end", 4e7, 100.3 + off))
    ]
    args = argparse.Namespace(
        population=256, generations=600, seeds=2, max_steps=260, seed=0
    )
    prov = {"git": {"revision": "x", "dirty": False}, "jax": "0", "backend": "cpu"}
    md = budget_floor.report(lines, prov, args)
    assert "| excess % at 371,280 | excess % at the end |" in md
    assert "| 1.100 [1.000] | 0.400 [0.300] |" in md
    assert "at or below 0.5 %: **1 of 1**" in md
