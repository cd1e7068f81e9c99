"""Simulation versus (emulated) robot -> results/sim_vs_robot.*

Section 6 of the paper runs the controllers on a real Khepera II (Fig. 13).
We have no robot; this runs them through the protocol-exact emulator
(:mod:`kdiff.hardware.emulator`, driven by the real-time runner over an
in-process link in lockstep time, :mod:`kdiff.hardware.gap`) at several noise
levels (:func:`kdiff.hardware.emulator.noisy_params`: 0 is the ideal robot
behind the protocol, 1 a realistic Khepera II, 2 a worse one), beside the
ideal simulation (:func:`kdiff.sim.rollout`) of the same configuration:

- **noise**: Table 2's five scenarios and Fig. 13's (start (0, 0) facing +x,
  a 50 mm cube at (250, 0), target (500, 0): the paper gives no coordinates,
  this is experiments/figures.py's choice) with the ``khepera`` preset, at
  ``--levels`` and ``--seeds`` seeds each: path length, minimum clearance,
  arrival, collisions, and the odometry drift against the emulator's true pose.
- **reality gap**: Table 2's scenarios with the default conclusions and the
  per-task optimised ones of results/table2_conclusions.npz (``--methods``;
  more sets with ``--conclusions LABEL=FILE[:KEY]``, KEY may contain
  ``{row}``), in the ideal simulation and on the emulator at ``--gap-level``:
  how much of an optimised gain in path length survives realistic sensing;
  beside them the learned whole controllers (memberships too) that
  experiments/dimension.py writes: ``learned`` from
  results/table2_controllers/khepera_row<N>.npz (the rows it has) and
  ``trained`` from results/trained_controller_khepera.npz (every row), read
  with :func:`kdiff.io.controller.load_controller`; a missing file is named
  in the report and its rows skipped.

Writes results/sim_vs_robot.csv (one row per run; compute step) and, from it,
results/sim_vs_robot.md, sim_vs_robot.png and sim_vs_robot_provenance.json
(report step, ``--report-only`` redoes just that). ``--quick``: two
scenarios, one noisy level, one method.
Usage: ``python -m experiments.sim_vs_robot [--quick] [--out results]``.
"""

from __future__ import annotations

import csv
import os
import time

import numpy as np

import kdiff
from experiments import _common
from kdiff import config as kconfig
from kdiff import paper
from kdiff.cli.args import load_conclusions
from kdiff.hardware import emulator, gap
from kdiff.io import controller as controller_files
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.model.controllers import Conclusions

FIG13 = ("fig13", (0.0, 0.0, 0.0), (500.0, 0.0), (250.0, 0.0))
PRESET = "khepera"
MAX_STEPS = 500
COLUMNS = (
    "study",
    "scenario",
    "conclusions",
    "source",
    "noise_level",
    "seed",
    "reached",
    "collided",
    "steps",
    "path_length_mm",
    "min_clearance_mm",
    "final_distance_mm",
    "odometry_drift_mm",
    "heading_drift_rad",
    "overruns",
)


def table2_scenarios():
    """``(name, start, target, obstacle)`` of the paper's Table 2 rows."""
    return [
        (f"row{r.row}", r.start_mm, r.target_mm, r.obstacle_mm) for r in paper.table2()
    ]


def _scenario(spec, cfg):
    _, start, target, obstacle = spec
    return kdiff.make_scenario(
        start, target, [obstacle], robot_radius_mm=float(cfg.robot.radius_mm)
    )


def _row(study, name, conclusions, source, level, seed, rec):
    return (
        study,
        name,
        conclusions,
        source,
        level,
        seed,
        rec.reached,
        rec.collided,
        rec.steps,
        rec.path_length_mm,
        rec.min_clearance_mm,
        rec.final_distance_mm,
        rec.odometry_drift_mm,
        rec.heading_drift_rad,
        rec.overruns,
    )


def conclusion_sets(args, names):
    """``{label: {row: (avoid, goal) or None}}``; None = the default rules."""
    sets = {"default": {n: None for n in names}}
    path = args.table2_conclusions
    if os.path.exists(path):
        for method in args.methods.split(","):
            found = {}
            for n in names:
                for key in (f"{PRESET}/{n}/{method}", f"{PRESET}/{n}/{method}/seed0"):
                    try:
                        found[n] = load_conclusions(f"{path}:{key}")
                        break
                    except Exception:
                        continue
            if len(found) == len(names):
                sets[method] = found
    for item in args.conclusions:
        label, _, spec = item.partition("=")
        sets[label] = {n: load_conclusions(spec.replace("{row}", n)) for n in names}
    return sets


def learned_controllers(args, names):
    """``({label: {row: config}}, [missing file, ...])``: the whole
    controllers of ``--controllers`` (per row) and ``--trained`` (all rows)
    written into the preset's configuration (:data:`MAX_STEPS`)."""
    cfg = kdiff.preset(PRESET, max_steps=MAX_STEPS)
    found, missing = {}, []
    per_row = {}
    for n in names:
        path = os.path.join(args.controllers, f"{PRESET}_{n}.npz")
        if os.path.exists(path):
            per_row[n] = controller_files.load_controller(path, cfg)
        else:
            missing.append(_common.display_path(path))
    if per_row:
        found["learned"] = per_row
    if os.path.exists(args.trained):
        c = controller_files.load_controller(args.trained, cfg)
        found["trained"] = {n: c for n in names}
    else:
        missing.append(_common.display_path(args.trained))
    return found, missing


def compute(args) -> list:
    cfg = kdiff.preset(PRESET, max_steps=MAX_STEPS)
    specs = table2_scenarios()
    if args.quick:
        specs = specs[:1]
    specs = specs + [FIG13]
    levels = [float(v) for v in args.levels.split(",")]
    rows = []
    for spec in specs:
        sc = _scenario(spec, cfg)
        rows.append(_row("noise", spec[0], "default", "simulation", "", "",
                         gap.simulated_run(cfg, sc)))  # fmt: skip
        for level in levels:
            for seed in range(args.seeds if level > 0 else 1):
                rec = gap.emulated_run(cfg, sc, emulator.noisy_params(level, seed))
                rows.append(
                    _row("noise", spec[0], "default", "emulator", level, seed, rec)
                )
        print(f"[sim_vs_robot] noise: {spec[0]} done", flush=True)
    t2 = [s for s in specs if s[0] != "fig13"]
    names = [s[0] for s in t2]
    sets = conclusion_sets(args, names)
    configs = {
        label: {
            n: cfg if c is None else kconfig.with_conclusions(cfg, Conclusions(*c))
            for n, c in per_row.items()
        }
        for label, per_row in sets.items()
    }
    learned, args.missing = learned_controllers(args, names)
    configs.update(learned)
    for label, per_row in configs.items():
        for spec in t2:
            if spec[0] not in per_row:
                continue
            sc = _scenario(spec, cfg)
            c = per_row[spec[0]]
            rows.append(_row("gap", spec[0], label, "simulation", "", "",
                             gap.simulated_run(c, sc)))  # fmt: skip
            for seed in range(args.seeds):
                params = emulator.noisy_params(args.gap_level, seed)
                rec = gap.emulated_run(c, sc, params)
                rows.append(
                    _row("gap", spec[0], label, "emulator", args.gap_level, seed, rec)
                )
        print(f"[sim_vs_robot] reality gap: {label} done", flush=True)
    return rows


def _read(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _f(r, k):
    return float(r[k])


def _mean(rows, key):
    return float(np.mean([_f(r, key) for r in rows])) if rows else float("nan")


def report(out: str, info: dict) -> str:
    """Markdown and figure from results/sim_vs_robot.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kdiff.viz import plotting

    rows = _read(os.path.join(out, "sim_vs_robot.csv"))
    noise = [r for r in rows if r["study"] == "noise"]
    lines = ["## Simulation versus robot (emulated Khepera II)", ""]
    lines += [
        "The `khepera` preset driven over the serial protocol by the real-time "
        "runner against `kdiff.hardware.emulator` (lockstep clock), beside the "
        "ideal simulation. Noise level 1 is a realistic Khepera II (30 ms "
        "speed lag, 2 % wheel slip, 0.5 tick encoder noise per 10 ms, IR noise "
        "10 counts on a floor of 60, 10 % IR gain spread, 20 ms refresh, "
        "38400 baud); 0 is the ideal robot behind the protocol (8 mm/s speed "
        "units, 0.08 mm ticks, integer IR counts). The runner measures the IR "
        "floor at the start and treats readings within 3 sd of it as nothing "
        "seen. Path length and clearance are the emulator's true ones; drift "
        "is |odometry - true position| at the end. Reached is the runner's "
        "arrival by odometry; the true final error is beside it. "
        f"{info['seeds']} seed(s) per noisy level.",
        "",
        "| scenario | source | noise | reached | collided | path (mm) | "
        "min clearance (mm) | final error (mm) | drift (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    groups = {}
    for r in noise:
        groups.setdefault((r["scenario"], r["source"], r["noise_level"]), []).append(r)
    for (name, source, level), g in groups.items():
        reached = sum(r["reached"] == "true" for r in g)
        collided = sum(r["collided"] == "true" for r in g)
        shown = f"{float(level):g}" if level else "-"
        lines.append(
            f"| {name} | {source} | {shown} | {reached}/{len(g)} | "
            f"{collided}/{len(g)} | {_mean(g, 'path_length_mm'):.1f} | "
            f"{_mean(g, 'min_clearance_mm'):.1f} | "
            f"{_mean(g, 'final_distance_mm'):.1f} | "
            f"{_mean(g, 'odometry_drift_mm'):.1f} |"
        )
    gap_rows = [r for r in rows if r["study"] == "gap"]
    if gap_rows:
        labels = list(dict.fromkeys(r["conclusions"] for r in gap_rows))
        lines += [
            "",
            "### Reality gap of the optimised conclusions",
            "",
            f"Table 2's scenarios (`khepera` preset), noise level "
            f"{info['gap_level']}. Gain: path length saved against the default "
            "rules (same scenario and seed), averaged over the runs where "
            "both arrived without a collision; survived: the emulator's gain "
            "over the simulation's. `learned`: the best whole controller "
            "(memberships too) of results/dimension.md on the rows it trained "
            "for; `trained`: its distribution-trained one, on every row.",
            "",
            "| conclusions | rows | sim reached | sim path (mm) | robot reached | "
            "robot collided | robot path (mm) | sim gain (mm) | robot gain (mm) "
            "| survived |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        missing = info.get("missing_controllers", [])
        if missing:
            named = ", ".join(f"`{p}`" for p in missing)
            lines.insert(-2, f"Not found, their rows skipped: {named}.\n")

        def ok(r):
            return r["reached"] == "true" and r["collided"] == "false"

        def by(label, source):
            return [
                r
                for r in gap_rows
                if r["conclusions"] == label and r["source"] == source
            ]

        def _mm(value):  # no pair arrived without a collision: "-", not nan
            return "-" if np.isnan(value) else f"{value:.1f}"

        def gain(label, source):
            base = {}
            for r in by("default", source):
                base.setdefault(r["scenario"], []).append(r)
            saved = []
            for r in by(label, source):
                b = [x for x in base.get(r["scenario"], []) if x["seed"] == r["seed"]]
                if b and ok(b[0]) and ok(r):
                    saved.append(_f(b[0], "path_length_mm") - _f(r, "path_length_mm"))
            return float(np.mean(saved)) if saved else float("nan")

        for label in labels:
            sim_rows, emu_rows = by(label, "simulation"), by(label, "emulator")
            sim_gain, emu_gain = gain(label, "simulation"), gain(label, "emulator")
            survived = (
                f"{emu_gain / sim_gain:.2f}"
                if label != "default" and abs(sim_gain) > 1e-9
                else "-"
            )
            if label != "default" and np.isnan(emu_gain):
                survived = "0 (no robot run arrived without a collision)"
            rows_of = ",".join(
                n.removeprefix("row")
                for n in dict.fromkeys(r["scenario"] for r in sim_rows)
            )
            lines.append(
                f"| {label} | {rows_of} | {sum(ok(r) for r in sim_rows)}/"
                f"{len(sim_rows)} | "
                f"{_mean(sim_rows, 'path_length_mm'):.1f} | "
                f"{sum(ok(r) for r in emu_rows)}/{len(emu_rows)} | "
                f"{sum(r['collided'] == 'true' for r in emu_rows)}/{len(emu_rows)} "
                f"| {_mean(emu_rows, 'path_length_mm'):.1f} | {_mm(sim_gain)} | "
                f"{_mm(emu_gain)} | {survived} |"
            )
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for name in dict.fromkeys(r["scenario"] for r in noise):
        emu = [r for r in noise if r["scenario"] == name and r["source"] == "emulator"]
        lv = sorted({float(r["noise_level"]) for r in emu})
        drift = [_mean([r for r in emu if _f(r, "noise_level") == v],
                       "odometry_drift_mm") for v in lv]  # fmt: skip
        ax.plot(lv, drift, "o-", label=name)
    ax.set_xlabel("noise level")
    ax.set_ylabel("odometry drift at the end (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    plotting.save_figure(fig, os.path.join(out, "sim_vs_robot.png"))
    lines += [
        "",
        "![odometry drift](sim_vs_robot.png)",
        "",
        f"Compute {info['wall_s']:.1f} s. Provenance: `sim_vs_robot_provenance.json`.",
        "",
    ]
    text = "\n".join(lines)
    provenance.write_text_atomic(os.path.join(out, "sim_vs_robot.md"), text)
    return text


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--levels", default="0,1,2", help="noise levels")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per noisy level")
    parser.add_argument("--gap-level", type=float, default=1.0)
    parser.add_argument("--methods", default="full_horizon_gradient,ga")
    parser.add_argument("--table2-conclusions", default=None)
    parser.add_argument(
        "--conclusions", action="append", default=[], metavar="LABEL=FILE[:KEY]"
    )
    parser.add_argument(
        "--controllers", default=None, help="folder of <preset>_row<N>.npz"
    )
    parser.add_argument("--trained", default=None, help="a controller file")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "seeds")
    if args.table2_conclusions is None:
        args.table2_conclusions = os.path.join(args.out, "table2_conclusions.npz")
    if args.controllers is None:
        args.controllers = os.path.join(args.out, "table2_controllers")
    if args.trained is None:
        args.trained = os.path.join(args.out, f"trained_controller_{PRESET}.npz")
    if args.quick:
        args.levels, args.seeds, args.methods = "1", 1, args.methods.split(",")[0]
    _common.prepare_out(args.out)
    prov_path = os.path.join(args.out, "sim_vs_robot_provenance.json")
    if args.report_only:
        with open(prov_path) as fh:
            import json

            info = json.load(fh)
    else:
        t0 = time.time()
        rows = compute(args)
        write_csv_atomic(
            os.path.join(args.out, "sim_vs_robot.csv"),
            COLUMNS,
            ([csv_cell(v) for v in r] for r in rows),
        )
        info = provenance.provenance(
            preset=PRESET,
            max_steps=MAX_STEPS,
            levels=args.levels,
            seeds=args.seeds,
            gap_level=args.gap_level,
            methods=args.methods,
            extra_conclusions=args.conclusions,
            controllers=_common.display_path(args.controllers),
            trained=_common.display_path(args.trained),
            missing_controllers=args.missing,
            emulator_realistic=emulator.REALISTIC,
            quick=args.quick,
            wall_s=time.time() - t0,
        )
        provenance.write_json_atomic(prov_path, info)
    report(args.out, info)
    print(f"[sim_vs_robot] {info['wall_s']:.1f} s -> {args.out}", flush=True)


if __name__ == "__main__":
    _common.command_line(main, "sim_vs_robot")
