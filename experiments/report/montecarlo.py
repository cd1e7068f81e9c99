"""Report step of experiments/montecarlo.py: results/montecarlo.md and the figure.

:func:`markdown` turns the per-variant summaries, checks and failure
diagnoses that ``experiments.montecarlo`` computed into the Markdown fragment
(setup, the table with its intervals, what the numbers mean, the replicate
check, the failures and :data:`FAILURE_NOTES`); :func:`failure_figure` draws
the picked failures (classified by :mod:`kdiff.analysis.outcomes`).
"""

from __future__ import annotations

import jax
import numpy as np

from kdiff import config as kconfig
from kdiff.analysis.outcomes import FAILURE_CLASSES, NEAR_TARGET_MM
from kdiff.viz import plotting
from kdiff.world.scenario import Scenario

# Two squares closer than one Khepera II body (70 mm) form a cluster.
CLUSTER_GAP_MM = 2 * kconfig.KHEPERA_RADIUS_MM
# The paper gives no threshold for a "satisfactory" success rate; ours.
SATISFACTORY_SUCCESS = 0.99


def fmt_interval(iv, scale=1.0, digits=2) -> str:
    """``"estimate [lo, hi]"`` of a :class:`kdiff.analysis.stats.Interval`, or "n/a"."""
    if iv is None:
        return "n/a"
    return (
        f"{scale * iv.estimate:.{digits}f} "
        f"[{scale * iv.lo:.{digits}f}, {scale * iv.hi:.{digits}f}]"
    )


def failure_figure(path: str, variants, scenarios: Scenario, picks, trajectories):
    """Plot the picked failures' trajectories (one panel each), atomically."""
    import matplotlib.patches as mpatches
    import matplotlib.pyplot as plt

    cols = min(3, max(1, len(picks)))
    rows = max(1, -(-len(picks) // cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.6 * cols, 3.6 * rows), squeeze=False
    )
    for ax, (v, i, c) in zip(axes.ravel(), picks, strict=False):
        sc = jax.tree_util.tree_map(lambda x, i=i: x[i], scenarios)
        traj = trajectories[(v, i)]
        plotting.plot_trajectory(ax, traj, sc, sensed_range_mm=50.0)
        last = traj.poses[np.flatnonzero(traj.valid)[-1]]
        radius = float(variants[v].config.robot.radius_mm)
        if radius > 0:
            ax.add_patch(
                mpatches.Circle(last[:2], radius, fill=False, color="tab:purple")
            )
        ax.set_title(f"{variants[v].name}: {FAILURE_CLASSES[c]}\n#{i}", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_size(7)
        ax.yaxis.label.set_size(7)
    for ax in axes.ravel()[len(picks) :]:
        ax.axis("off")
    if not picks:
        axes[0, 0].text(0.5, 0.5, "no failures", ha="center", va="center")
    fig.tight_layout()
    plotting.save_figure(fig, path)


def _failure_table(variants, results, gaps, counts):
    lines = [
        "| variant | failures | collision | timeout near target | timeout away "
        f"| with a cluster (gap < {CLUSTER_GAP_MM:g} mm) | with 3 squares |",
        "|---|---|---|---|---|---|---|",
    ]
    cluster_all = np.isfinite(gaps) & (gaps < CLUSTER_GAP_MM)
    for v, r in zip(variants, results, strict=True):
        fail = r["classes"] >= 0
        k = int(fail.sum())
        per = [int(np.sum(r["classes"] == c)) for c in range(len(FAILURE_CLASSES))]

        def share(mask, fail=fail, k=k):
            return "-" if k == 0 else f"{100 * np.sum(mask & fail) / k:.0f} %"

        lines.append(
            f"| {v.name} | {k} | {per[0]} | {per[1]} | {per[2]} "
            f"| {share(cluster_all)} | {share(counts == 3)} |"
        )
    lines.append(
        f"| *all scenarios* | {len(gaps)} | | | | "
        f"{100 * cluster_all.mean():.0f} % | {100 * np.mean(counts == 3):.0f} % |"
    )
    return lines


def _examples_table(variants, results, scenarios, picks, diagnoses):
    lines = [
        "| variant | # | class | start (x, y, heading) | target | squares at "
        "| steps | final distance (mm) | vL, vR over the last 2 s (mm/s) "
        "| final d_g, d_a, d_d (mm) | nearest square at (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    start = np.asarray(scenarios.start)
    target = np.asarray(scenarios.target)
    centers, sides = np.asarray(scenarios.centers), np.asarray(scenarios.sides)
    for v, i, c in picks:
        m, d = results[v]["metrics"], diagnoses[(v, i)]
        squares = ", ".join(
            f"({x:.0f}, {y:.0f})"
            for (x, y), s in zip(centers[i], sides[i], strict=True)
            if s > 0
        )
        vl, vr = d["tail_speeds_mm_s"]
        readings = ", ".join(f"{r:.0f}" for r in d["readings_mm"])
        lines.append(
            f"| {variants[v].name} | {i} | {FAILURE_CLASSES[c]} "
            f"| ({start[i, 0]:.0f}, {start[i, 1]:.0f}, {start[i, 2]:.2f}) "
            f"| ({target[i, 0]:.0f}, {target[i, 1]:.0f}) | {squares} "
            f"| {int(m['steps'][i])} | {m['final_distance_mm'][i]:.1f} "
            f"| {vl:.1f}, {vr:.1f} | {readings} | {d['bearing_deg']:.0f} |"
        )
    return lines


def _pct(iv) -> str:
    return f"{100 * iv.estimate:.2f} % [{100 * iv.lo:.2f}, {100 * iv.hi:.2f}]"


def _meaning(variants, results, gaps) -> list[str]:
    """Plain-language reading of the table, every number taken from it."""
    by_name = {v.name: (v, r["main"]) for v, r in zip(variants, results, strict=True)}
    default = [(v, m) for v, m in by_name.values() if v.conclusions == "default"]
    default_results = [
        (v, r)
        for v, r in zip(variants, results, strict=True)
        if v.conclusions == "default"
    ]
    if not default:
        return []
    worst = min(default, key=lambda vm: vm[1]["success"].lo)
    fails = np.stack([r["classes"] >= 0 for v, r in default_results])
    any_fail = fails.any(axis=0)
    cluster = np.isfinite(gaps) & (gaps < CLUSTER_GAP_MM)
    thr = SATISFACTORY_SUCCESS
    groups = (
        ("holds (whole interval above it) for", lambda iv: iv.lo >= thr),
        ("fails (whole interval below it) for", lambda iv: iv.hi < thr),
        ("is undecided at this sample size for", lambda iv: iv.lo < thr <= iv.hi),
    )
    verdict = "; ".join(
        f"{label} {', '.join(names)}"
        for label, test in groups
        if (names := [v.name for v, m in default if test(m["success"])])
    )
    lines = ["**What it means.**", ""]
    lines.append(
        "- *Success rate.* With their default rule bases the controllers reach "
        "the target in "
        + ", ".join(f"{v.name} {_pct(m['success'])}" for v, m in default)
        + " of the tasks; the lowest lower bound is "
        f"{100 * worst[1]['success'].lo:.2f} % ({worst[0].name}). Taking "
        f'{100 * SATISFACTORY_SUCCESS:g} % as "satisfactory" (the paper '
        f"gives no threshold), the abstract's claim {verdict}."
        + (
            f" Of the tasks that fail for at least one of these variants, "
            f"{100 * cluster[any_fail].mean():.0f} % hold a cluster, against "
            f"{100 * cluster.mean():.0f} % of all tasks."
            if any_fail.any()
            else ""
        )
    )
    speeds = [(v, m) for v, m in default if m["speed"] is not None]
    if speeds:
        cfg = speeds[0][0].config
        # The goal controller's cruise speed: its largest forward conclusion.
        cruise = float(np.max(np.mean(np.asarray(cfg.controller.goal.conclusions), 1)))
        lo = min(m["speed"].estimate for _, m in speeds)
        hi = max(m["speed"].estimate for _, m in speeds)
        lines.append(
            f"- *Average speed.* Successful runs average {lo:.1f}-{hi:.1f} mm/s "
            f"(intervals in the table), {100 * lo / cruise:.0f}-"
            f"{100 * hi / cruise:.0f} % of the goal controller's cruise speed "
            f"of {cruise:.0f} mm/s: it slows down near the target, turns almost "
            "in place when it starts facing away, and slows in front of "
            'squares. The paper does not say what a "good" average speed is; '
            "this is the number behind the claim."
        )
    for preset_name in kconfig.PRESETS:
        pair = [by_name.get(f"{preset_name}/{s}") for s in kconfig.SENSORS]
        if None in pair or pair[0][1]["excess"] is None or pair[1][1]["excess"] is None:
            continue
        (_, short), (_, long) = pair
        lines.append(
            f"- *Long-range sensor, {preset_name}.* Success {_pct(short['success'])}"
            f" (short) vs {_pct(long['success'])} (long); path excess "
            f"{fmt_interval(short['excess'])} vs {fmt_interval(long['excess'])} %. "
            "The paper added the 300 mm sensor for smoother, more optimal "
            "paths; read the two rows side by side to see whether that shows "
            "up over many tasks (the tasks are the same for both)."
        )
    excess = [(v, m) for v, m in default if m["excess"] is not None]
    if excess:
        lines.append(
            "- *Path excess.* Over the shortest collision-free path for the same "
            "body: "
            + ", ".join(f"{v.name} {m['excess'].estimate:.1f} %" for v, m in excess)
            + ". For the Khepera body the bound hugs the squares with the 35 mm "
            "body touching them, while the rim sensors start avoiding at 50 mm, "
            "so its excess is larger than the particle's."
        )
    for v, m in by_name.values():
        if v.conclusions == "default":
            continue
        base = by_name.get(f"{v.config.preset}/{v.config.sensor}")
        if base is None:
            continue
        lines.append(
            f"- *Optimised conclusions, {v.config.preset}.* Success "
            f"{_pct(m['success'])} vs {_pct(base[1]['success'])} with the "
            f"default rule base; collisions {_pct(m['collision'])} vs "
            f"{_pct(base[1]['collision'])}."
        )
    return [*lines, ""]


def _load(prov) -> str:
    load = prov.get("load_average")
    return "n/a" if load is None else "/".join(f"{x:.1f}" for x in load)


def _agreement_section(args, variants, results) -> list[str]:
    checks = [
        (v, r, label, iv)
        for v, r in zip(variants, results, strict=True)
        for label, iv in r["checks"]
    ]
    agree = sum(iv.contains(0.0) for *_, iv in checks)

    def parts(r, label):
        key = label.split()[0] if "rate" in label else "speed"
        scale, unit = (1.0, "") if key == "speed" else (100.0, " %")
        return r["main"][key], r["replicate"][key], scale, unit

    def overlap(r, label):
        m, rep, *_ = parts(r, label)
        return m.lo <= rep.hi and rep.lo <= m.hi

    overlaps = sum(overlap(r, label) for _, r, label, _ in checks)
    lines = [
        "### Independent re-run",
        "",
        f"A replicate of {args.replicate_n} tasks from an independent key (split "
        f"from seed {args.seed}) ran in the same batches. Two criteria: the "
        "strict one, a 95 % interval for main - replicate (Newcombe's hybrid "
        "score interval for rates, Welch's normal interval for the speed) that "
        "contains 0, and the looser one, the two 95 % intervals overlap. "
        f"**{agree} of {len(checks)} strict checks agree; the intervals overlap "
        f"in {overlaps} of {len(checks)}.**",
        "",
        "| variant | quantity | main | replicate | difference [95 %] | strict "
        "| overlap |",
        "|---|---|---|---|---|---|---|",
    ]
    for v, r, label, iv in checks:
        m, rep, scale, unit = parts(r, label)
        lines.append(
            f"| {v.name} | {label} | {fmt_interval(m, scale)}{unit} "
            f"| {fmt_interval(rep, scale)}{unit} | {fmt_interval(iv, scale)}{unit} "
            f"| {'yes' if iv.contains(0.0) else '**no**'} "
            f"| {'yes' if overlap(r, label) else '**no**'} |"
        )
    lines.append("")
    failed = [(v, r, label) for v, r, label, iv in checks if not iv.contains(0.0)]
    if failed:
        counts = "; ".join(
            f"{v.name} {label}: {r['main'][label.split()[0] + '_count']}/"
            f"{r['main']['n']} vs {r['replicate'][label.split()[0] + '_count']}/"
            f"{r['replicate']['n']}"
            if "rate" in label
            else f"{v.name} {label}"
            for v, r, label in failed
        )
        lines += [
            f"Strict disagreements ({counts}). How to read them: at 95 % one "
            "independent check in 20 fails by chance alone, but these checks "
            "are not independent. A variant's three rates sum to 1 (with no "
            "collisions, success and timeout are the same check twice), and "
            "all variants run the same tasks, so a replicate that happens to "
            "hold more hard tasks (clusters) shows up in several variants at "
            "once. Rare events are the fragile case: a rate made of a handful "
            "of failures has a wide relative uncertainty, and its Wilson "
            "interval is only approximately 95 % at such counts.",
            "",
        ]
    return lines


def markdown(
    args, variants, results, notes, scenarios, gaps, picks, diagnoses, timings, prov
) -> str:
    """The markdown fragment: setup, table, agreement check, failures.

    ``gaps`` is the smallest gap between two squares of each scenario (mm).
    """
    dt = float(variants[0].config.robot.dt_s)
    budget_s = args.max_steps * dt
    lines = ["## Monte-Carlo: success rate and average speed", ""]
    if args.quick:
        lines += ["**QUICK toy-size run: the numbers below are not results.**", ""]
    lines += [
        'The abstract claims "a good average speed and a satisfactory '
        'target-reaching success rate" without numbers. Here both are '
        f"measured on {args.n} random tasks (`kdiff.world.random_scenarios`, "
        f"seed {args.seed}): start and target uniform in a 600 mm square arena "
        "and at least 200 mm apart, a uniform random start heading (the robot "
        "may start facing away), and 1-3 squares of 50 mm centred at 20-80 % of "
        "the straight line with a N(0, 25 mm) sideways offset, so most tasks "
        "put an obstacle on or near the direct route; squares may overlap. "
        f"Every variant runs the same tasks (drawn clear of the 35 mm body) as "
        f"one jitted, vmapped batch, with a budget of {args.max_steps} steps "
        f"({budget_s:g} s at T = {dt:g} s; a straight crossing of the arena at "
        "the 120 mm/s cruise speed takes about 7 s).",
        "",
        "Success: the target was reached (within the 2 mm tolerance) without "
        "touching a square; collision: the body touched a square (checked at "
        "the sampled poses); timeout: neither within the budget. Mean speed: "
        "path length / time to target over the successful runs (the goal "
        "controller slows down within about 100 mm of the target, so this is "
        "well below the cruise speed). Path excess: path length over the "
        "shortest collision-free path for the same body (`kdiff.analysis.lower_bound`, "
        "minus the goal tolerance), in %, over the successful runs among the "
        f"first {args.lb_subsample} tasks (a uniform subsample: the tasks are "
        "i.i.d.; one visibility-graph solve costs milliseconds, 10 000 per "
        "clearance would dominate the run). Brackets: 95 % intervals; "
        "Wilson score for rates, normal for the speed, percentile bootstrap "
        "(2000 resamples, explicit key) for the excess.",
        "",
        "| variant | conclusions | success % | collision % | timeout % "
        "| mean speed (mm/s) | path excess % (n) | median excess % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v, r in zip(variants, results, strict=True):
        m = r["main"]
        ex = m["excess"]
        med = "n/a" if m["median_excess"] is None else f"{m['median_excess']:.2f}"
        lines.append(
            f"| {v.name} | {v.conclusions} | {fmt_interval(m['success'], 100)} "
            f"| {fmt_interval(m['collision'], 100)} "
            f"| {fmt_interval(m['timeout'], 100)} "
            f"| {fmt_interval(m['speed'], 1, 1)} "
            f"| {fmt_interval(ex)} ({0 if ex is None else ex.n}) "
            f"| {med} |"
        )
    lines.append("")
    lines += _meaning(variants, results, gaps)
    if notes:
        lines += [
            "Optimised variants skipped: " + "; ".join(notes) + ".",
            "",
        ]
    if any(v.conclusions != "default" for v in variants):
        lines += [
            "The optimised conclusions were fitted by experiments/table2.py to "
            "ONE task (Table 2's row 1, start facing the target); here they are "
            "tested on tasks they were not fitted to, so this row measures how "
            "well a single-scenario optimisation generalises.",
            "",
        ]
    negative = [
        (v.name, r["main"]["min_excess"])
        for v, r in zip(variants, results, strict=True)
        if r["main"]["min_excess"] is not None and r["main"]["min_excess"] < 0
    ]
    if negative:
        lines += [
            "Some paths come out shorter than the lower bound ("
            + ", ".join(f"{n}: min {e:.2f} %" for n, e in negative)
            + "): collisions are checked at the sampled poses only, so a "
            "chord between two samples may cut a corner of a square.",
            "",
        ]

    lines += _agreement_section(args, variants, results)
    counts = np.sum(np.asarray(scenarios.sides) > 0, axis=1)
    lines += [
        "### Failures",
        "",
        "Failure classes: collision; timeout ending within "
        f"{NEAR_TARGET_MM:g} mm of the target (it arrived too late or is "
        "circling it); timeout elsewhere. A *cluster* is two squares less "
        "than one Khepera body "
        f"({CLUSTER_GAP_MM:g} mm) apart or overlapping; the last row gives how "
        "common clusters and three-square tasks are among all tasks.",
        "",
        *_failure_table(variants, results, gaps, counts),
        "",
    ]
    if picks:
        lines += [
            "One example of each failure mode (for every variant and class "
            "that occurred, its first case), plotted below (blue: goal "
            "controller; red: avoidance controller; dashed: 50 mm around each "
            "square; purple circle: the body at the end). The diagnostic "
            "columns: the mean commanded wheel speeds over the last 2 s, the "
            "controller inputs at the end, and the bearing of the nearest "
            "square from the heading (positive to the left; at a collision, "
            "where the body was touched).",
            "",
            *_examples_table(variants, results, scenarios, picks, diagnoses),
            "",
            "![failure cases](montecarlo_failures.png)",
            "",
            *FAILURE_NOTES,
            "",
        ]
    else:
        lines += ["No failures in any variant.", ""]
    lines += [
        "Timing: "
        + ", ".join(f"{k} {t:.1f} s" for k, t in timings.items())
        + f" (backend {prov['backend']}, {prov['cpu_count']} CPUs, load average "
        f"{_load(prov)} over 1/5/15 min at the end; above the CPU count, other "
        "jobs shared the machine and the times are inflated).",
        "",
        f"Provenance: git {prov['git']['revision']} (dirty={prov['git']['dirty']}), "
        f"jax {prov['jax']}, {prov['device']}, seed {args.seed}; "
        "montecarlo_provenance.json has every config.",
        "",
    ]
    return "\n".join(lines)


# What we saw when we inspected every failure of the four default variants
# in the full run (seed 0). Qualitative on purpose: the counts and the
# diagnostics in the tables are recomputed on every run.
FAILURE_NOTES = (
    "What the failures look like (we inspected every failure of the four "
    "default variants in the full run, seed 0; the tables above carry the "
    "numbers):",
    "",
    "- **Khepera body, collision in a narrow passage** (most collisions with "
    "the long sensor). The 70 mm body is steered between two squares whose gap "
    "is about its own width (the cluster column): both side inputs read near, "
    "the long front ray sees nothing, and the body touches a corner to its "
    "front-right or front-left (the bearing column), in a direction between "
    "the discrete rays of the IR beams (three rays 15 deg apart per beam). A "
    "corner that slips between two rays is never seen.",
    "- **Khepera body, head-on creep** (most of the short sensor's collisions). "
    "The "
    "front input falls to 0 mm while the robot still moves forward at a few "
    "mm/s, usually in the concave corner of two overlapping or nearly "
    "touching squares. With Gaussian sets the 'medium' front set keeps a "
    "membership of exp(-2) at 0 mm, so the Takagi-Sugeno blend never commands "
    "exactly zero forward speed, and the body creeps into the face.",
    "- **Particle robot, stalled in a pocket** (the paper preset's timeouts, "
    "mostly with the long sensor). The robot ends pressed into the pocket in "
    "front of two squares with all three inputs near; forward speed and turn "
    "nearly cancel and it crawls at a few mm/s, sometimes chattering as a "
    "side ray flickers between hit and miss, until the budget runs out. With "
    "the 300 mm sensor the front sets are scaled to 300 mm, so a face a few mm "
    "away is fully 'near' with almost no 'medium' (forward) share; we think "
    "this is why the long sensor stalls more often than the short one.",
    "- **Khepera body, circling** (timeouts elsewhere). A few runs end in a "
    "loop of a few centimetres next to a cluster, one wheel fast and the "
    "other near zero (the speed column): the goal controller turns it back "
    "towards the squares, the avoidance controller turns it away again, and "
    "the hard switch between them makes this a limit cycle.",
    "- **Late arrival** (timeouts near the target). Rare: a run that started "
    "facing away, went slowly round a cluster and was a few mm short of the "
    "target when the budget ran out; not a navigation failure as such.",
)
