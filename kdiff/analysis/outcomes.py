"""Outcomes of many runs: success, collision and timeout rates with intervals.

The abstract of the paper claims "a good average speed and a satisfactory
target-reaching success rate" without a number; these are the pieces that
measure it over a batch of rollouts (``experiments/montecarlo.py`` wires them
to :func:`kdiff.world.random_scenarios`). ``metrics`` is a dict of host
arrays of shape (n,) with the fields of :class:`kdiff.sim.Metrics`
(``reached``, ``collided``, ``final_distance_mm``, ``mean_speed_mm_s``,
``time_to_target_s``, ``path_length_mm``).

- :func:`summarise`: the three rates (Wilson intervals, :mod:`kdiff.analysis.stats`),
  the mean speed of the successful runs (normal interval) and their path
  excess over the geometric lower bound (:func:`lower_bounds`, percentile
  bootstrap);
- :func:`outcome_cells` (:data:`RATE_COLUMNS`, :data:`EXCESS_COLUMNS`): a
  summary as CSV cells, the columns every outcome table shares
  (``experiments/montecarlo.py``, ``experiments/distribution.py``);
- :func:`agreement`: two-sample intervals of a sample against a replicate;
- :func:`classify` (:data:`FAILURE_CLASSES`), :func:`min_obstacle_gap` and
  :func:`diagnose`: what kind of failure, among how close squares, doing what.
"""

from __future__ import annotations

import jax
import numpy as np

from kdiff.analysis import lower_bound as shortest_path
from kdiff.analysis import stats
from kdiff.world.scenario import Scenario

# A timed-out run that ends this close to the target was circling it.
NEAR_TARGET_MM = 30.0
FAILURE_CLASSES = ("collision", "timeout near the target", "timeout elsewhere")
# The lower bound's corner arcs: 16 segments keep it a valid (slightly looser,
# by well under 1 mm) lower bound at a third of the cost of the default 64.
LB_ARC_SEGMENTS = 16
# The CSV columns of one :func:`summarise` row: counts, rates and Wilson bounds
# of the three outcomes, the mean speed with its interval, then the path
# excess (the tables put their own columns before, between and after them).
RATE_COLUMNS = (
    "n",
    "successes",
    "success_rate",
    "success_lo",
    "success_hi",
    "collisions",
    "collision_rate",
    "collision_lo",
    "collision_hi",
    "timeouts",
    "timeout_rate",
    "timeout_lo",
    "timeout_hi",
    "mean_speed_mm_s",
    "speed_lo",
    "speed_hi",
)
EXCESS_COLUMNS = ("excess_n", "mean_excess_pct", "excess_lo", "excess_hi")


def lower_bounds(
    scenarios: Scenario,
    radius_mm: float,
    tol_mm: float,
    arc_segments: int = LB_ARC_SEGMENTS,
) -> np.ndarray:
    """:func:`kdiff.analysis.lower_bound.lower_bound_to_goal` per scenario (mm).

    One visibility-graph solve per scenario on the host (milliseconds each).
    """
    start = np.asarray(scenarios.start[:, :2], np.float64)
    target = np.asarray(scenarios.target, np.float64)
    centers = np.asarray(scenarios.centers, np.float64)
    sides = np.asarray(scenarios.sides, np.float64)
    return np.array(
        [
            shortest_path.lower_bound_to_goal(
                start[i],
                target[i],
                centers[i],
                sides[i],
                radius_mm,
                tol_mm,
                arc_segments,
            )
            for i in range(len(sides))
        ]
    )


def summarise(key: jax.Array, metrics: dict, lower_bound: np.ndarray | None) -> dict:
    """Rates, speed and path excess of one sample, each with a 95 % interval.

    ``lower_bound`` (mm) covers the first ``len(lower_bound)`` scenarios;
    ``None`` skips the excess. Successful runs only enter the speed and the
    excess: a timeout's speed measures how fast it circled, not navigation.
    """
    reached, collided = metrics["reached"], metrics["collided"]
    timeout = ~reached & ~collided
    row = {"n": int(reached.size)}
    for name, flags in (
        ("success", reached),
        ("collision", collided),
        ("timeout", timeout),
    ):
        iv = stats.rate_interval(flags)
        row[f"{name}_count"] = int(flags.sum())
        row[name] = iv
    speeds = metrics["mean_speed_mm_s"][reached]
    row["speed"] = stats.mean_interval(speeds) if speeds.size >= 2 else None
    times = metrics["time_to_target_s"][reached]
    row["time_to_target_s"] = float(times.mean()) if times.size else float("nan")
    row["excess"], row["median_excess"], row["min_excess"] = None, None, None
    if lower_bound is not None:
        m = len(lower_bound)
        ok = reached[:m] & np.isfinite(lower_bound)
        excess = 100.0 * (metrics["path_length_mm"][:m][ok] / lower_bound[ok] - 1.0)
        if excess.size >= 2:
            row["excess"] = stats.bootstrap_mean_interval(key, excess)
            row["median_excess"] = float(np.median(excess))
            row["min_excess"] = float(excess.min())
    return row


def outcome_cells(row: dict) -> dict:
    """The :data:`RATE_COLUMNS` and :data:`EXCESS_COLUMNS` cells of a
    :func:`summarise` row: counts as ints, numbers to 6 significant digits,
    ``""`` where a statistic is absent (too few successes)."""

    def num(v):
        return "" if v is None else f"{v:.6g}"

    cells = {"n": row["n"]}
    for name, count in (
        ("success", "successes"),
        ("collision", "collisions"),
        ("timeout", "timeouts"),
    ):
        iv = row[name]
        cells[count] = row[f"{name}_count"]
        cells[f"{name}_rate"] = num(iv.estimate)
        cells[f"{name}_lo"], cells[f"{name}_hi"] = num(iv.lo), num(iv.hi)
    speed, excess = row["speed"], row["excess"]
    cells["excess_n"] = 0 if excess is None else excess.n
    for prefix, iv, name in (
        ("speed", speed, "mean_speed_mm_s"),
        ("excess", excess, "mean_excess_pct"),
    ):
        cells[name] = num(None if iv is None else iv.estimate)
        cells[f"{prefix}_lo"] = num(None if iv is None else iv.lo)
        cells[f"{prefix}_hi"] = num(None if iv is None else iv.hi)
    return cells


def agreement(main: dict, rep: dict, main_metrics: dict, rep_metrics: dict):
    """Two-sample 95 % intervals of main - replicate; agree if they contain 0."""
    checks = []
    for name in ("success", "collision", "timeout"):
        iv = stats.rate_difference_interval(
            main[f"{name}_count"], main["n"], rep[f"{name}_count"], rep["n"]
        )
        checks.append((f"{name} rate", iv))
    a = main_metrics["mean_speed_mm_s"][main_metrics["reached"]]
    b = rep_metrics["mean_speed_mm_s"][rep_metrics["reached"]]
    if a.size >= 2 and b.size >= 2:
        checks.append(("mean speed (mm/s)", stats.mean_difference_interval(a, b)))
    return checks


def min_obstacle_gap(scenarios: Scenario) -> np.ndarray:
    """Smallest gap between two real squares of each scenario, mm (inf if one)."""
    c = np.asarray(scenarios.centers, np.float64)
    s = np.asarray(scenarios.sides, np.float64)
    d = (
        np.abs(c[:, :, None] - c[:, None, :])
        - 0.5 * (s[:, :, None] + s[:, None, :])[..., None]
    )
    gap = np.hypot(*np.maximum(d, 0.0).transpose(3, 0, 1, 2))
    n = s.shape[1]
    real = (s[:, :, None] > 0) & (s[:, None, :] > 0) & ~np.eye(n, dtype=bool)
    return np.where(real, gap, np.inf).min(axis=(1, 2))


def classify(metrics: dict) -> np.ndarray:
    """Failure class per run: -1 success, else an index into :data:`FAILURE_CLASSES`."""
    reached, collided = metrics["reached"], metrics["collided"]
    near = metrics["final_distance_mm"] < NEAR_TARGET_MM
    return np.select(
        [reached, collided, near], [-1, 0, 1], default=2
    )  # shape=(n,), int


def diagnose(traj, scenario: Scenario, dt_s: float, window_s: float = 2.0) -> dict:
    """What a failed run was doing at its end (from its unbatched trajectory).

    Returns the mean commanded wheel speeds ``(vL, vR)`` over the last
    ``window_s`` of the run, the final controller inputs ``(d_g, d_a, d_d)``,
    and the bearing (deg, relative to the heading, positive to the left) of
    the nearest point of the nearest square: at a collision, where the body
    was touched.
    """
    rows = np.flatnonzero(traj.valid)
    last = rows[-1]
    tail = rows[-max(1, round(window_s / dt_s)) :]
    x, y, heading = traj.poses[last]
    best, bearing = np.inf, float("nan")
    for c, side in zip(
        np.asarray(scenario.centers), np.asarray(scenario.sides), strict=True
    ):
        if side <= 0:
            continue
        q = np.clip((x, y), c - side / 2, c + side / 2)
        d = float(np.hypot(q[0] - x, q[1] - y))
        if d < best:
            best = d
            angle = np.degrees(np.arctan2(q[1] - y, q[0] - x) - heading)
            bearing = float((angle + 180.0) % 360.0 - 180.0)
    return {
        "tail_speeds_mm_s": traj.wheel_speeds[tail].mean(axis=0),
        "readings_mm": traj.readings[last],
        "bearing_deg": bearing,
    }
