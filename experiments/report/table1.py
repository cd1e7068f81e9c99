"""Report step of experiments/table1.py: Markdown and the path figure.

:func:`markdown` writes results/table1.md (ours beside the paper's distances,
whether the long sensor shortens the path on every row, the duplicated rows 3
and 4), :func:`figure` results/table1_paths.png (short- versus long-sensor
paths, small multiples), from the table rows and runs
``experiments.table1.simulate`` returns; :func:`summarise` is the verdict per
preset.
"""

from __future__ import annotations

from experiments._common import SAME_MM
from kdiff import config as kconfig
from kdiff.viz import plotting
from kdiff.world.scenario import DEFAULT_SIDE_MM

SENSOR_COLORS = {"short": "tab:blue", "long": "tab:orange"}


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


def markdown(table, prov, max_steps, quick, cfg, paper_csv) -> str:
    """results/table1.md."""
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
        "commands, both wheels (`kdiff.analysis.smoothness`), mm/s^2; switches: how "
        "often "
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


def figure(path, runs, rows, presets):
    """results/table1_paths.png: one panel per preset x row, both sensors."""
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
