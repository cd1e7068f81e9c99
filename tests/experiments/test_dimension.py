"""experiments/dimension.py end to end at toy size, its checks and its report."""

from __future__ import annotations

import csv
import json
import os

import pytest

import kdiff
from experiments import _common, dimension
from experiments.report import dimension as report
from kdiff.io import controller as controller_files


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dimension")
    table = dimension.main(["--out", str(out), "--quick"])
    return out, table


@pytest.mark.slow
def test_quick_run_writes_every_file_and_nothing_half_written(quick_run):
    out, table = quick_run
    for name in ("dimension.csv", "dimension.md", "dimension.png"):
        assert (out / name).stat().st_size > 0, name
    prov = json.loads((out / "dimension_provenance.json").read_text())
    assert prov["quick"] is True and "git" in prov
    assert not [p for p in os.listdir(out) if p.startswith(".tmp")]
    with open(out / "dimension.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == dimension.COLUMNS and len(rows) == len(table)
    problems = {(r["problem"], r["method"]) for r in rows}
    assert ("table2_row2", "full_horizon") in problems
    assert ("table2_row2", "cma_es") in problems
    assert ("distribution", "smoothed_first_order") in problems
    assert {r["parameters"] for r in rows} == {"102"}
    text = (out / "dimension.md").read_text()
    assert "cost ratio, equal equivalents" in text and "**Targets.**" in text


@pytest.mark.slow
def test_the_saved_controllers_load_as_simulate_reads_them(quick_run):
    out, _ = quick_run
    for name in ("table2_controllers/paper_row2.npz", "trained_controller_paper.npz"):
        path = out / name
        assert path.stat().st_size < 20_000
        f = controller_files.read_controller(str(path))
        assert f.avoid_sets is not None and f.metadata["quick"] is True
        preset = "paper" if "paper" in name else "khepera"
        cfg = controller_files.load_controller(str(path), kdiff.preset(preset))
        assert cfg.controller.avoid.conclusions.shape == (27, 2)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--rows", "9"], "--rows: Table 2 has rows 1-5"),
        (["--dimensions", "sets9"], "--dimensions: expected some of"),
        (["--num-samples", "3"], "--num-samples must be even"),
        (["--seeds", "0"], "--seeds must be an int >= 1, got 0"),
    ],
)
def test_bad_input_is_refused_before_anything_is_written(tmp_path, argv, message):
    with pytest.raises(_common.UsageError, match=message):
        dimension.main(["--out", str(tmp_path / "out"), *argv])
    assert not (tmp_path / "out").exists()


def _rows(ratios):
    return [
        {"problem": "p", "preset": "x", "dimension": d, "parameters": n,
         "budget": b, "wall": b}
        for d, n, b in ratios
    ]  # fmt: skip


def test_the_crossover_is_where_the_gradient_wins_from_then_on():
    rs = _rows([("a", 72, 1.2), ("b", 102, 0.9), ("c", 350, 1.1), ("d", 854, 0.8)])
    assert report.crossover(rs) == "from 854 parameters on"
    rs = _rows([("a", 72, 1.2), ("b", 102, 1.3)])
    assert report.crossover(rs) == "at no dimension studied"


def test_the_baseline_is_separable_above_the_full_covariance_size():
    assert dimension.baseline_name(102) == "cma_es"
    assert dimension.baseline_name(350) == "sep_cma_es"
