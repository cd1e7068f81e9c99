"""The trajectory CSV: one owner for its columns, writer and reader.

``simulate --trajectory`` and ``drive --trajectory`` write the same columns
(:data:`CSV_COLUMNS`): time, pose (mm, rad), commanded wheel speeds (mm/s),
the three fuzzy inputs (mm) and the acting controller, one row per sample
period. :func:`read_trajectory_csv` reads either back as a
:class:`kdiff.sim.Trajectory` (clearance NaN: it is not in the file).
"""

from __future__ import annotations

import csv

import numpy as np

from kdiff.io.provenance import write_csv_atomic
from kdiff.sim.types import Trajectory

CSV_COLUMNS = (
    "t_s",
    "x_mm",
    "y_mm",
    "heading_rad",
    "v_left_mm_s",
    "v_right_mm_s",
    "d_left_mm",
    "d_front_mm",
    "d_right_mm",
    "controller",
)


def _row(t_s, values, avoid) -> tuple[str, ...]:
    """One CSV row: time, the eight numbers of :data:`CSV_COLUMNS`, controller."""
    return (
        f"{t_s:.6g}",
        *(f"{v:.6f}" for v in values),
        "avoid" if avoid else "goal",
    )


def trajectory_rows(trajectory, steps: int, dt_s: float):
    """CSV rows (see :data:`CSV_COLUMNS`) for rows ``0..steps`` of a trajectory."""
    poses = np.asarray(trajectory.poses, dtype=float)
    speeds = np.asarray(trajectory.wheel_speeds, dtype=float)
    readings = np.asarray(trajectory.readings, dtype=float)
    avoid = np.asarray(trajectory.avoid_weight) > 0.5
    for k in range(steps + 1):
        yield _row(k * dt_s, (*poses[k], *speeds[k], *readings[k]), avoid[k])


def trajectory_csv_rows(result):
    """Rows in :data:`CSV_COLUMNS` format (as ``simulate`` writes)."""
    for t, *values, avoid in result.rows:
        yield _row(t, values, avoid)


def write_trajectory_csv(path: str, result) -> None:
    """Write a drive run's trajectory (a :class:`kdiff.hardware.runner.DriveResult`) in
    ``simulate --trajectory``'s format.
    """
    write_csv_atomic(path, CSV_COLUMNS, trajectory_csv_rows(result))


def read_trajectory_csv(path: str) -> Trajectory:
    """A trajectory CSV (``simulate`` or ``drive``) as a :class:`kdiff.Trajectory`.

    Clearance is not in the file and reads NaN; every row is valid.

    Raises:
        ValueError: naming the file when the header is not ``simulate``'s.
    """
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = tuple(next(reader, ()))
        if header != CSV_COLUMNS:
            raise ValueError(
                f"{path}: not a kdiff trajectory CSV (header {list(header)})"
            )
        rows = list(reader)
    values = np.array([[float(v) for v in r[:9]] for r in rows]).reshape(-1, 9)
    avoid = np.array([r[9] == "avoid" for r in rows], dtype=float)
    n = len(rows)
    return Trajectory(
        poses=values[:, 1:4],
        wheel_speeds=values[:, 4:6],
        readings=values[:, 6:9],
        avoid_weight=avoid,
        clearance_mm=np.full(n, np.nan),
        valid=np.ones(n, dtype=bool),
    )
