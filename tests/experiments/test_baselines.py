"""experiments/baselines.py end to end at toy size: its table and headline."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from experiments import baselines


@pytest.mark.slow
def test_quick_run_reads_every_method_at_three_budgets(tmp_path):
    rows = baselines.main(
        ["--out", str(tmp_path), "--quick", "--presets", "paper", "--seeds", "2"]
    )
    with open(tmp_path / "baselines.csv") as fh:
        table = list(csv.DictReader(fh))
    methods = {r["method"] for r in table}
    assert methods == {*baselines.BASELINES, *baselines.GRADIENT_METHODS}
    assert {r["budget"] for r in table} == {"forward", "equivalents", "wall"}
    assert len(table) == len(rows) == 8 * 3
    # A baseline spends no gradient: its equivalents are its robot-steps and
    # its best at both budgets is the same.
    for r in rows:
        if r["group"] == "baseline":
            assert r["equivalents_median"] == r["robot_steps"]
    for m in baselines.BASELINES:
        f, e = (
            next(r for r in rows if r["method"] == m and r["budget"] == b)
            for b in ("forward", "equivalents")
        )
        np.testing.assert_array_equal(f["_costs"], e["_costs"])
        assert np.isfinite(f["_costs"]).all()
    # A gradient method's equivalents exceed its forward robot-steps.
    for m in baselines.GRADIENT_METHODS:
        r = next(r for r in rows if r["method"] == m and r["budget"] == "forward")
        assert r["equivalents_median"] > r["robot_steps"]
    prov = json.loads((tmp_path / "baselines_provenance.json").read_text())
    ratios = prov["gradient_cost_ratios"]["paper"]
    assert set(ratios) == {"straight_through", "hard"}
    assert all(v["median"] >= 1.0 for v in ratios.values())
    assert set(prov["headline"]) == {"paper/forward", "paper/equivalents", "paper/wall"}
    md = (tmp_path / "baselines.md").read_text()
    assert "### Headline" in md and "| paper | equivalents |" in md
