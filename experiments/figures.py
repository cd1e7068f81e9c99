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
  (:mod:`kdiff.smoothness`) with and without the long sensor, for every figure
  scenario and every Table 1 row (paper preset);
- results/figures.md: each figure with what the paper shows and what we get,
  the scenario values we had to choose, and the smoothness table;
- results/figures_provenance.json.

Fig. 12 is Table 2's (experiments/table2.py). Fig. 13 needs no optimised
conclusions: it compares an experiment with a simulation (see ``FIG13``).
Usage: ``python -m experiments.figures [--quick] [--out results]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import NamedTuple

import jax
import numpy as np

import kdiff
from experiments import table1
from experiments.table1 import load_paper_rows
from kdiff import config as kconfig
from kdiff import plotting, provenance, smoothness
from kdiff.provenance import csv_cell, write_csv_atomic
from kdiff.scenario import DEFAULT_SIDE_MM, stack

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
# Fig. 11's scenario is not given; we use Table 1 row 3, whose straight line
# passes through the obstacle's centre, so both sensors can see it.
FIG11_TABLE1_ROW = 3
# Fig. 13: the real robot (a) against the simulation (b). We have no robot; the
# stand-in for (a) is the khepera preset (35 mm body, eight rim-mounted IR
# directions, body collisions) with speed commands quantised to the real
# robot's 8 mm/s, and (b) is the paper preset (the particle of section 4).
FIG13_PRESETS = ("khepera", "paper")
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


def table1_specs(rows) -> list[Spec]:
    """Table 1's scenarios as :class:`Spec` (inputs from the paper's CSV)."""
    return [
        Spec(
            f"table1_row{r['row']}",
            r["start"],
            r["target"],
            (r["obstacle"],),
            f"Table 1 row {r['row']}",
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


def run_batch(cfg, specs):
    """Rollouts, metrics and smoothness of ``specs`` under ``cfg`` (host arrays).

    Returns a dict name -> :class:`Run`.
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

    out = table1.run_batch(cfg, batch)
    batch = jax.device_get(batch)
    return {
        s.name: Run(*jax.tree_util.tree_map(lambda x, i=i: x[i], (*out, batch)))
        for i, s in enumerate(specs)
    }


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


def _outcome(f) -> str:
    ok = "reached the target" if f["reached"] else "**did not reach the target**"
    if f["collided"]:
        ok += ", **collided**"
    text = (
        f"{ok} after {f['distance_mm']:.1f} mm ({f['steps']} steps), closest "
        f"approach {f['min_clearance_mm']:.1f} mm"
    )
    if f["avoid_steps"]:
        wheel = "right" if f["avoid_turn_mm_s"] > 0 else "left"
        way = "left" if f["avoid_turn_mm_s"] > 0 else "right"
        text += (
            f"; the avoidance controller acted for {f['avoid_steps']} steps "
            f"({f['avoid_from_s']:.2f}-{f['avoid_to_s']:.2f} s), on average with "
            f"the {wheel} wheel faster by {abs(f['avoid_turn_mm_s']):.0f} mm/s "
            f"(turning {way})"
        )
    else:
        text += "; the avoidance controller never acted"
    return text


def _pt(p) -> str:
    return "(" + ", ".join(f"{v:g}" for v in p) + ")"


def _title(spec, f, extra=""):
    return (
        f"{extra}start {_pt(spec.start[:2])}, target {_pt(spec.target)}: "
        f"{f['distance_mm']:.1f} mm{'' if f['reached'] else ' (not reached)'}"
    )


def _draw(name, out, specs, runs, dt_s):
    """Write ``results/<name>.png``; returns the markdown section."""
    by = {s.name: s for s in specs}
    long_mm = kconfig.LONG_RANGE_MM
    if name in ("fig07", "fig08", "fig09"):
        spec, run = by[name], runs[("paper", "short")][name]
        f = facts(run, dt_s)
        fig = plotting.trajectory_figure(
            run.trajectory, run.scenario, dt_s, _title(spec, f)
        )
        paper = {
            "fig07": "the robot detects the obstacle and avoids it by acting on "
            "both wheel speeds, which change as it approaches the obstacle",
            "fig08": "the same from start (500, 500) to target (0, 0)",
            "fig09": "the right wheel runs faster than the left while the robot "
            "moves away from the obstacle and on to the target",
        }[name]
        ours = _outcome(f)
        if name == "fig09":
            agree = f["avoid_turn_mm_s"] > 0
            ours += (
                ". This agrees with the paper's right wheel being faster"
                if agree
                else ". The paper's Fig. 9 has the right wheel faster, ours the "
                "left: which way the robot passes depends on the start and target "
                "the paper does not give, and on a near head-on approach our rule "
                "table turns right by default (kdiff/controllers.py)"
            )
        body = [f"Paper: {paper}. Ours (`paper` preset, 50 mm sensors): {ours}."]
        sources = [spec.source]
    elif name == "fig10":
        names = ("fig10a", "fig10b", "fig10c")
        panels, body, sources = [], [], []
        for label, n in zip("abc", names, strict=True):
            run = runs[("paper", "short")][n]
            f = facts(run, dt_s)
            panels.append(
                (run.trajectory, run.scenario, _title(by[n], f, f"({label}) "))
            )
            body.append(f"({label}) {_outcome(f)}.")
            sources.append(f"({label}) {by[n].source}")
        fig = plotting.trajectory_grid(panels, dt_s)
        body.insert(
            0,
            "Paper: a robustness test, the controller reaching the target from "
            "changed start and target positions without touching the obstacle. "
            "Ours:",
        )
    elif name == "fig11":
        n = f"table1_row{FIG11_TABLE1_ROW}"
        spec = by[n]
        panels, fs = [], {}
        for sensor, label in (("short", "dp1"), ("long", "dp2")):
            run = runs[("paper", sensor)][n]
            fs[sensor] = facts(run, dt_s)
            panels.append(
                (
                    run.trajectory,
                    run.scenario,
                    f"{'without' if sensor == 'short' else 'with'} the 300 mm "
                    f"sensor: {label} = {fs[sensor]['distance_mm']:.1f} mm",
                    long_mm if sensor == "long" else None,
                )
            )
        fig = plotting.trajectory_grid(panels, dt_s)
        d1, d2 = fs["short"]["distance_mm"], fs["long"]["distance_mm"]
        body = [
            "Paper: the same scenario without (dp1) and with (dp2) the new sensor; "
            "the distance is 'noticeably reduced' with it. Ours (`paper` preset): "
            f"dp1 = {d1:.1f} mm, dp2 = {d2:.1f} mm ({d2 - d1:+.1f} mm); without: "
            f"{_outcome(fs['short'])}; with: {_outcome(fs['long'])}. The "
            f"controller switched {fs['short']['controller_switches']} times "
            f"without and {fs['long']['controller_switches']} times with the long "
            "sensor; see the smoothness table below."
        ]
        sources = [
            f"the paper does not give Fig. 11's scenario; we use Table 1 row "
            f"{FIG11_TABLE1_ROW} (start {_pt(spec.start)}, target "
            f"{_pt(spec.target)}, obstacle {_pt(spec.obstacles[0])}), whose "
            "straight line passes through the "
            "obstacle's centre"
        ]
    elif name == "fig13":
        spec = by["fig13"]
        panels, fs = [], {}
        for preset, label in zip(FIG13_PRESETS, ("a", "b"), strict=True):
            run = runs[(preset, "short")]["fig13"]
            fs[preset] = facts(run, dt_s)
            radius = kconfig.KHEPERA_RADIUS_MM if preset == "khepera" else 0.0
            who = (
                "Khepera II stand-in (body, IR ring, 8 mm/s)"
                if preset == "khepera"
                else "simulation (particle)"
            )
            panels.append(
                (
                    run.trajectory,
                    run.scenario,
                    f"({label}) {who}: {fs[preset]['distance_mm']:.1f} mm",
                    None,
                    kconfig.SHORT_RANGE_MM + radius,
                )
            )
        fig = plotting.trajectory_grid(panels, dt_s)
        dk, dp = fs["khepera"]["distance_mm"], fs["paper"]["distance_mm"]
        body = [
            "Paper: (a) the real Khepera II detecting and avoiding a wooden cube "
            "placed in front of it, (b) the simulation; the two are said to be "
            "'perfectly and significantly similar'. We have no robot and cannot "
            "reproduce an experiment. Our (a) is the `khepera` preset (35 mm "
            "body, the eight IR directions on its rim, collisions of the body, "
            "speed commands rounded to the real robot's 8 mm/s): "
            f"{_outcome(fs['khepera'])}. Our (b) is the `paper` preset (the "
            f"particle of section 4): {_outcome(fs['paper'])}. The body model "
            f"travels {dk - dp:+.1f} mm ({100 * (dk / dp - 1):+.1f} %) against the "
            "particle: it has to keep its 35 mm radius clear of the cube, and its "
            "rim sensors see the cube 35 mm earlier. The dashed outlines are "
            "where the cube is sensed by the robot centre (50 mm, plus the radius "
            "for rim-mounted sensors). No optimised conclusions are involved."
        ]
        sources = [spec.source]
    else:  # pragma: no cover - names come from ALL_FIGURES
        raise ValueError(f"unknown figure {name!r}")
    png = f"{name}.png"
    plotting.save_figure(fig, os.path.join(out, png), dpi=80)
    number = int(name[3:])
    return "\n".join(
        [
            f"### Fig. {number}",
            "",
            f"![Fig. {number} analogue]({png})",
            "",
            " ".join(body),
            "",
            "Scenario: " + "; ".join(sources) + ".",
            "",
        ]
    )


def _smoothness_rows(specs, runs, dt_s):
    rows = []
    for spec in specs:
        for sensor in kconfig.SENSORS:
            run = runs[("paper", sensor)].get(spec.name)
            if run is None:
                continue
            f = facts(run, dt_s)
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


def _start_s(row) -> float:
    """When avoidance first acted (inf if never)."""
    return np.inf if row["avoid_from_s"] is None else row["avoid_from_s"]


def _smoothness_md(rows) -> list[str]:
    by: dict[str, dict] = {}
    for r in rows:
        by.setdefault(r["scenario"], {})[r["sensor"]] = r
    lines = [
        "### Speed smoothness with and without the long sensor",
        "",
        "Section 4.1 adds the 300 mm sensor to avoid 'sudden speed changes' near "
        "the obstacle. Below, for each scenario (`paper` preset), the peak and "
        "RMS wheel acceleration of the applied commands over both wheels "
        "(`kdiff.smoothness`; backward differences over one sample period; the "
        "start from rest is not modelled and not counted), short / long sensor.",
        "",
        "| scenario | distance short / long (mm) | ok | avoid steps | controller "
        "switches | peak accel (mm/s^2) | RMS accel (mm/s^2) | peak jerk (mm/s^3) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    changed, lower_peak, lower_rms, more_switches, earlier = 0, 0, 0, 0, 0
    for name, p in by.items():
        if set(p) != set(kconfig.SENSORS):
            continue
        s, lg = p["short"], p["long"]
        ok = all(q["reached"] and not q["collided"] for q in (s, lg))
        lines.append(
            f"| {name} | {s['distance_mm']:.1f} / {lg['distance_mm']:.1f} "
            f"| {'yes' if ok else '**no**'} | {s['avoid_steps']} / "
            f"{lg['avoid_steps']} | {s['controller_switches']} / "
            f"{lg['controller_switches']} | {s['peak_accel_mm_s2']:.0f} / "
            f"{lg['peak_accel_mm_s2']:.0f} | {s['rms_accel_mm_s2']:.0f} / "
            f"{lg['rms_accel_mm_s2']:.0f} | {s['peak_jerk_mm_s3']:.0f} / "
            f"{lg['peak_jerk_mm_s3']:.0f} |"
        )
        if abs(lg["distance_mm"] - s["distance_mm"]) > table1.SAME_MM:
            changed += 1
            lower_peak += lg["peak_accel_mm_s2"] < s["peak_accel_mm_s2"]
            lower_rms += lg["rms_accel_mm_s2"] < s["rms_accel_mm_s2"]
            more_switches += lg["controller_switches"] > s["controller_switches"]
            earlier += _start_s(lg) < _start_s(s)
    if not changed:
        verdict = "No scenario here is changed by the long sensor."
    elif lower_peak == changed and lower_rms == changed:
        verdict = "This supports section 4.1's claim on these scenarios."
    else:
        verdict = (
            "So in our model the long sensor does not make the speed profile "
            "smoother in general. It hands control to the avoidance controller "
            f"sooner (on {earlier} of these {changed} scenarios), but with the "
            "paper's hard switch every hand-over is a jump "
            "in the commanded speeds whatever the range, and a long front ray "
            "that grazes the obstacle hands control back and forth: it raises "
            f"the number of switches on {more_switches} of these {changed} "
            "scenarios (the chattering in Fig. 11's speeds). A smooth gate "
            "(`kdiff.preset(..., gate='smooth')`) would be the fix to test; the "
            "paper gives no numbers for this claim."
        )
    lines += [
        "",
        f"On the {changed} scenarios where the long sensor changes the path, it "
        f"lowers the peak wheel acceleration on {lower_peak} and the RMS "
        f"acceleration on {lower_rms}. {verdict}",
        "",
    ]
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--max-steps", type=int, default=600)
    parser.add_argument(
        "--figures", default=None, help=f"comma-separated subset of {ALL_FIGURES}"
    )
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    table1_rows = load_paper_rows()
    if args.figures:
        figures = tuple(args.figures.split(","))
    else:
        figures = QUICK_FIGURES if args.quick else ALL_FIGURES
    unknown = sorted(set(figures) - set(ALL_FIGURES))
    if unknown:
        raise ValueError(f"--figures: unknown {unknown}; choose from {ALL_FIGURES}")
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
    os.makedirs(args.out, exist_ok=True)
    runs = {}
    for sensor in kconfig.SENSORS:
        cfg = _config("paper", sensor, max_steps)
        runs[("paper", sensor)] = run_batch(cfg, specs)
    if "fig13" in figures:
        cfg = _config("khepera", "short", max_steps, quantize=True)
        runs[("khepera", "short")] = run_batch(
            cfg, [s for s in SCENARIOS if s.name == "fig13"]
        )
    dt_s = float(kdiff.preset("paper").robot.dt_s)
    sections = [_draw(name, args.out, specs, runs, dt_s) for name in figures]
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
    lines = ["## Figures 7-11 and 13: obstacle avoidance", ""]
    if args.quick:
        lines += [f"**Quick toy-size run: {', '.join(figures)} only.**", ""]
    lines += [
        f"Unoptimised controllers, the paper's hard switch, T = {dt_s:g} s, "
        f"{DEFAULT_SIDE_MM:g} mm square obstacles, a {max_steps}-step budget; "
        "the robot starts facing the target (the paper never gives the start "
        "heading). In the arena plots the path is blue where the goal-seeking "
        "controller acted and red where the avoidance controller did; the "
        "dashed outline is where the obstacle is within the "
        f"{kconfig.SHORT_RANGE_MM:g} mm sensors' reach, the dotted one the "
        f"{kconfig.LONG_RANGE_MM:g} mm front sensor's. Beneath: the "
        "commanded left (V_G) and right (V_D) wheel speeds, the red band where "
        "avoidance acted. Fig. 12 is in the Table 2 section.",
        "",
        *sections,
        *_smoothness_md(smooth),
        "Data: `figures_smoothness.csv`. Provenance: git "
        f"{prov['git']['revision']} (dirty={prov['git']['dirty']}), jax "
        f"{prov['jax']}, {prov['device']}.",
        "",
    ]
    provenance.write_text_atomic(os.path.join(args.out, "figures.md"), "\n".join(lines))
    print(
        f"[figures] wrote {', '.join(figures)} and figures.md to {args.out} in "
        f"{time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    return smooth


if __name__ == "__main__":
    main()
