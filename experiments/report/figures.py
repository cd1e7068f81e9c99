"""Report step of experiments/figures.py: the figures and results/figures.md.

:func:`draw` writes one Fig. 7-11 / 13 analogue (results/figNN.png) and
returns its Markdown section (what the paper shows, what we get, the scenario
values we chose); :func:`markdown` assembles results/figures.md with the
smoothness table. Both read the runs ``experiments.figures.run_batch``
returned (their ``facts`` already taken); nothing here simulates.
"""

from __future__ import annotations

import os

import numpy as np

from experiments._common import SAME_MM
from kdiff import config as kconfig
from kdiff.viz import plotting
from kdiff.world.scenario import DEFAULT_SIDE_MM

# Fig. 11's scenario is not given; we use Table 1 row 3, whose straight line
# passes through the obstacle's centre, so both sensors can see it.
FIG11_TABLE1_ROW = 3
# Fig. 13: the real robot (a) against the simulation (b). We have no robot; the
# stand-in for (a) is the khepera preset (35 mm body, eight rim-mounted IR
# directions, body collisions) with speed commands quantised to the real
# robot's 8 mm/s, and (b) is the paper preset (the particle of section 4).
FIG13_PRESETS = ("khepera", "paper")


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


def draw(name, out, specs, runs, dt_s):
    """Write ``results/<name>.png``; returns its Markdown section."""
    by = {s.name: s for s in specs}
    long_mm = kconfig.LONG_RANGE_MM
    if name in ("fig07", "fig08", "fig09"):
        spec, run = by[name], runs[("paper", "short")][name]
        f = run.facts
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
            f = run.facts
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
            fs[sensor] = run.facts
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
            fs[preset] = run.facts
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
        "(`kdiff.analysis.smoothness`; backward differences over one sample period; "
        "the "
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
        if abs(lg["distance_mm"] - s["distance_mm"]) > SAME_MM:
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


def markdown(sections, smooth, prov, figures, max_steps, dt_s, quick) -> str:
    """results/figures.md: the figure sections, then the smoothness table."""
    lines = ["## Figures 7-11 and 13: obstacle avoidance", ""]
    if quick:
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
    return "\n".join(lines)
