"""The dimension study's report: results/dimension.md and dimension.png.

From the rows of :mod:`experiments.dimension` (dicts of its ``COLUMNS``):
per problem (a Table 2 row of a preset, or the distribution fit) and
parameter count, the ratio of the final costs, gradient / derivative-free
baseline, at equal robot-step equivalents and at equal wall time (below 1:
the gradient method is cheaper); the figure plots it against the number of
parameters. The targets are judged from the same rows, never tuned towards.
"""

from __future__ import annotations

import math
import os

from experiments import _common
from kdiff.io import provenance

GRADIENT_METHODS = ("full_horizon", "smoothed_first_order")
LEARNABLE = ("sets3", "sets5", "sets7")


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def ratios(table) -> list[dict]:
    """Per (problem, preset, dimension): gradient / baseline cost ratios."""
    groups = {}
    for r in table:
        if r["method"] == "default":
            continue
        groups.setdefault((r["problem"], r["preset"], r["dimension"]), []).append(r)
    out = []
    for (problem, preset, dim), rows in groups.items():
        grad = [r for r in rows if r["method"] in GRADIENT_METHODS]
        base = [r for r in rows if r["method"] not in GRADIENT_METHODS]
        if not (grad and base):
            continue
        g, b = grad[0], base[0]
        out.append(
            {
                "problem": problem,
                "preset": preset,
                "dimension": dim,
                "parameters": int(g["parameters"]),
                "gradient": g["method"],
                "baseline": b["method"],
                "budget": _num(g["cost_at_budget"]) / _num(b["cost_at_budget"]),
                "wall": _num(g["cost_at_wall"]) / _num(b["cost_at_wall"]),
            }
        )
    return out


def crossover(rs) -> str:
    """The smallest parameter count from which the gradient wins (ratio < 1
    at equal equivalents) on every problem at it and every larger one."""
    sizes = sorted({r["parameters"] for r in rs})
    wins = {
        n: all(r["budget"] < 1.0 for r in rs if r["parameters"] == n) for n in sizes
    }
    for i, n in enumerate(sizes):
        if all(wins[m] for m in sizes[i:]):
            return f"from {n} parameters on"
    return "at no dimension studied"


def figure(path: str, rs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kdiff.viz import plotting

    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for (problem, preset), marker in zip(
        dict.fromkeys((r["problem"], r["preset"]) for r in rs), "osD^v<>", strict=False
    ):
        pts = sorted(
            (r["parameters"], r["budget"], r["wall"])
            for r in rs
            if (r["problem"], r["preset"]) == (problem, preset)
        )
        xs = [p[0] for p in pts]
        line = ax.plot(
            xs, [p[1] for p in pts], marker + "-", label=f"{preset} {problem}"
        )
        ax.plot(xs, [p[2] for p in pts], marker + ":", color=line[0].get_color())
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("parameters")
    ax.set_ylabel("final cost, gradient / derivative-free")
    ax.set_title(
        "solid: equal robot-step equivalents; dotted: equal wall time", fontsize=8
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    plotting.save_figure(fig, path)


def _budget(table, problem) -> float:
    vals = [_num(r["budget_equivalents"]) for r in table if r["problem"] == problem]
    vals = [v for v in vals if not math.isnan(v)]
    return max(vals) if vals else math.nan


def _true(v) -> bool:
    return v is True or v == "true"


def _fmt(v, digits=2) -> str:
    x = _num(v)
    return "-" if math.isnan(x) else f"{x:.{digits}f}"


def markdown(table, prov) -> str:
    rs = ratios(table)
    d = prov["distribution"]
    lines = [
        "## Gradient against derivative-free as the controller grows",
        "",
        "Four parameter pytrees: the 72 conclusions, then the conclusions with "
        "the Gaussian memberships (centres and widths) of 3, 5 and 7 sets per "
        "input (`kdiff.model.learnable.Learnable`; the finer partitions start "
        "on the paper controller's surface). Gradient: the full-horizon "
        "gradient's Adam on Table 2's rows (5 mm/s decaying by a cosine, "
        "deterministic: one run), the smoothed first-order estimate's Adam in "
        "the distribution fit. Baseline: evosax's CMA-ES, separable CMA-ES "
        "above 200 parameters, "
        f"{prov['seeds']} seeds, population {prov['population']}, sigma 16. "
        f"Table 2 rows {prov['rows']} of {', '.join(prov['presets'])}: the "
        "budget is Table 2's (the GA's rollouts over "
        f"{prov['generations']} generations, {prov['max_steps']}-step "
        "rollouts) in robot-step equivalents, each value-and-gradient rollout "
        "charged 1 + r forward ones, 1 + r measured "
        "(`kdiff.studies.bench.value_and_grad_ratio`) on that rollout; equal "
        "wall time is the shorter run's (compilation excluded). Distribution "
        f"fit ({d['preset']}, {d['max_steps']}-step rollouts): the ES's "
        f"{d['es_generations']} generations of {prov['population']} "
        f"candidates x {d['es_batch']} tasks plus a validation batch of "
        f"{d['validation_n']} every step "
        f"({_fmt(_budget(table, 'distribution'), 0)} robot-steps, about "
        f"1/{123.7e6 / max(_num(_budget(table, 'distribution')), 1.0):.0f} of "
        "results/distribution.md's); the gradient gets as many "
        f"equivalents; held-out success on {d['test_n']} tasks, path excess "
        f"over the shortest path on the first {d['lb_subsample']}. These "
        "budgets are small, chosen for the stage's time (compilation, one set "
        "of kernels per preset and dimension, is most of it): one row per "
        "preset (row 2, the one the targets name), 2 baseline seeds, and the "
        "distribution fit at the dimensions "
        f"{', '.join(prov.get('distribution_dimensions', []))}. Wall times "
        "were measured on a shared 2-core machine under load: read the "
        "equal-wall column as indicative.",
        "",
        "| problem | preset | dimension | parameters | gradient | baseline | "
        "cost ratio, equal equivalents | cost ratio, equal wall |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rs:
        lines.append(
            f"| {r['problem']} | {r['preset']} | {r['dimension']} | "
            f"{r['parameters']} | {r['gradient']} | {r['baseline']} | "
            f"{_fmt(r['budget'], 3)} | {_fmt(r['wall'], 3)} |"
        )
    lines += [
        "",
        "![cost ratio against parameters](dimension.png)",
        "",
        "| problem | preset | dimension | method | 1 + r | cost at budget | "
        "cost at equal wall | wall (s) | distance (mm) | excess % | held-out "
        "success % | path excess % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['problem']} | {r['preset']} | {r['dimension']} | {r['method']} "
            f"| {_fmt(r['ratio_vg'])} | {_fmt(r['cost_at_budget'])} | "
            f"{_fmt(r['cost_at_wall'])} | {_fmt(r['wall_s'], 1)} | "
            f"{_fmt(r['distance_mm'], 1)} | {_fmt(r['excess_pct'])} | "
            f"{_fmt(r['success_pct'])} | {_fmt(r['path_excess_pct'])} |"
        )
    lines += ["", "**Targets.**", ""]
    row2 = [
        r
        for r in table
        if r["problem"] == "table2_row2"
        and r["preset"] == "paper"
        and r["dimension"] in LEARNABLE
        and _true(r["reached"])
        and not _true(r["collided"])
    ]
    if row2:
        b = min(row2, key=lambda r: _num(r["excess_pct"]))
        e = _num(b["excess_pct"])
        verdict = "met" if e <= 0.5 else f"missed by {e - 0.5:.2f} points"
        lines.append(
            f"- Paper row 2 with a learnable controller at Table 2's budget: "
            f"{e:.2f} % above the lower bound ({b['dimension']}, "
            f"{b['method']}; target <= 0.5 %: {verdict})."
        )
    only = [
        _num(r["excess_pct"])
        for r in table
        if r["problem"] == "table2_row2"
        and r["preset"] == "paper"
        and r["dimension"] == "conclusions"
        and _true(r["reached"])
        and not _true(r["collided"])
    ]
    if only:
        lines.append(
            f"  The conclusions only at the same budget: {min(only):.2f} % (their "
            "floor: 0.60 % at 107x Table 2's budget, results/budget_floor.md)."
        )
    else:
        lines.append("- Paper row 2 with a learnable controller: not studied here.")
    lines.append(
        f"- Gradient beats the derivative-free baseline on every problem studied "
        f"at equal robot-step equivalents: {crossover(rs)}."
    )
    dist = [r for r in table if r["problem"] == "distribution"]
    default = [
        r for r in dist if r["method"] == "default" and r["dimension"] == "conclusions"
    ]
    trained = prov.get("trained")
    if dist and default and trained:
        base = _num(default[0]["path_excess_pct"])
        t = [
            r
            for r in dist
            if r["dimension"] == trained["dimension"]
            and r["method"] == trained["method"]
        ]
        only = [
            100.0 * (1.0 - _num(r["path_excess_pct"]) / base)
            for r in dist
            if r["dimension"] == "conclusions" and r["method"] != "default"
        ]
        if only:
            lines.append(
                f"- Conclusions-only distribution fits at this budget cut the "
                f"path excess by {', '.join(f'{c:.1f} %' for c in only)}."
            )
        factor = 123.7e6 / max(_num(_budget(table, "distribution")), 1.0)
        if t:
            cut = 100.0 * (1.0 - _num(t[0]["path_excess_pct"]) / base)
            ok = _num(t[0]["success_pct"]) >= 99.9
            lines.append(
                f"- The distribution-trained controller kept (lowest validation "
                f"cost: {trained['dimension']}, {trained['method']}): held-out "
                f"success {_fmt(t[0]['success_pct'])} % (target >= 99.9 %: "
                f"{'met' if ok else 'missed'}), mean path excess "
                f"{_fmt(t[0]['path_excess_pct'])} % against the defaults' "
                f"{base:.2f} %, a cut of {cut:.1f} % (target: more than the best "
                "conclusions-only one, 26.7 % on khepera and 45.4 % on paper in "
                f"results/distribution.md, at about {factor:.0f}x this budget)."
            )
        learned = [
            r for r in dist if r["dimension"] in LEARNABLE and r["method"] != "default"
        ]
        if learned:
            b = min(learned, key=lambda r: _num(r["cost_at_budget"]))
            own = [
                _num(r["path_excess_pct"])
                for r in dist
                if r["dimension"] == b["dimension"] and r["method"] == "default"
            ]
            cut = 100.0 * (1.0 - _num(b["path_excess_pct"]) / own[0])
            lines.append(
                f"- The best learnable-membership fit by validation cost "
                f"({b['dimension']}, {b['method']}): held-out success "
                f"{_fmt(b['success_pct'])} % (target >= 99.9 %: "
                f"{'met' if _num(b['success_pct']) >= 99.9 else 'missed'}), path "
                f"excess {_fmt(b['path_excess_pct'])} % against its start's "
                f"{own[0]:.2f} %, a cut of {cut:.1f} %."
            )
    lines += [
        "- The learned controllers on the emulated robot: results/sim_vs_robot.md.",
        "",
        f"Stage time {prov['wall_s']:.0f} s. "
        + _common.provenance_line(prov, prov["seed"]),
        "",
    ]
    return "\n".join(lines)


def write(out: str, table, prov) -> str:
    figure(os.path.join(out, "dimension.png"), ratios(table))
    text = markdown(table, prov)
    provenance.write_text_atomic(os.path.join(out, "dimension.md"), text)
    return text
