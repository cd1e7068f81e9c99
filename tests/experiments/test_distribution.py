"""experiments/distribution.py at toy size: every output written and loadable."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from experiments import distribution


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("distribution")
    results = distribution.main(["--quick", "--out", str(out)])
    return out, results


def test_quick_run_writes_every_output(quick_run):
    out, results = quick_run
    for name in (
        "distribution.csv",
        "distribution_history.csv",
        "distribution_provenance.json",
        "distribution.md",
        "distribution.png",
        "trained_conclusions_paper.npz",
        "trained_conclusions_paper.json",
    ):
        assert (out / name).stat().st_size > 0, name
    with open(out / "distribution.csv", newline="") as f:
        variants = {r["variant"] for r in csv.DictReader(f)}
    assert {"default", "trained:ga", "trained:smoothed_adam"} <= variants
    assert "Targets (issue 11)" in (out / "distribution.md").read_text()


def test_both_methods_spend_the_same_robot_steps(quick_run):
    out, _ = quick_run
    with open(out / "distribution.csv", newline="") as f:
        spent = {r["variant"]: r["robot_steps"] for r in csv.DictReader(f)}
    assert spent["trained:ga"] == spent["trained:smoothed_adam"] != ""


def test_trained_conclusions_load_in_the_simulate_cli(quick_run):
    out, _ = quick_run
    npz = out / "trained_conclusions_paper.npz"
    with np.load(npz) as data:
        assert data["avoid"].shape == (27, 2) and data["goal"].shape == (9, 2)
    meta = json.loads((out / "trained_conclusions_paper.json").read_text())
    assert meta["preset"] == "paper" and meta["units"] == "mm/s"
    cmd = [sys.executable, "-m", "kdiff", "simulate", "--start", "0,0"]
    cmd += ["--target", "300,0", "--max-steps", "50", "--json"]
    with_file = subprocess.run(
        cmd + ["--conclusions", str(npz)], capture_output=True, text=True
    )
    assert with_file.returncode == 0, with_file.stderr
    bad = subprocess.run(
        cmd + ["--conclusions", str(out / "nope.npz")], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--conclusions" in bad.stderr
