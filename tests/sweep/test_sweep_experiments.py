"""The sweep experiments at --quick: every output written, self-consistent.

``experiments.sweeps`` writes three tables, three figures and the report
fragment; ``experiments.bench_sweep`` measures 1, 2 and 4 fake CPU devices in
subprocesses. No test asserts a wall-clock time or a result number.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from experiments import bench_sweep, sweeps
from kdiff import sweep

pytestmark = pytest.mark.slow


@pytest.mark.slow
def test_sweeps_quick_writes_tables_figures_and_a_paragraph_each(tmp_path):
    out = str(tmp_path)
    summary = sweeps.main(["--quick", "--out", out])
    sizes = sweeps._sizes(quick=True)
    expected_rows = {
        "sensing": len(sizes["a"]["ranges"]) * sizes["a"]["widths"],
        "online": len(sizes["b"]["eps"]) * len(sizes["b"]["dts"]),
        "ga": len(sizes["c"]["pops"]) * len(sizes["c"]["mutation_std"]),
    }
    for name, key in (("sensing", "a"), ("online", "b"), ("ga", "c")):
        table = sweep.read_csv(os.path.join(out, "sweeps", name, "sweep.csv"))
        assert len(table["point"]) == expected_rows[name] * sizes[key]["scenarios"]
        with open(os.path.join(out, "sweeps", name, "sweep.json")) as fh:
            record = json.load(fh)
        assert record["csv_sha256"] and record["git"] and record["sweep"]["axes"]
        png = os.path.join(out, f"sweeps_{name}.png")
        assert 0 < os.path.getsize(png) < 1_000_000
        assert summary[name]["info"]["rows"] == len(table["point"])
    ga = sweep.read_csv(os.path.join(out, "sweeps", "ga", "sweep.csv"))
    assert np.all(ga["ga_best_cost"] <= ga["ga_initial_cost"])
    assert np.all(ga["ga_evaluations"] * sizes["c"]["steps"] <= ga["ga_robot_steps"])
    text = open(os.path.join(out, "sweeps.md")).read()
    for part in ("**(a) Sensing.**", "**(b) Online gradient rule.**", "**(c) GA"):
        assert text.count(part) == 1
    # (a) may have no successful run at toy size; (b) and (c) always have data.
    assert "QUICK" in text and not re.search(r"\bnan\b", text.split("(b)")[1])
    assert set(summary["online"]["diverges_from_eps"]) == set(sizes["b"]["dts"])


@pytest.mark.slow
def test_bench_sweep_quick_reports_every_device_count_and_no_gpu(tmp_path):
    result = bench_sweep.main(["--quick", "--out", str(tmp_path)])
    with open(tmp_path / "bench_sweep.json") as fh:
        assert json.load(fh)["rows"] == json.loads(json.dumps(result["rows"]))
    assert [r["devices"] for r in result["rows"]] == [1, 2, 4]
    for row in result["rows"]:
        assert row["rows_per_s"] > 0 and row["robot_steps_per_s"] > 0
    assert result["csv_identical_across_device_counts"]
    assert result["gpu"] is None and any("GPU" in n for n in result["notes"])
    assert result["physical_cpu_cores"] == os.cpu_count()
    assert result["jax"] and "revision" in result["git"]
