"""Fig. 7-11 and 13 analogues and the speed smoothness -> results/fig*.png, figures.md

Section 5.1 shows obstacle avoidance as trajectory plots with the left and
right wheel speeds beneath (Fig. 7-10), the same scenario without and with the
300 mm sensor (Fig. 11), and section 6 the real Khepera II beside the
simulation (Fig. 13). This script redraws each with kdiff's unoptimised
controllers, batching every rollout of one configuration in one ``jax.vmap``:

- results/fig07.png ... fig11.png, fig13.png: arena (obstacle, the region
  where it is sensed, start, target, path; red where the avoidance controller
  acted) over the commanded wheel speeds;
- results/figures_smoothness.csv: distance and speed smoothness
  (:mod:`kdiff.analysis.smoothness`) with and without the long sensor, for every figure
  scenario and every Table 1 row (paper preset);
- results/figures.md: each figure with what the paper shows and what we get,
  the scenario values we had to choose, and the smoothness table;
- results/figures_provenance.json.

Fig. 12 is Table 2's (experiments/table2.py). Fig. 13 needs no optimised
conclusions: it compares an experiment with a simulation (see ``FIG13``).
This script computes and writes the CSV and provenance; its report step
(:mod:`experiments.report.figures`) draws the figures and writes the Markdown.
Usage: ``python -m experiments.figures [--quick] [--out results]``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import NamedTuple

import jax
import numpy as np

import kdiff
from experiments import _common
from experiments._common import rollout_batch
from experiments.report import figures as report
from experiments.report.figures import FIG11_TABLE1_ROW
from kdiff import config as kconfig
from kdiff import paper
from kdiff.analysis import smoothness
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.world.scenario import stack

NUM_SLOTS = 2  # Fig. 10 (c) has two obstacles; every scenario is padded to two.


class Spec(NamedTuple):
    """One scenario: where it comes from and which values we chose."""

    name: str
    start: tuple
    target: tuple
    obstacles: tuple
    source: str  # what the paper gives and what we chose


# The paper's captions give the obstacle (and for Fig. 7, 8 the target and
# start); where a value is missing we put the target so that the obstacle sits
# halfway along the straight start-target line, as it does in Fig. 8 and
# nearly in Fig. 7, so the robot must avoid it.
SCENARIOS = (
    Spec(
        "fig07",
        (0.0, 0.0),
        (150.0, 300.0),
        ((100.0, 200.0),),
        "obstacle (100, 200) and target (150, 300) from the caption; start (0, 0) "
        "is our choice (not given)",
    ),
    Spec(
        "fig08",
        (500.0, 500.0),
        (0.0, 0.0),
        ((200.0, 200.0),),
        "obstacle (200, 200), start (500, 500), target (0, 0), all from the caption",
    ),
    Spec(
        "fig09",
        (0.0, 0.0),
        (400.0, 600.0),
        ((200.0, 300.0),),
        "obstacle (200, 300) from the caption; start (0, 0) and target (400, 600) "
        "are our choice (obstacle halfway along the straight line)",
    ),
    Spec(
        "fig10a",
        (0.0, 0.0),
        (200.0, 200.0),
        ((100.0, 100.0),),
        "obstacle (100, 100) from the caption (a); start (0, 0) and target "
        "(200, 200) are our choice",
    ),
    Spec(
        "fig10b",
        (0.0, 0.0),
        (600.0, 400.0),
        ((300.0, 200.0),),
        "obstacle (300, 200) from the caption (b); start (0, 0) and target "
        "(600, 400) are our choice",
    ),
    Spec(
        "fig10c",
        (0.0, 0.0),
        (600.0, 400.0),
        ((100.0, 100.0), (300.0, 200.0)),
        "both of Fig. 10's obstacles at once (our addition); start (0, 0), target "
        "(600, 400)",
    ),
    Spec(
        "fig13",
        (0.0, 0.0),
        (500.0, 0.0),
        ((250.0, 0.0),),
        "the paper gives no coordinates, only 'a wooden cube placed in front of "
        "it'; our choice: start (0, 0) facing +x, cube at (250, 0), target (500, 0)",
    ),
)
QUICK_FIGURES = ("fig07", "fig11")
ALL_FIGURES = ("fig07", "fig08", "fig09", "fig10", "fig11", "fig13")
SMOOTH_COLUMNS = (
    "scenario",
    "start_x_mm",
    "start_y_mm",
    "target_x_mm",
    "target_y_mm",
    "obstacles",
    "sensor",
    "distance_mm",
    "reached",
    "collided",
    "avoid_steps",
    "peak_accel_mm_s2",
    "rms_accel_mm_s2",
    "peak_jerk_mm_s3",
    "total_variation_mm_s",
    "controller_switches",
)


class Run(NamedTuple):
    """One rollout on the host: its outputs and the scenario it ran."""

    trajectory: kdiff.Trajectory
    metrics: kdiff.Metrics
    smooth: smoothness.Smoothness
    switches: np.ndarray
    scenario: kdiff.Scenario
    facts: dict  # facts(run, dt_s): the plain numbers the report quotes


def table1_specs(rows) -> list[Spec]:
    """Table 1's scenarios (:func:`kdiff.paper.table1`) as :class:`Spec`."""
    return [
        Spec(
            f"table1_row{r.row}",
            r.start_mm,
            r.target_mm,
            (r.obstacle_mm,),
            f"Table 1 row {r.row}",
        )
        for r in rows
    ]


def _config(preset, sensor, max_steps, quantize=False):
    cfg = kdiff.preset(preset, sensor=sensor, max_steps=max_steps)
    if quantize:
        cfg = dataclasses.replace(
            cfg, robot=dataclasses.replace(cfg.robot, quantize=True)
        )
    return cfg


def run_batch(cfg, specs, dt_s):
    """Rollouts, metrics and smoothness of ``specs`` under ``cfg`` (host arrays).

    Returns a dict name -> :class:`Run` (its :func:`facts` taken with ``dt_s``).
    """
    radius = float(cfg.robot.radius_mm)
    batch = stack(
        [
            kdiff.make_scenario(
                s.start,
                s.target,
                s.obstacles,
                num_slots=NUM_SLOTS,
                robot_radius_mm=radius,
            )
            for s in specs
        ]
    )

    out = rollout_batch(cfg, batch)
    batch = jax.device_get(batch)
    runs = {}
    for i, s in enumerate(specs):
        run = Run(*jax.tree_util.tree_map(lambda x, i=i: x[i], (*out, batch)), {})
        runs[s.name] = run._replace(facts=facts(run, dt_s))
    return runs


def facts(run, dt_s) -> dict:
    """Plain numbers about one run, for the text beside its figure."""
    traj, m, smooth, switches = run[:4]
    valid = np.asarray(traj.valid)
    applied = np.asarray(smoothness.applied_mask(traj.valid))
    avoid = (np.asarray(traj.avoid_weight) > 0.5) & applied
    v = np.asarray(traj.wheel_speeds)
    idx = np.flatnonzero(avoid)
    turn = float(np.mean(v[avoid, 1] - v[avoid, 0])) if idx.size else 0.0
    return {
        "distance_mm": float(m.path_length_mm),
        "reached": bool(m.reached),
        "collided": bool(m.collided),
        "steps": int(m.steps),
        "min_clearance_mm": float(m.min_clearance_mm),
        "avoid_steps": int(idx.size),
        "avoid_from_s": float(idx[0] * dt_s) if idx.size else None,
        "avoid_to_s": float((idx[-1] + 1) * dt_s) if idx.size else None,
        # Mean vR - vL while avoiding: > 0 the right wheel is faster (a left turn).
        "avoid_turn_mm_s": turn,
        "peak_accel_mm_s2": float(smooth.peak_accel_mm_s2),
        "rms_accel_mm_s2": float(smooth.rms_accel_mm_s2),
        "peak_jerk_mm_s3": float(smooth.peak_jerk_mm_s3),
        "total_variation_mm_s": float(smooth.total_variation_mm_s),
        "controller_switches": int(switches),
        "valid_rows": int(valid.sum()),
    }


def _smoothness_rows(specs, runs, dt_s):
    rows = []
    for spec in specs:
        for sensor in kconfig.SENSORS:
            run = runs[("paper", sensor)].get(spec.name)
            if run is None:
                continue
            f = run.facts
            rows.append(
                {
                    "scenario": spec.name,
                    "start_x_mm": spec.start[0],
                    "start_y_mm": spec.start[1],
                    "target_x_mm": spec.target[0],
                    "target_y_mm": spec.target[1],
                    "obstacles": ";".join(f"{x:g} {y:g}" for x, y in spec.obstacles),
                    "sensor": sensor,
                    **{k: f[k] for k in SMOOTH_COLUMNS if k in f},
                    "avoid_from_s": f["avoid_from_s"],
                }
            )
    return rows


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--max-steps", type=int, default=600)
    parser.add_argument(
        "--figures", default=None, help=f"comma-separated subset of {ALL_FIGURES}"
    )
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "max_steps")
    t0 = time.perf_counter()
    table1_rows = paper.table1()
    if args.figures:
        figures = tuple(args.figures.split(","))
    else:
        figures = QUICK_FIGURES if args.quick else ALL_FIGURES
    unknown = sorted(set(figures) - set(ALL_FIGURES))
    if unknown:
        raise _common.UsageError(
            f"--figures: unknown {unknown}; choose from {ALL_FIGURES}"
        )
    max_steps = min(args.max_steps, 400) if args.quick else args.max_steps
    t1 = table1_specs(table1_rows)
    fig11 = [s for s in t1 if s.name == f"table1_row{FIG11_TABLE1_ROW}"]
    if args.quick:
        # Toy size: only the scenarios the chosen figures draw.
        wanted = {"fig10": ("fig10a", "fig10b", "fig10c")}
        names = {n for f in figures for n in wanted.get(f, (f,))}
        specs = [s for s in SCENARIOS if s.name in names]
        specs += fig11 if "fig11" in figures else []
    else:
        specs = list(SCENARIOS) + t1
    _common.prepare_out(args.out)
    dt_s = float(kdiff.preset("paper").robot.dt_s)
    runs = {}
    for sensor in kconfig.SENSORS:
        cfg = _config("paper", sensor, max_steps)
        runs[("paper", sensor)] = run_batch(cfg, specs, dt_s)
    if "fig13" in figures:
        cfg = _config("khepera", "short", max_steps, quantize=True)
        runs[("khepera", "short")] = run_batch(
            cfg, [s for s in SCENARIOS if s.name == "fig13"], dt_s
        )
    sections = [report.draw(name, args.out, specs, runs, dt_s) for name in figures]
    smooth = _smoothness_rows(specs, runs, dt_s)
    write_csv_atomic(
        os.path.join(args.out, "figures_smoothness.csv"),
        SMOOTH_COLUMNS,
        ([csv_cell(r[c]) for c in SMOOTH_COLUMNS] for r in smooth),
    )
    prov = provenance.provenance(
        max_steps=max_steps,
        figures=list(figures),
        quick=args.quick,
        scenarios={s.name: s._asdict() for s in specs},
        configs={
            "paper/short": kconfig.to_dict(_config("paper", "short", max_steps)),
            "paper/long": kconfig.to_dict(_config("paper", "long", max_steps)),
            "khepera/short (quantised)": kconfig.to_dict(
                _config("khepera", "short", max_steps, quantize=True)
            ),
        },
        wall_s=time.perf_counter() - t0,
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "figures_provenance.json"), prov
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "figures.md"),
        report.markdown(sections, smooth, prov, figures, max_steps, dt_s, args.quick),
    )
    print(
        f"[figures] wrote {', '.join(figures)} and figures.md to {args.out} in "
        f"{time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    return smooth


if __name__ == "__main__":
    _common.command_line(main, "figures")
