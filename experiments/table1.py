"""Reproduce Table 1: distance with and without the 300 mm sensor -> results/table1.*

Section 4.1 adds an infrared front sensor reaching 300 mm to the Khepera II's
own 50 mm sensors, to see the obstacle earlier, avoid sudden speed changes and
shorten the path; section 5.1 and Table 1 report the distance travelled on six
scenarios with and without it. For each scenario of
kdiff/data/table1_sensor.csv (the paper's inputs and numbers,
:func:`kdiff.paper.table1`), both presets and both sensors (``"short"``,
``"long"``), this runs the unoptimised controllers (one ``jax.vmap`` over the
six scenarios per preset x sensor) and writes

- results/table1.csv: one row per scenario x preset x sensor: distance,
  termination, the geometric lower bound
  (:func:`kdiff.analysis.lower_bound.lower_bound_to_goal`, point robot for
  ``paper``, the 35 mm body for ``khepera``), the speed smoothness of
  :mod:`kdiff.analysis.smoothness`, and the paper's number;
- results/table1.md: ours beside the paper's, whether the long sensor shortens
  the path on every row (the paper's claim), the duplicated rows 3 and 4;
- results/table1_paths.png: short- versus long-sensor paths, small multiples;
- results/table1_provenance.json.

This script computes and writes the CSV and provenance; its report step
(:mod:`experiments.report.table1`) writes the Markdown and the figure.
Usage: ``python -m experiments.table1 [--quick] [--out results]``.
"""

from __future__ import annotations

import math
import os
import time

import jax
import numpy as np

import kdiff
from experiments import _common
from experiments._common import display_path, lower_bound_mm, rollout_batch
from experiments.report import table1 as report
from kdiff import config as kconfig
from kdiff import paper
from kdiff.analysis import smoothness
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.model import sensors
from kdiff.world.scenario import stack

COLUMNS = (
    "preset",
    "row",
    "start_x_mm",
    "start_y_mm",
    "target_x_mm",
    "target_y_mm",
    "obstacle_x_mm",
    "obstacle_y_mm",
    "sensor",
    "distance_mm",
    "reached",
    "collided",
    "steps",
    "time_s",
    "min_clearance_mm",
    "avoid_steps",
    "front_min_mm",
    "front_range_mm",
    "straight_line_mm",
    "lower_bound_mm",
    "excess_pct",
    "peak_accel_mm_s2",
    "rms_accel_mm_s2",
    "peak_jerk_mm_s3",
    "total_variation_mm_s",
    "controller_switches",
    "paper_mm",
    "paper_excess_pct",
    "same_inputs_as_row",
)


def load_paper_rows(path: str = paper.TABLE1_CSV) -> list[dict]:
    """:func:`kdiff.paper.table1` as the dicts this experiment passes around.

    Each has ``row``, ``start``, ``target``, ``obstacle`` (mm), ``paper_mm``
    (``{sensor: distance}``) and ``same_inputs_as_row`` (the earlier row with
    the same inputs, or None).
    """
    rows = paper.table1(path)
    same = paper.same_inputs_as(rows)
    return [
        {
            "row": r.row,
            "start": r.start_mm,
            "target": r.target_mm,
            "obstacle": r.obstacle_mm,
            "paper_mm": {
                "short": r.without_new_sensor_mm,
                "long": r.with_new_sensor_mm,
            },
            "same_inputs_as_row": same.get(r.row),
        }
        for r in rows
    ]


def simulate(rows, presets, max_steps):
    """All rows x presets x sensors; returns (table rows, runs for the figure)."""
    table, runs = [], {}
    for preset in presets:
        for sensor in kconfig.SENSORS:
            cfg = kdiff.preset(preset, sensor=sensor, max_steps=max_steps)
            radius = float(cfg.robot.radius_mm)
            tol = float(cfg.sim.goal_tolerance_mm)
            front_range = float(sensors.input_ranges(cfg.sensors)[1])
            scenarios = stack(
                [
                    kdiff.make_scenario(
                        r["start"], r["target"], [r["obstacle"]], robot_radius_mm=radius
                    )
                    for r in rows
                ]
            )
            t0 = time.perf_counter()
            traj, metrics, smooth, switches = rollout_batch(cfg, scenarios)
            print(
                f"[table1] {preset}/{sensor}: {len(rows)} rollouts in "
                f"{time.perf_counter() - t0:.1f} s (compile included)",
                flush=True,
            )
            for i, r in enumerate(rows):
                lb = lower_bound_mm(r["start"], r["target"], r["obstacle"], radius, tol)
                one = jax.tree_util.tree_map(lambda x, i=i: x[i], traj)
                valid = np.asarray(one.valid)
                applied = np.asarray(smoothness.applied_mask(one.valid))
                dist = float(metrics.path_length_mm[i])
                paper = r["paper_mm"][sensor]
                table.append(
                    {
                        "preset": preset,
                        "row": r["row"],
                        "start_x_mm": r["start"][0],
                        "start_y_mm": r["start"][1],
                        "target_x_mm": r["target"][0],
                        "target_y_mm": r["target"][1],
                        "obstacle_x_mm": r["obstacle"][0],
                        "obstacle_y_mm": r["obstacle"][1],
                        "sensor": sensor,
                        "distance_mm": dist,
                        "reached": bool(metrics.reached[i]),
                        "collided": bool(metrics.collided[i]),
                        "steps": int(metrics.steps[i]),
                        "time_s": float(metrics.time_s[i]),
                        "min_clearance_mm": float(metrics.min_clearance_mm[i]),
                        "avoid_steps": int(
                            np.sum((np.asarray(one.avoid_weight) > 0.5) & applied)
                        ),
                        # Nearest the front input (d_a) ever read; its range
                        # means the front sensor never saw the obstacle.
                        "front_min_mm": float(
                            np.min(np.asarray(one.readings)[valid, 1])
                        ),
                        "front_range_mm": front_range,
                        "straight_line_mm": math.dist(r["start"], r["target"]),
                        "lower_bound_mm": lb,
                        "excess_pct": 100.0 * (dist / lb - 1.0),
                        "peak_accel_mm_s2": float(smooth.peak_accel_mm_s2[i]),
                        "rms_accel_mm_s2": float(smooth.rms_accel_mm_s2[i]),
                        "peak_jerk_mm_s3": float(smooth.peak_jerk_mm_s3[i]),
                        "total_variation_mm_s": float(smooth.total_variation_mm_s[i]),
                        "controller_switches": int(switches[i]),
                        "paper_mm": paper,
                        "paper_excess_pct": 100.0 * (paper / lb - 1.0),
                        "same_inputs_as_row": r["same_inputs_as_row"],
                    }
                )
                runs[(preset, sensor, r["row"])] = (one, scenarios_at(scenarios, i))
    return table, runs


def scenarios_at(batch, i):
    """Scenario ``i`` of a stacked batch (host arrays)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], batch)


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--max-steps", type=int, default=1200)
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--paper-csv", default=paper.TABLE1_CSV)
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "max_steps")
    rows = load_paper_rows(args.paper_csv)
    presets = _common.preset_list("--presets", args.presets)
    max_steps = args.max_steps
    if args.quick:
        # Row 1 takes about 200 steps: a shorter budget would end in a timeout.
        rows, presets, max_steps = rows[:1], presets[:1], min(max_steps, 400)
    _common.prepare_out(args.out)
    t0 = time.perf_counter()
    table, runs = simulate(rows, presets, max_steps)
    write_csv_atomic(
        os.path.join(args.out, "table1.csv"),
        COLUMNS,
        ([csv_cell(r[c]) for c in COLUMNS] for r in table),
    )
    report.figure(os.path.join(args.out, "table1_paths.png"), runs, rows, presets)
    prov = provenance.provenance(
        max_steps=max_steps,
        presets=presets,
        quick=args.quick,
        paper_csv=display_path(args.paper_csv),
        configs={
            f"{p}/{s}": kconfig.to_dict(kdiff.preset(p, sensor=s, max_steps=max_steps))
            for p in presets
            for s in kconfig.SENSORS
        },
        wall_s=time.perf_counter() - t0,
    )
    provenance.write_json_atomic(os.path.join(args.out, "table1_provenance.json"), prov)
    provenance.write_text_atomic(
        os.path.join(args.out, "table1.md"),
        report.markdown(
            table,
            prov,
            max_steps,
            args.quick,
            kdiff.preset(presets[0], max_steps=max_steps),
            display_path(args.paper_csv),
        ),
    )
    for preset in presets:
        s = report.summarise(table, preset)
        print(
            f"[table1] {preset}: long shorter on {len(s['shorter'])}/{s['rows']}, "
            f"unchanged {len(s['unchanged'])}, longer {len(s['longer'])}",
            flush=True,
        )
    print(f"[table1] wrote {args.out}/table1.csv, table1.md", flush=True)
    return table


if __name__ == "__main__":
    _common.command_line(main, "table1")
