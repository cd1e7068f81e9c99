"""experiments/figures.py end to end at toy size."""

from __future__ import annotations

import csv
import os

import pytest

from experiments import figures
from kdiff.cli import UsageError


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    figures.main(["--out", str(out), "--quick"])
    return out


def test_quick_run_writes_its_figures_compactly(quick_run):
    for name in figures.QUICK_FIGURES:
        png = quick_run / f"{name}.png"
        assert 0 < png.stat().st_size < 1_000_000, name
    md = (quick_run / "figures.md").read_text()
    for name in figures.QUICK_FIGURES:
        assert f"]({name}.png)" in md
    assert (quick_run / "figures_provenance.json").stat().st_size > 0
    assert not [p for p in os.listdir(quick_run) if p.startswith(".tmp")]


def test_quick_smoothness_csv_has_both_sensors_and_sane_values(quick_run):
    with open(quick_run / "figures_smoothness.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert set(figures.SMOOTH_COLUMNS) <= set(rows[0])
    assert {r["sensor"] for r in rows} == {"short", "long"}
    for r in rows:
        assert r["reached"] == "true" and r["collided"] == "false", r["scenario"]
        assert float(r["peak_accel_mm_s2"]) >= float(r["rms_accel_mm_s2"]) >= 0
        straight = (
            (float(r["target_x_mm"]) - float(r["start_x_mm"])) ** 2
            + (float(r["target_y_mm"]) - float(r["start_y_mm"])) ** 2
        ) ** 0.5
        # A run stops within the 2 mm goal tolerance of the target.
        assert float(r["distance_mm"]) >= straight - 2.0


def test_unknown_figure_names_are_rejected(tmp_path):
    with pytest.raises(UsageError, match="fig99"):  # exit 2, one line
        figures.main(["--out", str(tmp_path), "--figures", "fig07,fig99"])
