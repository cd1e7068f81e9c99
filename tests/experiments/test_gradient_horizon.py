"""experiments/gradient_horizon.py: the horizon views, and a toy-size run."""

from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from experiments import gradient_horizon
from kdiff.cli import UsageError
from kdiff.model.controllers import Conclusions
from kdiff.optim import distribution as dist
from kdiff.optim.objective import population_cost


def test_each_horizon_view_costs_what_its_own_shorter_rollout_costs():
    horizons = (9, 16, 30)
    cfg = kdiff.preset("paper", max_steps=max(horizons))
    tasks = dist.random_tasks(jax.random.key(2), 3)
    x0 = Conclusions.of(cfg.controller)
    pop = jax.tree_util.tree_map(lambda a: jnp.stack([a, a + 5.0]), x0)
    views = gradient_horizon.forward_costs(cfg, tasks, pop, horizons)
    for h, horizon in enumerate(horizons):
        short = kdiff.preset("paper", max_steps=horizon)
        want = population_cost(pop, short, tasks)
        np.testing.assert_allclose(views[h], want, rtol=2e-6)


def test_a_window_that_divides_a_shorter_horizon_is_refused(tmp_path):
    with pytest.raises(UsageError, match="--windows: 25 divides"):
        gradient_horizon.main(["--windows", "25", "--out", str(tmp_path)])


@pytest.mark.slow
def test_quick_run_writes_every_output(tmp_path):
    assert gradient_horizon.main(["--quick", "--out", str(tmp_path)]) == 0
    for suffix in (".md", ".csv", "_fit.csv", "_provenance.json"):
        assert (tmp_path / f"gradient_horizon{suffix}").stat().st_size > 0, suffix
    with open(tmp_path / "gradient_horizon.csv") as fh:
        rows = list(csv.DictReader(fh))
    options = {r["option"] for r in rows} - {"reference halves"}
    assert options == {"plain", "window 7", "decay 0.9", "clip 50"}
    assert {int(r["horizon"]) for r in rows} == {10, 20}
    measured = [r for r in rows if r["option"] != "reference halves"]
    assert all(np.isfinite(float(r["norm_max"])) for r in measured)
    with open(tmp_path / "gradient_horizon_fit.csv") as fh:
        fit = {r["option"] for r in csv.DictReader(fh)}
    assert fit == {"default"} | options
    prov = json.loads((tmp_path / "gradient_horizon_provenance.json").read_text())
    assert prov["settings"]["quick"] is True and "git" in prov
    report = (tmp_path / "gradient_horizon.md").read_text()
    assert "## Per-sample gradient norms and cosines against horizon" in report
