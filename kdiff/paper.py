"""The paper's two tables, as typed rows read from the package data.

``kdiff/data/table1_sensor.csv`` (Table 1, section 5.1: distance travelled
with and without the 300 mm front sensor) and
``kdiff/data/table2_optimization.csv`` (Table 2, section 5.2: distance
unoptimised, after the gradient rule (9)-(14) and after the GA) are copied
verbatim from the paper; ``tests/test_paper_tables.py`` checks them against
``shared/paper/`` when it is beside the checkout. They are the paper's
numbers, shown beside ours; nothing here is computed by kdiff. Positions are
millimetres in the arena frame; every obstacle is one 50 mm square
(:data:`kdiff.world.scenario.DEFAULT_SIDE_MM`) centred at ``obstacle_mm``.

:func:`table1` and :func:`table2` return tuples of :class:`Table1Row` and
:class:`Table2Row` (1-based ``row`` numbers, as printed); a missing file
raises ``FileNotFoundError`` and a malformed row ``ValueError``, both naming
the file.
"""

from __future__ import annotations

import csv
import os
from typing import NamedTuple

DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
TABLE1_CSV = os.path.join(DATA_DIR, "table1_sensor.csv")
TABLE2_CSV = os.path.join(DATA_DIR, "table2_optimization.csv")

Point = tuple[float, float]


class Table1Row(NamedTuple):
    """One scenario of Table 1 and the two distances the paper reports (mm)."""

    row: int  # 1-based, as printed
    start_mm: Point
    target_mm: Point
    obstacle_mm: Point
    without_new_sensor_mm: float  # the Khepera II's own 50 mm sensors
    with_new_sensor_mm: float  # plus the 300 mm front sensor (section 4.1)


class Table2Row(NamedTuple):
    """One scenario of Table 2 and the three distances the paper reports (mm)."""

    row: int  # 1-based, as printed
    start_mm: Point
    target_mm: Point
    obstacle_mm: Point
    unoptimised_mm: float
    gradient_mm: float  # after the online gradient rule, eq. (9)-(14)
    ga_mm: float  # after the genetic algorithm, section 3.3


def table1(path: str = TABLE1_CSV) -> tuple[Table1Row, ...]:
    """Table 1 of the paper (six rows; rows 3 and 4 have the same inputs)."""

    def row(i, r):
        return Table1Row(
            i,
            *_points(r),
            float(r["paper_distance_without_new_sensor_mm"]),
            float(r["paper_distance_with_new_sensor_mm"]),
        )

    return _read(path, row)


def table2(path: str = TABLE2_CSV) -> tuple[Table2Row, ...]:
    """Table 2 of the paper (five rows)."""

    def row(i, r):
        return Table2Row(
            i,
            *_points(r),
            float(r["paper_distance_unoptimized_mm"]),
            float(r["paper_distance_gradient_mm"]),
            float(r["paper_distance_ga_mm"]),
        )

    return _read(path, row)


def same_inputs_as(rows) -> dict[int, int]:
    """``{row: first row}`` for each row repeating an earlier row's inputs.

    The inputs are start, target and obstacle; in Table 1 row 4 repeats row 3.
    """
    first: dict[tuple, int] = {}
    out = {}
    for r in rows:
        inputs = (r.start_mm, r.target_mm, r.obstacle_mm)
        if inputs in first:
            out[r.row] = first[inputs]
        else:
            first[inputs] = r.row
    return out


def _points(r: dict) -> tuple[Point, Point, Point]:
    return tuple(
        (float(r[f"{name}_x_mm"]), float(r[f"{name}_y_mm"]))
        for name in ("start", "target", "obstacle")
    )


def _read(path: str, make) -> tuple:
    """``make(row number, raw dict)`` for each row of the CSV at ``path``."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"the paper's table is not at {path}")
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    if not raw:
        raise ValueError(f"{path} has no rows")
    rows = []
    for i, r in enumerate(raw, 1):
        try:
            rows.append(make(i, r))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path} row {i} is malformed: {error!r}") from None
    return tuple(rows)
