"""Reproduce Table 1: distance with and without the 300 mm sensor -> results/table1.*

Section 4.1 adds an infrared front sensor reaching 300 mm to the Khepera II's
own 50 mm sensors, to see the obstacle earlier, avoid sudden speed changes and
shorten the path; section 5.1 and Table 1 report the distance travelled on six
scenarios with and without it. For each scenario of
experiments/paper/table1_sensor.csv (the paper's inputs and numbers, read at
run time), both presets and both sensors (``"short"``, ``"long"``), this runs
the unoptimised controllers (one ``jax.vmap`` over the six scenarios per
preset x sensor) and writes

- results/table1.csv: one row per scenario x preset x sensor: distance,
  termination, the geometric lower bound (:func:`experiments.table2.lower_bound_mm`,
  point robot for ``paper``, the 35 mm body for ``khepera``), the speed
  smoothness of :mod:`kdiff.smoothness`, and the paper's number;
- results/table1.md: ours beside the paper's, whether the long sensor shortens
  the path on every row (the paper's claim), the duplicated rows 3 and 4;
- results/table1_paths.png: short- versus long-sensor paths, small multiples;
- results/table1_provenance.json.

Usage: ``python -m experiments.table1 [--quick] [--out results]``.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time

import jax
import numpy as np

import kdiff
from experiments.table2 import lower_bound_mm
from kdiff import config as kconfig
from kdiff import plotting, provenance, sensors, smoothness
from kdiff.provenance import csv_cell, write_csv_atomic
from kdiff.scenario import DEFAULT_SIDE_MM, stack

PAPER_CSV = os.path.join(os.path.dirname(__file__), "paper", "table1_sensor.csv")
PAPER_COLUMN = {
    "short": "paper_distance_without_new_sensor_mm",
    "long": "paper_distance_with_new_sensor_mm",
}
SENSOR_COLORS = {"short": "tab:blue", "long": "tab:orange"}
# Distances closer than this (mm) count as "unchanged" in the summary.
SAME_MM = 0.01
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


def load_paper_rows(path: str = PAPER_CSV) -> list[dict]:
    """The paper's Table 1 as dicts: start, target, obstacle, paper_mm per sensor.

    Raises:
        FileNotFoundError: naming the path, when the copy of the table is absent.
        ValueError: when a row is malformed.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"the paper's Table 1 is not at {path} (experiments/paper/ holds the "
            "copies of shared/paper/)"
        )
    with open(path) as fh:
        raw = list(csv.DictReader(fh))
    rows = []
    for i, r in enumerate(raw, 1):
        try:
            rows.append(
                {
                    "row": i,
                    "start": (float(r["start_x_mm"]), float(r["start_y_mm"])),
                    "target": (float(r["target_x_mm"]), float(r["target_y_mm"])),
                    "obstacle": (float(r["obstacle_x_mm"]), float(r["obstacle_y_mm"])),
                    "paper_mm": {s: float(r[c]) for s, c in PAPER_COLUMN.items()},
                }
            )
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path} row {i} is malformed: {error!r}") from None
    if not rows:
        raise ValueError(f"{path} has no rows")
    for r in rows:
        earlier = [
            q["row"]
            for q in rows[: r["row"] - 1]
            if (q["start"], q["target"], q["obstacle"])
            == (r["start"], r["target"], r["obstacle"])
        ]
        r["same_inputs_as_row"] = earlier[0] if earlier else None
    return rows


def run_batch(cfg, scenarios):
    """Rollouts of a stacked batch of scenarios under one config, on the host.

    Returns:
        ``(trajectory, metrics, smoothness, switches)`` with a leading batch
        axis: :func:`kdiff.rollout`'s outputs,
        :func:`kdiff.smoothness.speed_smoothness` and
        :func:`kdiff.smoothness.controller_switches` of each run.
    """

    def one(scenario):
        trajectory, metrics = kdiff.rollout(cfg, scenario)
        smooth = smoothness.speed_smoothness(trajectory, cfg.robot.dt_s)
        return trajectory, metrics, smooth, smoothness.controller_switches(trajectory)

    return jax.device_get(jax.jit(jax.vmap(one))(scenarios))


def simulate(rows, presets, max_steps):
    """All rows x presets x sensors; returns (table rows, runs for the figure)."""
    for r in rows:
        if r["start"] != (0.0, 0.0):
            raise ValueError(
                f"Table 1 row {r['row']} starts at {r['start']}; the lower bound "
                "(experiments.table2.lower_bound_mm) assumes (0, 0)"
            )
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
            traj, metrics, smooth, switches = run_batch(cfg, scenarios)
            print(
                f"[table1] {preset}/{sensor}: {len(rows)} rollouts in "
                f"{time.perf_counter() - t0:.1f} s (compile included)",
                flush=True,
            )
            for i, r in enumerate(rows):
                lb = lower_bound_mm(r["target"], r["obstacle"], radius, tol)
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


def _pairs(table, preset):
    """{row: {sensor: table row}} for one preset, in row order."""
    out: dict[int, dict] = {}
    for r in table:
        if r["preset"] == preset:
            out.setdefault(r["row"], {})[r["sensor"]] = r
    return dict(sorted(out.items()))


def _verdict(delta_mm):
    if delta_mm < -SAME_MM:
        return "shorter"
    if delta_mm > SAME_MM:
        return "longer"
    return "unchanged"


def summarise(table, preset) -> dict:
    """Per preset: which rows the long sensor shortens, with the evidence."""
    counts = {"shorter": [], "unchanged": [], "longer": []}
    failed, paper_shorter = [], []
    for row, p in _pairs(table, preset).items():
        s, lg = p["short"], p["long"]
        counts[_verdict(lg["distance_mm"] - s["distance_mm"])].append(row)
        if not all(q["reached"] and not q["collided"] for q in (s, lg)):
            failed.append(row)
        if lg["paper_mm"] < s["paper_mm"]:
            paper_shorter.append(row)
    n = len(_pairs(table, preset))
    return {
        "rows": n,
        **counts,
        "failed": failed,
        "paper_shorter": paper_shorter,
        "every_row": len(counts["shorter"]) == n and not failed,
    }


def _rows_text(rows):
    return ", ".join(str(r) for r in rows) if rows else "none"


def _on_rows(rows):
    """``"on row 3"`` or ``"on rows 1, 5"``."""
    return f"on row{'s' * (len(rows) > 1)} {_rows_text(rows)}"


def _report(table, prov, max_steps, quick, cfg, paper_csv) -> str:
    presets = list(dict.fromkeys(r["preset"] for r in table))
    lines = ["## Table 1: distance travelled with and without the 300 mm sensor", ""]
    if quick:
        lines += ["**Quick toy-size run: one scenario, one preset.**", ""]
    lines += [
        f"Inputs and the paper's distances come from `{paper_csv}` (the paper's "
        "Table 1). Start (0, 0); the paper does not give the start heading, so "
        "the robot starts **facing the target** (`make_scenario`'s default). "
        f"Obstacle: a {DEFAULT_SIDE_MM:g} mm square; sample period "
        f"T = {float(cfg.robot.dt_s):g} s; goal tolerance "
        f"{float(cfg.sim.goal_tolerance_mm):g} mm; budget {max_steps} steps; the "
        "paper's hard switch between the two controllers; unoptimised rule "
        f"tables. `short`: every sensor reaches {kconfig.SHORT_RANGE_MM:g} mm; "
        f"`long`: the front sensor reaches {kconfig.LONG_RANGE_MM:g} mm (section "
        "4.1). Preset `paper`: the particle robot with three rays at 0 and +-30 "
        "deg from its centre; preset `khepera`: the "
        f"{kconfig.KHEPERA_RADIUS_MM:g} mm body with the eight IR directions on "
        "its rim (the long ray added at the front). `lb` is the shortest "
        "collision-free path for the same clearance (0 for `paper`, "
        f"{kconfig.KHEPERA_RADIUS_MM:g} mm for `khepera`) minus the goal "
        "tolerance; `excess` "
        "is over `lb` (ours / the paper's number against the same bound). "
        "Accelerations are peak and RMS wheel accelerations of the applied "
        "commands, both wheels (`kdiff.smoothness`), mm/s^2; switches: how often "
        "the acting controller changed. Distances in mm.",
        "",
    ]
    for preset in presets:
        pairs = _pairs(table, preset)
        lines += [f"### Preset `{preset}`", ""]
        lines.append(
            "| row | target | obstacle | lb | ours short | ours long | ours long - "
            "short | paper without | paper with | paper with - without | excess % "
            "ours short/long | excess % paper without/with | peak accel short/long "
            "| RMS accel short/long | switches short/long | ok |"
        )
        lines.append("|" + "---|" * 16)
        for row, p in pairs.items():
            s, lg = p["short"], p["long"]
            ok = all(q["reached"] and not q["collided"] for q in (s, lg))
            flag = f" (same inputs as row {s['same_inputs_as_row']})" * bool(
                s["same_inputs_as_row"]
            )
            lines.append(
                f"| {row}{flag} | ({s['target_x_mm']:g}, {s['target_y_mm']:g}) "
                f"| ({s['obstacle_x_mm']:g}, {s['obstacle_y_mm']:g}) "
                f"| {s['lower_bound_mm']:.1f} | {s['distance_mm']:.1f} "
                f"| {lg['distance_mm']:.1f} "
                f"| {lg['distance_mm'] - s['distance_mm']:+.1f} "
                f"| {s['paper_mm']:.1f} | {lg['paper_mm']:.1f} "
                f"| {lg['paper_mm'] - s['paper_mm']:+.1f} "
                f"| {s['excess_pct']:.1f} / {lg['excess_pct']:.1f} "
                f"| {s['paper_excess_pct']:.1f} / {lg['paper_excess_pct']:.1f} "
                f"| {s['peak_accel_mm_s2']:.0f} / {lg['peak_accel_mm_s2']:.0f} "
                f"| {s['rms_accel_mm_s2']:.0f} / {lg['rms_accel_mm_s2']:.0f} "
                f"| {s['controller_switches']} / {lg['controller_switches']} "
                f"| {'yes' if ok else '**no**'} |"
            )
        lines.append("")
        lines += _preset_findings(table, preset)
    lines += _duplicate_rows_text(table, presets)
    lines += [
        "![short vs long sensor paths](table1_paths.png)",
        "",
        "Blue: 50 mm sensors; orange: with the 300 mm front sensor; the thick "
        "translucent stretches are where the avoidance controller acted; dashed: "
        "where the obstacle is within 50 mm, dotted: within 300 mm.",
        "",
        f"Provenance: git {prov['git']['revision']} (dirty={prov['git']['dirty']}), "
        f"jax {prov['jax']}, {prov['device']}.",
        "",
    ]
    return "\n".join(lines)


def _preset_findings(table, preset) -> list[str]:
    summary = summarise(table, preset)
    pairs = _pairs(table, preset)
    n = summary["rows"]
    answer = "**yes**" if summary["every_row"] else "**no**"
    text = [
        f"Does the long sensor shorten the path on every row (`{preset}`)? {answer}: "
        f"shorter on {len(summary['shorter'])} of {n} rows "
        f"({_rows_text(summary['shorter'])}), unchanged on "
        f"{len(summary['unchanged'])} ({_rows_text(summary['unchanged'])}), longer "
        f"on {len(summary['longer'])} ({_rows_text(summary['longer'])}). The paper "
        f"reports it shorter on {len(summary['paper_shorter'])} of {n}."
    ]
    if summary["failed"]:
        text.append(
            f" {_on_rows(summary['failed']).capitalize()} the robot did not reach "
            "the target without collision, so the distances are not comparable."
        )
    # Why a row is unchanged: the avoidance controller either never acted or
    # acted identically, which the recorded avoid steps show.
    quiet = [r for r in summary["unchanged"] if pairs[r]["long"]["avoid_steps"] == 0]
    if quiet:
        text.append(
            f" {_on_rows(quiet).capitalize()} the avoidance controller never acted "
            "with either sensor: facing the target, the robot drives a nearly "
            "straight line that passes the obstacle without any ray (50 mm sides, "
            "300 mm front) reaching it, so both runs are the same path."
        )
    same_acted = [r for r in summary["unchanged"] if r not in quiet]
    blind = [
        r
        for r in same_acted
        if pairs[r]["long"]["front_min_mm"] >= pairs[r]["long"]["front_range_mm"]
    ]
    if blind:
        text.append(
            f" {_on_rows(blind).capitalize()} avoidance acted, but the front input "
            "never read the obstacle even with the 300 mm sensor: only the 50 mm "
            "side sensors saw it, the same in both runs, so the paths agree."
        )
    other = [r for r in same_acted if r not in blind]
    if other:
        text.append(
            f" {_on_rows(other).capitalize()} the long front sensor read the obstacle "
            "(nearest front readings "
            + ", ".join(f"{pairs[r]['long']['front_min_mm']:.0f}" for r in other)
            + " mm) yet the path is unchanged to within 0.01 mm."
        )
    changed = summary["shorter"] + summary["longer"]
    if changed:
        d_peak = [
            pairs[r]["long"]["peak_accel_mm_s2"] - pairs[r]["short"]["peak_accel_mm_s2"]
            for r in changed
        ]
        d_rms = [
            pairs[r]["long"]["rms_accel_mm_s2"] - pairs[r]["short"]["rms_accel_mm_s2"]
            for r in changed
        ]
        more_switches = sum(
            pairs[r]["long"]["controller_switches"]
            > pairs[r]["short"]["controller_switches"]
            for r in changed
        )
        text.append(
            f" Smoothness on the rows where the path changed: the long sensor "
            f"lowers the peak wheel acceleration on {sum(d < 0 for d in d_peak)} of "
            f"{len(changed)} and the RMS acceleration on {sum(d < 0 for d in d_rms)} "
            f"of {len(changed)} (section 4.1 expects both lower), and raises the "
            f"number of controller switches on {more_switches} of {len(changed)}."
        )
        if more_switches:
            text.append(
                " With the paper's hard switch, a long front ray that grazes the "
                "obstacle hands control back and forth (chattering, visible in "
                "figures.md's Fig. 11), each hand-over a jump in the commanded "
                "speeds."
            )
    excess = [pairs[r]["short"]["excess_pct"] for r in pairs]
    paper_excess = [pairs[r]["short"]["paper_excess_pct"] for r in pairs]
    below = [
        r
        for r in pairs
        if min(pairs[r][s]["paper_excess_pct"] for s in kconfig.SENSORS) < 0
    ]
    if below:
        text.append(
            f" {_on_rows(below).capitalize()} a paper distance is below this preset's "
            "lower bound: no robot with this body could travel it, consistent with "
            "the paper simulating a particle (section 4)."
        )
    text.append(
        f" Without the long sensor our paths exceed the lower bound by "
        f"{min(excess):.1f}-{max(excess):.1f} %, the paper's by "
        f"{min(paper_excess):.1f}-{max(paper_excess):.1f} % (against the same "
        f"bound). The paper does not give its start heading, sample period or "
        "rule tables, so absolute distances are not expected to match; what "
        "should transfer is the sign of long - short."
    )
    return ["".join(text), ""]


def _duplicate_rows_text(table, presets) -> list[str]:
    dups = sorted(
        {(r["row"], r["same_inputs_as_row"]) for r in table if r["same_inputs_as_row"]}
    )
    if not dups:
        return []
    out = []
    for row, first in dups:
        identical = all(
            _pairs(table, p)[row][s]["distance_mm"]
            == _pairs(table, p)[first][s]["distance_mm"]
            for p in presets
            for s in kconfig.SENSORS
        )
        a = _pairs(table, presets[0])[first]
        b = _pairs(table, presets[0])[row]
        out.append(
            f"**Rows {first} and {row} of the paper's table have identical inputs** "
            f"but different outputs ({a['short']['paper_mm']:.4f} vs "
            f"{b['short']['paper_mm']:.4f} mm without, {a['long']['paper_mm']:.4f} "
            f"vs {b['long']['paper_mm']:.4f} mm with the new sensor). The paper does "
            "not say what differed (a start heading, sensor noise, a typo in the "
            "inputs?). Our simulation is deterministic, so our rows "
            f"{first} and {row} are "
            + ("identical (bit for bit)" if identical else "**not** identical")
            + f". We keep both rows, compare each with its own paper value, and flag "
            f"row {row} (`same_inputs_as_row` in table1.csv); the summary "
            "counts it as a row of its own, as the paper's claim does."
        )
    return [" ".join(out), ""]


def _figure(path, runs, rows, presets):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(presets),
        len(rows),
        figsize=(2.3 * len(rows) + 0.4, 2.5 * len(presets) + 0.3),
        squeeze=False,
    )
    x_max = max(max(r["target"][0], r["obstacle"][0]) for r in rows) + 60
    y_max = max(max(r["target"][1], r["obstacle"][1]) for r in rows) + 60
    for pi, preset in enumerate(presets):
        for ci, r in enumerate(rows):
            ax = axes[pi, ci]
            panel = []
            for sensor in kconfig.SENSORS:
                traj, scenario = runs[(preset, sensor, r["row"])]
                panel.append((traj, sensor, SENSOR_COLORS[sensor]))
            plotting.plot_path_comparison(
                ax,
                panel,
                scenario,
                sensed_range_mm=kconfig.SHORT_RANGE_MM,
                long_range_mm=kconfig.LONG_RANGE_MM,
            )
            ax.set_title(f"{preset}, row {r['row']}", fontsize=8)
            ax.tick_params(labelsize=6)
            ax.set_xlim(-60, x_max)
            ax.set_ylim(-60, y_max)
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    plotting.save_figure(fig, path, dpi=80)


def _display_path(path: str) -> str:
    """``path`` relative to the repository when inside it, else as given."""
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    full = os.path.abspath(path)
    return os.path.relpath(full, repo) if full.startswith(repo + os.sep) else path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--max-steps", type=int, default=1200)
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--paper-csv", default=PAPER_CSV)
    args = parser.parse_args(argv)
    rows = load_paper_rows(args.paper_csv)
    presets = args.presets.split(",")
    max_steps = args.max_steps
    if args.quick:
        # Row 1 takes about 200 steps: a shorter budget would end in a timeout.
        rows, presets, max_steps = rows[:1], presets[:1], min(max_steps, 400)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    table, runs = simulate(rows, presets, max_steps)
    write_csv_atomic(
        os.path.join(args.out, "table1.csv"),
        COLUMNS,
        ([csv_cell(r[c]) for c in COLUMNS] for r in table),
    )
    _figure(os.path.join(args.out, "table1_paths.png"), runs, rows, presets)
    prov = provenance.provenance(
        max_steps=max_steps,
        presets=presets,
        quick=args.quick,
        paper_csv=_display_path(args.paper_csv),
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
        _report(
            table,
            prov,
            max_steps,
            args.quick,
            kdiff.preset(presets[0], max_steps=max_steps),
            _display_path(args.paper_csv),
        ),
    )
    for preset in presets:
        s = summarise(table, preset)
        print(
            f"[table1] {preset}: long shorter on {len(s['shorter'])}/{s['rows']}, "
            f"unchanged {len(s['unchanged'])}, longer {len(s['longer'])}",
            flush=True,
        )
    print(f"[table1] wrote {args.out}/table1.csv, table1.md", flush=True)
    return table


if __name__ == "__main__":
    main()
