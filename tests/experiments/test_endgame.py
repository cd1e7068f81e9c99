"""experiments/endgame.py end to end at toy size, its inputs and its report."""

from __future__ import annotations

import argparse
import csv
import json
import os

import jax
import numpy as np
import pytest

import kdiff
from experiments import _common, endgame
from kdiff.model.controllers import Conclusions
from kdiff.optim.genetic import default_ga_params


def _starts_file(path, rows=(1,), seeds=2, method="warm_gradient_ga"):
    """An npz laid out as table2_conclusions.npz: the defaults, jittered."""
    base = Conclusions.of(kdiff.preset("paper").controller)
    rng = np.random.default_rng(0)
    arrays = {}
    for row in rows:
        for seed in range(seeds):
            for part in ("avoid", "goal"):
                a = np.asarray(getattr(base, part))
                arrays[f"paper/row{row}/{method}/seed{seed}/{part}"] = a + rng.normal(
                    0.0, 2.0, a.shape
                )
    np.savez(path, **arrays)
    return path


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("endgame")
    npz = _starts_file(out / "starts.npz")
    lines = endgame.main(["--out", str(out), "--quick", "--conclusions", str(npz)])
    return out, lines


@pytest.mark.slow
def test_quick_run_writes_every_file_and_nothing_half_written(quick_run):
    out, lines = quick_run
    for name in ("endgame.csv", "endgame.md", "endgame_provenance.json"):
        assert (out / name).stat().st_size > 0, name
    prov = json.loads((out / "endgame_provenance.json").read_text())
    assert prov["settings"]["quick"] is True and "git" in prov
    assert prov["starts"]["file"].endswith("starts.npz")
    assert prov["starts"]["run"] is None  # no Table 2 provenance beside it
    assert not [p for p in os.listdir(out) if p.startswith(".tmp")]
    with open(out / "endgame.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == endgame.COLUMNS
    names = ["ga"] + [m.name for m in endgame.METHODS]
    assert len(rows) == len(lines) == 2 * len(names)  # two seeds, one row
    assert {r["method"] for r in rows} == set(names)


@pytest.mark.slow
def test_every_method_spends_at_most_the_budget_and_the_ga_exactly_it(quick_run):
    _, lines = quick_run
    cfg = kdiff.preset("paper", max_steps=40)
    budget = endgame.budget_of(cfg, default_ga_params(), 1)
    assert budget == (64 + 62) * 40
    for r in lines:
        assert 0 < r["robot_steps"] <= budget, r
        if r["method"] == "ga":
            assert r["robot_steps"] == budget


@pytest.mark.slow
def test_each_method_keeps_the_start_so_it_never_ends_above_it(quick_run):
    _, lines = quick_run
    for r in lines:
        # The start is re-evaluated by each method (the GA's row 0, Adam's
        # iterate at step 0), by another kernel: equal up to rounding.
        assert r["best_cost_mm"] <= r["start_cost_mm"] + 1e-3, r
        lb, best = r["lower_bound_mm"], r["best_cost_mm"]
        assert r["excess_pct"] == pytest.approx(100 * (best / lb - 1))


def test_a_missing_file_or_key_is_a_usage_error_naming_it(tmp_path):
    rows = _common.table2_rows("--rows", "1")
    with pytest.raises(_common.UsageError, match="does not exist"):
        endgame.load_starts(str(tmp_path / "none.npz"), "warm_gradient_ga", rows, 2)
    npz = str(_starts_file(tmp_path / "s.npz", seeds=2))
    with pytest.raises(_common.UsageError, match="seed2/avoid"):
        endgame.load_starts(npz, "warm_gradient_ga", rows, 3)
    with pytest.raises(_common.UsageError, match="paper/row1/ga/seed0/avoid"):
        endgame.load_starts(npz, "ga", rows, 2)
    starts = endgame.load_starts(npz, "warm_gradient_ga", rows, 2)
    assert set(starts) == {(1, 0), (1, 1)}
    assert starts[1, 1].avoid.shape == (27, 2) and starts[1, 1].goal.shape == (9, 2)


def test_starts_from_a_table2_run_of_another_horizon_are_refused(tmp_path):
    assert endgame.starts_run(str(tmp_path / "x.npz"), 260) is None  # none beside
    (tmp_path / "table2_provenance.json").write_text(
        json.dumps({"max_steps": 260, "git": {"revision": "abc"}, "quick": False})
    )
    run = endgame.starts_run(str(tmp_path / "x.npz"), 260)
    assert run["git"] == {"revision": "abc"} and run["quick"] is False
    with pytest.raises(_common.UsageError, match="--max-steps 40: .* 260-step"):
        endgame.starts_run(str(tmp_path / "x.npz"), 40)
    npz = _starts_file(tmp_path / "table2_conclusions.npz")
    with pytest.raises(_common.UsageError, match="260-step rollouts"):
        endgame.main(
            ["--quick", "--out", str(tmp_path / "out"), "--conclusions", str(npz)]
        )
    assert not (tmp_path / "out").exists()


def test_the_report_counts_leads_over_the_ga_and_rows_at_the_target():
    def line(method, seed, end):
        return {
            "row": 1,
            "method": method,
            "seed": seed,
            "robot_steps": 1000,
            "start_cost_mm": 101.0,
            "best_cost_mm": end,
            "lower_bound_mm": 100.0,
            "start_excess_pct": 1.0,
            "excess_pct": end - 100.0,
        }

    lines = [line("ga", s, 100.8) for s in range(3)]
    lines += [line("adam_smoothed_s2", s, 100.4 + 0.01 * s) for s in range(3)]
    lines += [line("adam_exact", s, 100.9) for s in range(3)]
    args = argparse.Namespace(
        method="warm_gradient_ga", max_steps=260, generations=6, seeds=3, seed=0
    )
    prov = {"git": {"revision": "x", "dirty": False}, "jax": "0", "backend": "cpu"}
    md = endgame.report(lines, prov, args, jax.random.key(0))
    assert "| 1 | ga | 1.000 | 0.800 [0.800, 0.800] | +0.200 | - | 1,000 |" in md
    assert "| 1 | adam_smoothed_s2 | 1.000 | 0.410 [0.400, 0.420] | +0.590 |" in md
    assert (
        "adam_smoothed_s2: the whole paired interval below the GA's on **1 of 1**" in md
    )
    assert "adam_exact: the whole paired interval below the GA's on **0 of 1**" in md
    assert "Lowest median end excess: row 1: adam_smoothed_s2." in md
    assert (
        "at or below 0.5 % after the extra robot-steps: row 1 (adam_smoothed_s2)" in md
    )


def test_a_corrupt_or_overflowing_starts_file_is_a_usage_error_naming_it(tmp_path):
    rows = _common.table2_rows("--rows", "1")
    npz = _starts_file(tmp_path / "s.npz", seeds=1)
    raw = npz.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(_common.UsageError, match="cut.npz' is a corrupt or truncated"):
        endgame.load_starts(str(tmp_path / "cut.npz"), "warm_gradient_ga", rows, 1)
    with np.load(npz) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["paper/row1/warm_gradient_ga/seed0/goal"] = np.full((9, 2), 1e39)
    np.savez(tmp_path / "big.npz", **arrays)
    with pytest.raises(_common.UsageError, match="overflows float32"):
        endgame.load_starts(str(tmp_path / "big.npz"), "warm_gradient_ga", rows, 1)
