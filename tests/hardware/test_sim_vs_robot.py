"""experiments/sim_vs_robot.py at toy size: CSV, report and figure."""

from __future__ import annotations

import csv

import numpy as np

from experiments import sim_vs_robot
from kdiff.io.provenance import csv_cell


def test_quick_run_writes_csv_report_and_figure(tmp_path):
    npz = tmp_path / "c.npz"
    rng = np.random.default_rng(0)
    import kdiff

    cfg = kdiff.preset("khepera")
    avoid = np.asarray(cfg.controller.avoid.conclusions) * (1 + 0.01 * rng.random())
    np.savez(
        npz,
        **{
            "khepera/row1/full_horizon_gradient/avoid": avoid,
            "khepera/row1/full_horizon_gradient/goal": np.asarray(
                cfg.controller.goal.conclusions
            ),
        },
    )
    sim_vs_robot.main(
        ["--quick", "--out", str(tmp_path), "--table2-conclusions", str(npz)]
    )
    with open(tmp_path / "sim_vs_robot.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == sim_vs_robot.COLUMNS
    studies = {(r["study"], r["conclusions"], r["source"]) for r in rows}
    assert ("gap", "full_horizon_gradient", "emulator") in studies
    assert {r["scenario"] for r in rows} == {"row1", "fig13"}
    emulated = [r for r in rows if r["source"] == "emulator"]
    assert all(r["noise_level"] == csv_cell(1.0) for r in emulated)
    assert all(float(r["odometry_drift_mm"]) > 0 for r in emulated)
    text = (tmp_path / "sim_vs_robot.md").read_text()
    assert "Reality gap" in text and "full_horizon_gradient" in text
    assert (tmp_path / "sim_vs_robot.png").stat().st_size > 0
    sim_vs_robot.main(["--out", str(tmp_path), "--report-only"])
