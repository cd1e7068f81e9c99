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


def _learned_file(path, n_sets=5):
    """A whole 5-set khepera controller, its memberships moved a little."""
    import dataclasses

    import kdiff
    from kdiff.io.controller import save_controller

    cfg = kdiff.preset("khepera", sets_per_input=n_sets)
    avoid = cfg.controller.avoid
    moved = dataclasses.replace(avoid, widths=np.asarray(avoid.widths) * 1.02)
    ctrl = dataclasses.replace(cfg.controller, avoid=moved)
    save_controller(path, ctrl, metadata={"test": True})


def test_the_learned_controllers_run_beside_the_conclusions(tmp_path):
    (tmp_path / "table2_controllers").mkdir()
    _learned_file(tmp_path / "table2_controllers" / "khepera_row1.npz")
    _learned_file(tmp_path / "trained_controller_khepera.npz", n_sets=3)
    sim_vs_robot.main(["--quick", "--out", str(tmp_path)])
    with open(tmp_path / "sim_vs_robot.csv") as fh:
        rows = list(csv.DictReader(fh))
    gap = {(r["conclusions"], r["source"]) for r in rows if r["study"] == "gap"}
    for label in ("default", "learned", "trained"):
        assert (label, "simulation") in gap and (label, "emulator") in gap
    text = (tmp_path / "sim_vs_robot.md").read_text()
    assert "| learned | 1 |" in text and "| trained | 1 |" in text
    assert "Not found" not in text


def test_missing_learned_controllers_are_named_and_skipped(tmp_path):
    sim_vs_robot.main(["--quick", "--out", str(tmp_path)])
    with open(tmp_path / "sim_vs_robot.csv") as fh:
        labels = {r["conclusions"] for r in csv.DictReader(fh)}
    assert labels == {"default"}
    text = (tmp_path / "sim_vs_robot.md").read_text()
    assert "Not found, their rows skipped: `" in text
    assert "table2_controllers" in text and "trained_controller_khepera.npz" in text
