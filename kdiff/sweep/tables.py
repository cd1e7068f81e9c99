"""The tidy table of a sweep: assembly, CSV text, provenance, aggregation.

Columns of every table: ``point``, ``scenario``, one per axis, the
:class:`kdiff.sim.Metrics` fields, ``success`` (reached and not collided),
``straight_mm`` and ``excess_straight`` (path / straight line - 1, NaN unless
success), and with ``shortest_path=True`` ``shortest_mm`` and
``excess_shortest`` (against :func:`kdiff.analysis.lower_bound.shortest_path_length`,
the body radius as clearance); then the evaluator's own columns, and for the
GA ``ga_generations`` and ``ga_robot_steps``. Row ``r`` is point ``r // S``
and scenario ``r % S`` (S scenarios).
"""

from __future__ import annotations

import hashlib
import io
import math
import os
from collections.abc import Sequence

import jax
import numpy as np

from kdiff.analysis import stats
from kdiff.io import provenance
from kdiff.sweep.designs import groups, row_geometries
from kdiff.sweep.evaluate import METRIC_COLUMNS


def assemble(spec, points, results, num_rows, num_sc) -> dict[str, np.ndarray]:
    """The tidy table from the stored and computed chunks, in row order."""
    keys = [k for k in results[0] if k != "row"] if results else []
    merged = {k: np.concatenate([r[k] for r in results]) for k in ["row", *keys]}
    order = np.argsort(merged["row"], kind="stable")
    rows = merged["row"][order]
    unique = np.concatenate([[True], rows[1:] != rows[:-1]]) if len(rows) else rows
    order = order[unique]
    if len(order) != num_rows or not np.array_equal(
        merged["row"][order], np.arange(num_rows)
    ):
        raise RuntimeError("sweep finished with rows missing: report this bug")
    r = np.arange(num_rows)
    table: dict[str, np.ndarray] = {"point": r // num_sc, "scenario": r % num_sc}
    for a in spec.axes:
        table[a.name] = points[a.name][r // num_sc]
    for name in METRIC_COLUMNS:
        table[name] = merged[name][order]
    _add_path_columns(spec, points, table, merged["straight_mm"][order], num_sc)
    for name in keys:
        if name not in table:
            table[name] = merged[name][order]
    if spec.evaluator == "ga":
        _add_ga_columns(spec, points, table, num_sc)
    return table


def _add_path_columns(spec, points, table, straight, num_sc) -> None:
    """``success``, ``straight_mm``, ``excess_*`` (and ``shortest_mm``)."""
    success = table["reached"].astype(bool) & ~table["collided"].astype(bool)
    table["success"] = success
    table["straight_mm"] = straight
    path = table["path_length_mm"].astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        table["excess_straight"] = np.where(success, path / straight - 1.0, np.nan)
    if spec.shortest_path:
        shortest = shortest_paths(spec, points, len(path), num_sc)
        table["shortest_mm"] = shortest
        with np.errstate(divide="ignore", invalid="ignore"):
            table["excess_shortest"] = np.where(success, path / shortest - 1.0, np.nan)


def _add_ga_columns(spec, points, table, num_sc) -> None:
    """``ga_generations`` and ``ga_robot_steps`` per row, from its group."""
    r = np.arange(len(table["point"]))
    gens = np.zeros(len(r) // num_sc, np.int64)
    steps = np.zeros(len(r) // num_sc, np.int64)
    for group in groups(spec, points):
        max_steps = group.base.config.sim.max_steps
        gens[group.points] = group.base.ga.generations(max_steps)
        steps[group.points] = max_steps
    table["ga_generations"] = gens[r // num_sc]
    table["ga_robot_steps"] = (
        table["ga_evaluations"].astype(np.int64) * steps[r // num_sc]
    )


def shortest_paths(spec, points, num_rows: int, num_sc: int) -> np.ndarray:
    """Shortest collision-free path per row, computed once per geometry."""
    from kdiff.analysis.lower_bound import shortest_path_length

    out = np.empty(num_rows)
    for _, rows, t in row_geometries(spec, points):
        sc = jax.tree_util.tree_map(np.asarray, t.scenario)
        out[rows] = shortest_path_length(
            sc.start[:2],
            sc.target,
            sc.centers,
            sc.sides,
            clearance_mm=float(np.asarray(t.config.robot.radius_mm)),
        )
    return out


def format_value(x) -> str:
    """Shortest round-trip text of a number (float32 stays float32-short)."""
    if isinstance(x, np.bool_ | bool):
        return "1" if x else "0"
    if isinstance(x, np.integer | int):
        return str(int(x))
    if isinstance(x, np.floating):
        return str(x) if np.isfinite(x) else ("nan" if np.isnan(x) else str(float(x)))
    return repr(float(x))


def csv_text(table: dict[str, np.ndarray]) -> str:
    """The table as CSV text (header, then one line per row)."""
    buf = io.StringIO()
    names = list(table)
    buf.write(",".join(names) + "\n")
    columns = [table[n] for n in names]
    for i in range(len(columns[0]) if columns else 0):
        buf.write(",".join(format_value(c[i]) for c in columns) + "\n")
    return buf.getvalue()


def read_csv(path: str) -> dict[str, np.ndarray]:
    """Read a sweep CSV back into float64 columns."""
    with open(path) as fh:
        header = fh.readline().strip().split(",")
        data = np.loadtxt(fh, delimiter=",", ndmin=2) if header else None
    if data is None or data.size == 0:
        return {h: np.zeros(0) for h in header}
    return {h: data[:, i] for i, h in enumerate(header)}


def write_outputs(spec, table: dict, info: dict, out_dir: str) -> dict:
    """Write ``sweep.csv`` and its provenance sidecar ``sweep.json``."""
    text = csv_text(table)
    csv_path = os.path.join(out_dir, "sweep.csv")
    provenance.write_text_atomic(csv_path, text)
    record = provenance.provenance(
        sweep=spec.describe(),
        run=info,
        csv="sweep.csv",
        csv_sha256=hashlib.sha256(text.encode()).hexdigest(),
        columns=list(table),
    )
    provenance.write_json_atomic(os.path.join(out_dir, "sweep.json"), record)
    return record


def aggregate(
    table: dict[str, np.ndarray],
    by: Sequence[str],
    value: str,
    *,
    where: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Mean, 95% interval of the mean and quantiles of ``value`` per group.

    Args:
        table: a sweep table.
        by: grouping columns (e.g. the swept axes).
        value: the column to summarise (NaN entries are skipped).
        where: optional row mask.

    Returns:
        Columns ``by...`` (group values, sorted), ``n``, ``mean``, ``ci_low``,
        ``ci_high`` (:func:`kdiff.analysis.stats.mean_interval`, the normal 95%
        interval of the mean; both equal the mean for a single value),
        ``q025``, ``median``, ``q975``.
    """
    v = np.asarray(table[value], dtype=float)
    mask = np.ones(len(v), bool) if where is None else np.asarray(where, bool)
    cols = np.stack([np.asarray(table[b], dtype=float) for b in by], axis=1)
    keys, group = np.unique(cols, axis=0, return_inverse=True)
    group = group.reshape(-1)
    out = {b: keys[:, i] for i, b in enumerate(by)} | {
        k: [] for k in ("n", "mean", "ci_low", "ci_high", "q025", "median", "q975")
    }
    for g in range(len(keys)):
        x = v[mask & (group == g)]
        x = x[~np.isnan(x)]
        n = len(x)
        if n >= 2 and np.all(np.isfinite(x)):
            mean, lo, hi, _ = stats.mean_interval(x)
        else:  # no spread to estimate: one value, none, or infinite ones
            mean = float(np.mean(x)) if n else math.nan
            lo = hi = mean
        q = np.quantile(x, [0.025, 0.5, 0.975]) if n else [math.nan] * 3
        out["n"].append(n)
        out["mean"].append(mean)
        out["ci_low"].append(lo)
        out["ci_high"].append(hi)
        out["q025"].append(float(q[0]))
        out["median"].append(float(q[1]))
        out["q975"].append(float(q[2]))
    return {k: np.asarray(x) for k, x in out.items()}
