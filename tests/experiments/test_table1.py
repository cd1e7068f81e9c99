"""experiments/table1.py end to end at toy size, and its report's summary."""

from __future__ import annotations

import csv
import json
import os

import pytest

from experiments import table1
from experiments.report import table1 as table1_report
from kdiff import paper


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    table = table1.main(["--out", str(out), "--quick"])
    return out, table


def test_quick_run_writes_every_file(quick_run):
    out, _ = quick_run
    for name in ("table1.csv", "table1.md", "table1_paths.png"):
        assert (out / name).stat().st_size > 0, name
    prov = json.loads((out / "table1_provenance.json").read_text())
    assert prov["quick"] is True and "git" in prov
    assert (out / "table1_paths.png").stat().st_size < 1_000_000
    assert not [p for p in os.listdir(out) if p.startswith(".tmp")]


def test_quick_csv_has_the_columns_and_sane_values(quick_run):
    out, _ = quick_run
    with open(out / "table1.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert set(table1.COLUMNS) <= set(rows[0])
    assert {r["sensor"] for r in rows} == {"short", "long"}
    first = paper.table1()[0]
    paper_mm = {"short": first.without_new_sensor_mm, "long": first.with_new_sensor_mm}
    for r in rows:
        assert r["reached"] == "true" and r["collided"] == "false"
        assert float(r["distance_mm"]) >= float(r["lower_bound_mm"])
        assert float(r["lower_bound_mm"]) <= float(r["straight_line_mm"])
        assert float(r["peak_accel_mm_s2"]) >= float(r["rms_accel_mm_s2"]) >= 0
        assert float(r["paper_mm"]) == pytest.approx(paper_mm[r["sensor"]], abs=1e-4)


def test_quick_markdown_states_the_heading_and_the_verdict(quick_run):
    out, _ = quick_run
    md = (out / "table1.md").read_text()
    assert "facing the target" in md
    assert "Does the long sensor shorten the path on every row (`paper`)?" in md
    assert "| ours short | ours long |" in md and "| paper without |" in md


def _row(row, sensor, dist, **kw):
    return {
        "preset": "paper",
        "row": row,
        "sensor": sensor,
        "distance_mm": dist,
        "reached": True,
        "collided": False,
        "paper_mm": {"short": 10.0, "long": 9.0}[sensor],
        **kw,
    }


def test_summary_counts_shorter_unchanged_and_longer_rows():
    table = [
        _row(1, "short", 100.0),
        _row(1, "long", 90.0),
        _row(2, "short", 100.0),
        _row(2, "long", 100.0),
        _row(3, "short", 100.0),
        _row(3, "long", 101.0),
    ]
    s = table1_report.summarise(table, "paper")
    assert (s["shorter"], s["unchanged"], s["longer"]) == ([1], [2], [3])
    assert s["paper_shorter"] == [1, 2, 3]
    assert not s["every_row"]
    s = table1_report.summarise(table[:2], "paper")
    assert s["every_row"]
