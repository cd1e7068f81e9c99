"""The Monte-Carlo experiment end to end at toy size, and its helpers."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

import kdiff
from experiments import montecarlo

RATES = ("success", "collision", "timeout")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``--quick`` with a stand-in npz holding optimised paper conclusions only."""
    out = tmp_path_factory.mktemp("mc")
    cfg = kdiff.preset("paper")
    npz = out / "conclusions.npz"
    buf = io.BytesIO()
    np.savez(
        buf,
        **{
            "paper/row1/full_horizon_gradient/avoid": np.asarray(
                cfg.controller.avoid.conclusions
            )
            * 1.05,
            "paper/row1/full_horizon_gradient/goal": np.asarray(
                cfg.controller.goal.conclusions
            ),
        },
    )
    npz.write_bytes(buf.getvalue())
    results = montecarlo.main(["--quick", "--out", str(out), "--conclusions", str(npz)])
    with open(out / "montecarlo.csv") as fh:
        rows = list(csv.DictReader(fh))
    return out, rows, results


@pytest.mark.slow
def test_quick_run_writes_the_csv_markdown_figure_and_provenance(quick_run):
    out, rows, _ = quick_run
    for name in ("montecarlo.csv", "montecarlo.md", "montecarlo_provenance.json"):
        assert (out / name).stat().st_size > 0
    png = (out / "montecarlo_failures.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 1_000_000
    prov = json.loads((out / "montecarlo_provenance.json").read_text())
    assert prov["quick"] is True and prov["n"] == 256 and "timings_s" in prov
    with open(out / "montecarlo.csv") as fh:
        assert tuple(next(csv.reader(fh))) == montecarlo.COLUMNS


@pytest.mark.slow
def test_every_variant_has_a_main_and_a_replicate_row(quick_run):
    _, rows, results = quick_run
    variants = [r["variant"] for r in rows]
    assert variants == [v for v in dict.fromkeys(variants) for _ in range(2)]
    assert [r["sample"] for r in rows] == ["main", "replicate"] * (len(rows) // 2)
    assert "paper/short/optimised" in variants
    assert "khepera/short/optimised" not in variants  # not in the stand-in npz
    opt = next(r for r in rows if r["variant"] == "paper/short/optimised")
    assert opt["conclusions"] == "paper/row1/full_horizon_gradient"
    assert len(results) == len(rows) // 2


@pytest.mark.slow
def test_rates_are_in_0_1_and_their_intervals_contain_them(quick_run):
    _, rows, _ = quick_run
    for row in rows:
        n = int(row["n"])
        assert n == (256 if row["sample"] == "main" else 128)
        counts = [int(row["successes"]), int(row["collisions"]), int(row["timeouts"])]
        assert sum(counts) == n
        for name, k in zip(RATES, counts, strict=True):
            rate, lo, hi = (float(row[f"{name}_{s}"]) for s in ("rate", "lo", "hi"))
            assert 0.0 <= lo <= rate <= hi <= 1.0
            assert rate == pytest.approx(k / n, abs=1e-6)


@pytest.mark.slow
def test_speed_and_excess_intervals_contain_their_estimates(quick_run):
    _, rows, _ = quick_run
    for row in rows:
        if int(row["successes"]) >= 2:
            speed = float(row["mean_speed_mm_s"])
            assert float(row["speed_lo"]) <= speed <= float(row["speed_hi"])
            assert speed > 0
        if row["sample"] == "main" and int(row["excess_n"]) >= 2:
            excess = float(row["mean_excess_pct"])
            assert float(row["excess_lo"]) <= excess <= float(row["excess_hi"])
        else:
            assert row["mean_excess_pct"] == ""


@pytest.mark.slow
def test_markdown_reports_the_table_the_rerun_check_and_the_failures(quick_run):
    out, rows, results = quick_run
    md = (out / "montecarlo.md").read_text()
    assert "QUICK" in md and "### Independent re-run" in md and "### Failures" in md
    n_checks = sum(len(r["checks"]) for r in results)
    assert f"of {n_checks} strict checks agree" in md
    assert "no `khepera/row1/full_horizon_gradient` conclusions" in md
    for row in rows:
        assert f"| {row['variant']} |" in md


def test_a_missing_conclusions_file_skips_the_optimised_variant_with_a_note(tmp_path):
    variants, notes = montecarlo.optimised_variants(
        str(tmp_path / "absent.npz"), "row1/full_horizon_gradient", 50
    )
    assert variants == [] and len(notes) == 1 and "not found" in notes[0]


def test_unknown_variant_names_are_rejected():
    with pytest.raises(ValueError, match="unknown variants"):
        montecarlo.base_variants(50, "paper/medium")
    names = [v.name for v in montecarlo.base_variants(50, "khepera/long,paper/short")]
    assert names == ["paper/short", "khepera/long"]  # in the canonical order


def test_a_corrupt_conclusions_file_is_a_usage_error_not_a_traceback(tmp_path):
    from experiments import _common

    np.savez(tmp_path / "c.npz", **{"paper/row1/x/avoid": np.zeros((27, 2), bool)})
    with pytest.raises(_common.UsageError, match="must hold real floating"):
        montecarlo.optimised_variants(str(tmp_path / "c.npz"), "row1/x", 50)
    (tmp_path / "e.npz").write_bytes(b"")
    with pytest.raises(_common.UsageError, match="is empty"):
        montecarlo.optimised_variants(str(tmp_path / "e.npz"), "row1/x", 50)
