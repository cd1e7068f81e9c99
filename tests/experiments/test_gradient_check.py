"""experiments/gradient_check.py end to end at toy size."""

from __future__ import annotations

import csv

from experiments import gradient_check


def test_gradient_check_writes_csv_report_figure_and_provenance(tmp_path):
    assert gradient_check.main(["--quick", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "gradient_check.csv") as fh:
        rows = list(csv.DictReader(fh))
    values = {(r["population"], r["metric"]): float(r["value"]) for r in rows}
    for pop in ("avoid_short", "avoid_long", "goal"):
        assert values[(pop, "analytic_vs_autodiff_max_rel_err")] < 1e-10
        # The printed eq. (12)/(14) are not the derivative: far from autodiff.
        assert values[(pop, "paper_vs_autodiff_median_rel_err")] > 0.1
    report = (tmp_path / "gradient_check.md").read_text()
    assert report.startswith("## Gradient check")
    assert "### Errata" in report and "(14)" in report
    assert (tmp_path / "gradient_check_provenance.json").stat().st_size > 100
    assert 1000 < (tmp_path / "gradient_check.png").stat().st_size < 1_000_000
