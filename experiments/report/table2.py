"""Report step of experiments/table2.py: Markdown and figures.

:func:`markdown` writes results/table2.md: Table 2 beside the paper's numbers
and the geometric lower bound, the paper's claims row by row, the fair
comparison (median over seeds at equal robot-step budgets and at the GA's
wall time, with a bootstrap interval of the paired difference against the GA),
the targets for the gradient methods, the long budget (:func:`long_budget`) and how the
gradient method was chosen;
:func:`convergence_figure` results/table2_convergence.png (one panel per row
and preset), :func:`path_figure` results/table2_fig12.png. Inputs are the
table rows, the histories and the protocol records that
``experiments.table2`` computes.
"""

from __future__ import annotations

import numpy as np

from kdiff.viz import plotting

# Colours of the convergence grid.
COLORS = {
    "ga": "tab:orange",
    "batched_gradient": "tab:blue",
    "memetic_gradient": "tab:purple",
    "gradient_ga": "tab:red",
    "warm_gradient_ga": "tab:brown",
    "full_horizon": "tab:green",
}


def _fmt_interval(iv) -> str:
    if not np.all(np.isfinite(iv)):
        return "n/a"  # fewer than two seeds with a finite cost in both
    return f"{iv[0]:+.2f} [{iv[1]:+.2f}, {iv[2]:+.2f}]"


def protocol_table(protocol) -> list[str]:
    """Median best cost per method and budget, and the paired difference
    against the GA."""
    lines = [
        "| preset | row | method | budget | GA median | method median "
        "| paired diff vs GA, mean [95% bootstrap] | full-horizon |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in protocol:
        fh = "" if not np.isfinite(r["full_horizon"]) else f"{r['full_horizon']:.2f}"
        lines.append(
            f"| {r['preset']} | {r['row']} | {r['method']} | {r['budget']} "
            f"| {r['ga_median']:.2f} | {r['gradient_median']:.2f} "
            f"| {_fmt_interval(r['difference'])} | {fh} |"
        )
    return lines


def _at(protocol, method, budget) -> list[dict]:
    return [r for r in protocol if r["method"] == method and r["budget"] == budget]


def targets(table, protocol, gradient_name, largest_budget) -> list[str]:
    """The Table 2 targets for one gradient method, with the numbers."""
    at_max = _at(protocol, gradient_name, str(largest_budget))
    wins = sum(r["gradient_median"] <= r["ga_median"] for r in at_max)
    lines = [
        f"- Median final cost at or below the GA's at equal robot-step budget "
        f"({largest_budget}): {gradient_name} on **{wins} of {len(at_max)}** rows "
        "(target >= 9 of 10)."
    ]
    by = {
        (r["preset"], r["target_x_mm"], r["target_y_mm"], r["method"]): r for r in table
    }
    paper = [r for k, r in by.items() if k[0] == "paper" and k[3] == gradient_name]
    if paper:
        worst = max(r["excess_pct"] for r in paper)
        within = sum(r["excess_pct"] <= 0.5 for r in paper)
        lines.append(
            f"- `paper` preset, {gradient_name} within 0.5% of the lower bound "
            f"(mean over seeds): **{within} of {len(paper)}** rows, worst "
            f"{worst:.2f}% (target: every row)."
        )
    kh = [
        (r, by[("khepera", r["target_x_mm"], r["target_y_mm"], "ga")])
        for k, r in by.items()
        if k[0] == "khepera" and k[3] == gradient_name
    ]
    if kh:
        ok = sum(g["excess_pct"] <= ga["excess_pct"] for g, ga in kh)
        gaps = ", ".join(f"{g['excess_pct'] - ga['excess_pct']:+.2f}" for g, ga in kh)
        lines.append(
            f"- `khepera`, {gradient_name}'s excess at or below the GA's: "
            f"**{ok} of {len(kh)}** rows (target: every row); excess minus the "
            f"GA's, points: {gaps}."
        )
    return lines


def best_method(protocol, gradient_names, largest_budget) -> str:
    """The gradient method at or below the GA's median on the most rows at the
    largest budget (ties: the lower sum of paired differences)."""

    def score(name):
        rows = _at(protocol, name, str(largest_budget))
        wins = sum(r["gradient_median"] <= r["ga_median"] for r in rows)
        return (-wins, float(np.nansum([r["difference"][0] for r in rows])))

    return min(gradient_names, key=score)


def control_lines(protocol, name, control, largest_budget) -> list[str]:
    """What the gradient adds: ``name`` against its random-direction control,
    row by row at the largest budget (nothing when either is missing)."""
    ours = {
        (r["preset"], r["row"]): r for r in _at(protocol, name, str(largest_budget))
    }
    ctrl = _at(protocol, control, str(largest_budget))
    if not ours or not ctrl:
        return []
    wins = sum(r["gradient_median"] <= r["ga_median"] for r in ctrl)
    better = sum(
        ours[(r["preset"], r["row"])]["gradient_median"] <= r["gradient_median"]
        for r in ctrl
    )
    return [
        "",
        f"**What the gradient adds.** The control `{control}` (the line search "
        f"along a random direction) has a median cost at or below the GA's on "
        f"{wins} of {len(ctrl)} rows; `{name}` is at or below its control's "
        f"median on {better} of {len(ctrl)}. Where the two tie, the gain over "
        "the GA is the line search's local steps around the best individual, "
        "not the gradient's direction.",
    ]


def verdict(protocol, gradient_name, largest_budget) -> str:
    """The paper's claim (the gradient beats the GA on every row), restated."""
    at_max = _at(protocol, gradient_name, str(largest_budget))
    wall = _at(protocol, gradient_name, "wall=GA")
    wins = sum(r["gradient_median"] <= r["ga_median"] for r in at_max)
    sure = sum(r["difference"][2] < 0 for r in at_max)
    wins_wall = sum(r["gradient_median"] <= r["ga_median"] for r in wall)
    n = len(at_max)
    holds = "holds" if wins == n else "does not hold"
    return (
        f"**Verdict on the paper's claim** (the gradient method beats the GA on "
        f"every row): at equal robot-steps ({largest_budget}) the best gradient "
        f"method, {gradient_name}, has a median cost at or below the GA's on "
        f"{wins} of {n} rows ({sure} with the whole paired 95% interval below "
        f"zero), and on {wins_wall} of {len(wall)} rows at the GA's wall time: "
        f"the claim {holds} for us at equal budget. (The paper gives neither "
        "its GA's settings nor its budget; our GA keeps "
        "`kdiff.optim.genetic.default_ga_params`.)"
    )


def long_budget(long, largest_budget) -> list[str]:
    """The long-budget section: the best gradient method of Table 2's budget
    and the GA, both run again to the GA's ``--long-generations`` budget, and
    whether 0.5% above the lower bound is reached by it, by the GA, or by any
    of their runs (on the best evaluated cost, which is the path length plus
    non-negative penalties, so its excess never understates the path's)."""
    if not long:
        return []
    budget = long[0]["budget"]
    lines = [
        "",
        f"### The long budget ({budget} robot-steps)",
        "",
        f"The GA (same settings, more generations) and the best gradient "
        f"method above, again with the same seeds, each to {budget} "
        f"robot-steps ({budget / largest_budget:.1f}x the budget above): does "
        "the gradient's lead at Table 2's budget last, and is 0.5% above the "
        "lower bound within reach? Costs are the best evaluated "
        "costs (mm, median over seeds); excess is over `lb`; `best found` is "
        "the lowest cost of any seed of the GA or the method. The cost is the "
        "path length plus non-negative penalties (none on an arrival that keeps "
        "the clearance margin of `kdiff.optim.objective.ObjectiveWeights`, 1 mm), so "
        "its excess never understates the path's.",
        "",
        "| preset | row | method | GA median | method median "
        "| paired diff vs GA, mean [95% bootstrap] | GA excess % "
        "| method excess % | best found excess % |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in long:
        lines.append(
            f"| {r['preset']} | {r['row']} | {r['method']} | {r['ga_median']:.2f} "
            f"| {r['gradient_median']:.2f} | {_fmt_interval(r['difference'])} "
            f"| {r['ga_excess_pct']:.2f} | {r['gradient_excess_pct']:.2f} "
            f"| {r['best_found_excess_pct']:.2f} |"
        )
    lines.append("")
    for name in dict.fromkeys(r["method"] for r in long):
        rows = [r for r in long if r["method"] == name]
        wins = sum(r["gradient_median"] <= r["ga_median"] for r in rows)
        sure = sum(r["difference"][2] < 0 for r in rows)
        worse = sum(r["difference"][1] > 0 for r in rows)
        paper = [r for r in rows if r["preset"] == "paper"]
        within = sum(r["gradient_excess_pct"] <= 0.5 for r in paper)
        ga_within = sum(r["ga_excess_pct"] <= 0.5 for r in paper)
        found = sum(r["best_found_excess_pct"] <= 0.5 for r in paper)
        line = (
            f"- {name}: median cost at or below the GA's on **{wins} of "
            f"{len(rows)}** rows ({sure} with the whole paired interval below "
            f"zero, {worse} with it above)"
        )
        if paper:
            worst = np.nanmax([r["gradient_excess_pct"] for r in paper])
            line += (
                f"; `paper` rows within 0.5%: {within} of {len(paper)} (worst "
                f"{worst:.2f}%), the GA's {ga_within}, the best found by either "
                f"{found}"
            )
        lines.append(line + ".")
    return lines


def markdown(
    table,
    protocol,
    tuning,
    chosen,
    budgets,
    largest_budget,
    prov,
    gradient_names,
    long=(),
) -> str:
    """results/table2.md from the experiment's rows, protocol and tuning
    (``long``: the long-budget records, :func:`long_budget`)."""
    seeded = ", ".join(f"`{g}`" for g in ("ga", *gradient_names))
    lines = ["## Table 2: distances with and without optimisation", ""]
    lines += [
        "Start (0, 0), start heading facing the target (the paper does not give "
        "it), obstacle side 50 mm. Distances in mm; `lb` is the shortest "
        "collision-free path for the same clearance (point robot for `paper`, "
        "35 mm body for `khepera`) minus the 2 mm goal tolerance; excess is over "
        f"`lb`. Seeded methods ({seeded}): mean +- std over seeds of the "
        "distance; the "
        "excess is that of the mean. Every distance is a re-simulation of the "
        "optimised conclusions with the paper's hard switch; `ok` means every "
        "seed reached the target without collision.",
        "",
    ]
    for preset in sorted({r["preset"] for r in table}):
        lines += [f"### Preset `{preset}`", ""]
        lines.append(
            "| target | obstacle | lb | method | ours | excess % | ok | robot-steps "
            "| paper |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for r in (r for r in table if r["preset"] == preset):
            dist = f"{r['distance_mm']:.1f}"
            if r["seeds"] > 1:
                dist += f" +- {r['distance_std_mm']:.1f}"
            ok = "yes" if r["reached"] and not r["collided"] else "**no**"
            lines.append(
                f"| ({r['target_x_mm']:g}, {r['target_y_mm']:g}) "
                f"| ({r['obstacle_x_mm']:g}, {r['obstacle_y_mm']:g}) "
                f"| {r['lower_bound_mm']:.1f} | {r['method']} | {dist} "
                f"| {r['excess_pct']:.2f} | {ok} | {r['robot_steps_spent']} "
                f"| {r['paper_mm']:.1f} |"
            )
        lines.append("")
    lines += verdicts(table, gradient_names)
    lines += [
        "### The fair comparison: equal budgets, equal wall time, paired seeds",
        "",
        "Best evaluated cost (the optimised objective, mm) of every seed, read "
        "at each robot-step budget off one run to the largest, and at the GA's "
        "own wall time (`wall=GA`: the method's best within the "
        "seconds the GA took, compilation excluded). Every method's runs of "
        "a preset (rows x seeds; the full-horizon gradient's rows) run as one "
        "batch (`kdiff.studies.protocol.run_batched`), so a run's wall time is "
        "the batch's divided by its runs, the same for every method. Median "
        "over seeds; the "
        "paired difference is seed s of the gradient method minus seed s of the "
        "GA (negative: the gradient method is cheaper), a percentile-bootstrap "
        "interval of its mean (`kdiff.analysis.stats.bootstrap_mean_interval`). The "
        "full-horizon gradient is deterministic (one run; blank beyond its "
        "budget). `gradient_ga_random` is the control of `gradient_ga`: the same "
        "optimiser, seeds and budget with its line search along a fresh random "
        "direction instead of the gradient, so the gap between the two is what "
        "the gradient itself adds (it is not a gradient method and is never "
        "chosen as the best).",
        "",
    ]
    lines += protocol_table(protocol)
    lines += ["", "### Targets for the gradient methods on Table 2", ""]
    for name in gradient_names:
        lines += targets(table, protocol, name, largest_budget)
    best = best_method(protocol, gradient_names, largest_budget)
    lines += ["", verdict(protocol, best, largest_budget)]
    lines += control_lines(
        protocol, "gradient_ga", "gradient_ga_random", largest_budget
    )
    lines += long_budget(long, largest_budget)
    lines += [
        "",
        "### How the gradient methods were chosen",
        "",
        "Four families of candidates, each run once per random task of "
        "`kdiff.world.random_scenarios` (a fixed seed, not Table 2's rows), "
        "per preset, to the budget below: `batched_gradient`, K Adam runs on "
        "smoothed gradients (`kdiff.optim.k_adam.k_adam`); "
        "`memetic_gradient`, the GA of `kdiff.optim.genetic.default_ga_params` whose "
        "best individuals take gradient steps every generation "
        "(`kdiff.optim.memetic.memetic`); `gradient_ga`, the same GA whose "
        "rollouts also return their exact (straight-through) gradients, with a "
        "few of each generation's child slots spent on a line search along the "
        "best individual's gradient (`kdiff.optim.gradient_ga.gradient_ga`: the "
        "GA's robot-steps exactly, its other children the GA's own); and "
        "`warm_gradient_ga`, the full-horizon gradient's Adam for 124 or 248 "
        "steps, then such a gradient GA whose first population is drawn around "
        "the gradient's best, or with `_2a` (two anchors) half of it around the "
        "defaults, with `_i128` spread 128 mm/s around its anchors instead of "
        "the GA's mutation std (`kdiff.optim.warm_start.warm_start`: the GA's "
        "robot-steps exactly, in 2 or 4 fewer generations). The score "
        "is the mean of best cost / unoptimised cost over the tasks; the "
        "lowest score of each family is the one run on Table 2.",
        "",
        "| preset | family | candidate | mean relative cost | chosen |",
        "|---|---|---|---|---|",
    ]
    for preset in sorted(tuning):
        for family, tuned in tuning[preset].items():
            for name, score in tuned["scores"]:
                mark = "yes" if name == chosen[preset][family] else ""
                lines.append(f"| {preset} | {family} | {name} | {score:.4f} | {mark} |")
    lines += [
        "",
        "![Fig. 12 analogue](table2_fig12.png)",
        "",
        "![best cost vs robot-steps, one panel per row](table2_convergence.png)",
        "",
        f"Budgets: `{budgets!r}`.",
        "",
        f"Provenance: git {prov['git']['revision']} (dirty={prov['git']['dirty']}), "
        f"jax {prov['jax']}, {prov['device']}, seed {prov['seed']}.",
        "",
    ]
    return "\n".join(lines)


def verdicts(table, gradient_names) -> list[str]:
    """The paper's claims, checked row by row on the distances travelled."""
    by = {
        (r["preset"], r["target_x_mm"], r["target_y_mm"], r["method"]): r for r in table
    }
    lines = ["### The paper's claims, row by row", ""]
    methods = ("online_gradient", "full_horizon_gradient", *gradient_names)
    for preset in sorted({r["preset"] for r in table}):
        keys = sorted({(k[1], k[2]) for k in by if k[0] == preset})
        n = len(keys)
        for method in methods:
            if not all((preset, *k, method) in by for k in keys):
                continue
            wins = sum(
                by[(preset, *k, method)]["distance_mm"]
                < by[(preset, *k, "ga")]["distance_mm"]
                for k in keys
            )
            lines.append(
                f"- `{preset}`: {method} travels less than the GA (mean over "
                f"seeds) on {wins} of {n} rows."
            )
        for method in (*methods, "ga"):
            rows = [
                by[(preset, *k, method)] for k in keys if (preset, *k, method) in by
            ]
            if not rows:
                continue
            within = sum(
                r["excess_pct"] <= 1.0 and r["reached"] and not r["collided"]
                for r in rows
            )
            lines.append(
                f"- `{preset}`: {method} is within 1% of the lower bound, reaching "
                f"without collision, on {within} of {len(rows)} rows."
            )
    lines.append("")
    return lines


def convergence_figure(path, histories, gradient_names):
    """One panel per (preset, row): best cost vs robot-steps, median and range."""
    import matplotlib.pyplot as plt

    presets = sorted({h["preset"] for h in histories})
    cols = max(sum(h["preset"] == p for h in histories) for p in presets)
    fig, axes = plt.subplots(
        len(presets),
        cols,
        figsize=(2.9 * cols, 2.5 * len(presets)),
        squeeze=False,
    )
    for ax in axes.flat:
        ax.set_visible(False)
    for pi, preset in enumerate(presets):
        for ci, h in enumerate(x for x in histories if x["preset"] == preset):
            ax = axes[pi][ci]
            ax.set_visible(True)
            for tag, label in (("ga", "GA"), *((g, g) for g in gradient_names)):
                steps, best = h[f"{tag}_robot_steps"], np.atleast_2d(h[f"{tag}_best"])
                ax.plot(steps, np.median(best, 0), color=COLORS[tag], label=label)
                ax.fill_between(
                    steps, best.min(0), best.max(0), color=COLORS[tag], alpha=0.2
                )
            ax.plot(
                h["full_horizon_robot_steps"],
                h["full_horizon_best"],
                color=COLORS["full_horizon"],
                label="full-horizon",
                lw=1,
            )
            ax.axhline(h["lower_bound_mm"], color="k", lw=0.6, ls=":", label="lb")
            ax.set_xscale("log")
            finals = [np.min(h[f"{t}_best"]) for t in ("ga", *gradient_names)]
            top = np.median(np.atleast_2d(h["ga_best"])[:, 0])
            lo = min(min(finals), h["lower_bound_mm"])
            ax.set_ylim(lo - 0.02 * (top - lo) - 1, top + 0.05 * (top - lo) + 1)
            ax.set_title(f"{preset} row {h['row']}", fontsize=8)
            ax.tick_params(labelsize=6)
        axes[pi][0].set_ylabel("best cost (mm)", fontsize=7)
    axes[0][0].legend(fontsize=6)
    fig.supxlabel("simulated robot-steps (log)", fontsize=8)
    fig.tight_layout()
    plotting.save_figure(fig, path, dpi=80)


def path_figure(path, runs):
    """Paths of up to two paper rows: unoptimised, gradient methods, GA.

    ``runs``: ``(title, scenario, [(trajectory, label, colour), ...])``.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 4.6), squeeze=False)
    for ax, (title, scenario, paths) in zip(axes[0], runs, strict=True):
        plotting.plot_path_comparison(ax, paths, scenario)
        ax.legend(fontsize=7)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    plotting.save_figure(fig, path, dpi=90)
