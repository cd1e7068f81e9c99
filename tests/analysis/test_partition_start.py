"""The start report of a finer partition: surface and rollouts side by side."""

from __future__ import annotations

import jax
import numpy as np

import kdiff
from kdiff.analysis import start_report


def test_the_report_compares_surfaces_and_paths_on_the_same_tasks():
    paper = kdiff.preset("paper", max_steps=150)
    fine = kdiff.preset("paper", max_steps=150, sets_per_input=5)
    tasks = kdiff.random_scenarios(jax.random.key(0), 4)
    report = start_report(fine, paper, tasks)
    assert report["sets_per_input"] == 5
    assert report["surface"]["avoid"]["rms_mm_s"] < 3.0
    assert len(report["path_mm"]["fine"]) == len(report["path_mm"]["paper"]) == 4
    diff = np.abs(np.subtract(report["path_mm"]["fine"], report["path_mm"]["paper"]))
    assert report["max_path_difference_mm"] == float(diff.max())
