"""How close a finer partition's start is to the paper controller it was fitted to.

A controller with 5 or 7 memberships per input starts from the 3-set
controller's surface (section 4.1's rule bases; conclusions fitted by least
squares, :func:`kdiff.model.partitions.finer_controller`). :func:`start_report`
says how close that start is, in two ways:

- the surface: RMS and max difference of the commanded ``(vL, vR)``, mm/s,
  on the fit's input grids (:func:`kdiff.model.partitions.start_error`);
- the rollouts: both controllers on the same tasks
  (:func:`kdiff.sim.metrics_batch`), the path lengths (mm) side by side, their
  largest difference, and whether each reached the target without collision.

Forward only; NumPy results (floats and lists), JSON-ready.
"""

from __future__ import annotations

import numpy as np

from kdiff import sim
from kdiff.config import Config
from kdiff.model import partitions, sensors
from kdiff.world.scenario import Scenario


def start_report(fine: Config, paper: Config, scenarios: Scenario) -> dict:
    """Surface and rollout comparison of ``fine`` against ``paper``.

    Args:
        fine: the finer controller's configuration (e.g.
            ``kdiff.preset(name, sets_per_input=5)``).
        paper: the one it was fitted to (``kdiff.preset(name)``).
        scenarios: a batch of tasks, start (B, 3).

    Returns:
        ``{"sets_per_input", "surface": {"avoid": {"rms_mm_s", "max_mm_s"},
        "goal": {...}}, "path_mm": {"fine": [...], "paper": [...]},
        "max_path_difference_mm", "success": {"fine": [...], "paper": [...]}}``.
    """
    ranges = np.asarray(sensors.input_ranges(paper.sensors))
    surface = partitions.start_error(fine.controller, paper.controller, ranges)
    runs = {
        name: sim.metrics_batch(c, scenarios)
        for name, c in (("fine", fine), ("paper", paper))
    }
    path = {k: np.asarray(m.path_length_mm, float) for k, m in runs.items()}
    ok = {k: np.asarray(m.reached & ~m.collided) for k, m in runs.items()}
    return {
        "sets_per_input": int(np.shape(fine.controller.avoid.centers)[1]),
        "surface": surface,
        "path_mm": {k: v.tolist() for k, v in path.items()},
        "max_path_difference_mm": float(np.max(np.abs(path["fine"] - path["paper"]))),
        "success": {k: v.tolist() for k, v in ok.items()},
    }
