"""Report step of experiments/distribution.py: distribution.md and distribution.png.

Reads results/distribution.csv, distribution_history.csv,
distribution_budgets.csv and distribution_provenance.json (written by
``experiments.distribution``) and writes the Markdown fragment (the held-out
table beside the success and excess targets, the gradient method at the best
baseline's three budgets) and one compact figure: the validation cost of each
method against the robot-steps spent (the best so far of every seed; the
first seed's iterates faint), one panel per preset.

Usage: ``python -m experiments.report.distribution [--out results]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os

from kdiff.io import provenance
from kdiff.viz import plotting

# The targets for the distribution-trained conclusions.
TARGET_SUCCESS = 0.999
TARGET_EXCESS_REDUCTION = 0.20


# How each estimator of kdiff.optim.distribution_adam.ESTIMATORS reads in the text.
ESTIMATOR_TEXT = {
    "zeroth_order": "the zeroth-order (ES) gradient of the smoothed cost "
    "(the exact gradient explodes over 400-step rollouts)",
    "ranked_zeroth_order": "the zeroth-order (ES) gradient of the perturbations' "
    "centered cost ranks (OpenAI-ES fitness shaping: one failure's constant "
    "penalty counts as one rank)",
    "alpha_order": "the alpha-order gradient with the straight-through gate",
    "smoothed_first_order": "the smoothed first-order gradient with the "
    "straight-through gate",
}


def read_csv(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _pct(row: dict, name: str, digits: int = 2) -> str:
    if not row[f"{name}_rate"]:
        return "n/a"
    v, lo, hi = (100 * float(row[f"{name}_{s}"]) for s in ("rate", "lo", "hi"))
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _iv(row: dict, mean: str, prefix: str, digits: int) -> str:
    if not row[mean]:
        return "n/a"
    v, lo, hi = (float(row[k]) for k in (mean, f"{prefix}_lo", f"{prefix}_hi"))
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def verdicts(rows: list[dict]) -> list[str]:
    """One line per preset and trained method: the two targets, met or by how much."""
    lines = []
    for preset in dict.fromkeys(r["preset"] for r in rows):
        mine = {r["variant"]: r for r in rows if r["preset"] == preset}
        default = mine.get("default")
        base = float("nan")
        if default and default["mean_excess_pct"]:
            base = float(default["mean_excess_pct"])
        for name, r in mine.items():
            if not name.startswith("trained:") or "/seed" in name:
                continue
            success = float(r["success_rate"])
            excess = float(r["mean_excess_pct"]) if r["mean_excess_pct"] else None
            cut = None if excess is None else 1 - excess / base
            ok_s = (
                "met"
                if success >= TARGET_SUCCESS
                else (f"missed by {100 * (TARGET_SUCCESS - success):.2f} points")
            )
            if cut is None:
                ok_e = "n/a (no successful run in the excess subsample)"
            elif cut >= TARGET_EXCESS_REDUCTION:
                ok_e = "met"
            else:
                ok_e = f"missed by {100 * (TARGET_EXCESS_REDUCTION - cut):.1f} points"
            lines.append(
                f"- **{preset}, {name[len('trained:') :]}**: held-out success "
                f"{100 * success:.2f} % (target >= {100 * TARGET_SUCCESS:.1f} %: "
                f"{ok_s}); mean path excess "
                + ("n/a" if excess is None else f"{excess:.2f} %")
                + f" vs {base:.2f} % for the defaults, a relative cut of "
                + ("n/a" if cut is None else f"{100 * cut:.1f} %")
                + f" (target >= {100 * TARGET_EXCESS_REDUCTION:.0f} %: {ok_e})."
            )
    return lines


def seed_spread(rows: list[dict]) -> list[str]:
    """One line per preset and method: the held-out numbers of every seed."""
    lines = []
    for preset in dict.fromkeys(r["preset"] for r in rows):
        mine = [r for r in rows if r["preset"] == preset]
        default = next((r for r in mine if r["variant"] == "default"), None)
        base = float("nan")
        if default and default["mean_excess_pct"]:
            base = float(default["mean_excess_pct"])
        seeds: dict[str, list[dict]] = {}
        for r in mine:
            if r["variant"].startswith("trained:") and "/seed" in r["variant"]:
                method = r["variant"][len("trained:") :].split("/seed")[0]
                seeds.setdefault(method, []).append(r)
        for method, rs in seeds.items():
            cuts = [
                f"{100 * (1 - float(r['mean_excess_pct']) / base):.1f}"
                if r["mean_excess_pct"]
                else "n/a"
                for r in rs
            ]
            success = [f"{100 * float(r['success_rate']):.2f}" for r in rs]
            lines.append(
                f"- {preset}, {method}, {len(rs)} seeds: relative cut of the path "
                f"excess {', '.join(cuts)} %; held-out success "
                f"{', '.join(success)} %."
            )
    return lines


def markdown(
    rows: list[dict], prov: dict, outcomes: list[dict] = (), budgets: list[dict] = ()
) -> str:
    s = prov["settings"]
    rollouts = s["population"] * s["ga_batch"]
    out = [
        "## Conclusions fitted to the task distribution",
        "",
        "Instead of one Table 2 scenario, the conclusions (both rule bases, short "
        "sensor) minimise the mean episode cost of `kdiff.optim.objective` over a "
        "fresh "
        "batch of random tasks at every iteration (`kdiff.optim.distribution`; the "
        f"tasks of the Monte-Carlo study, batches drawn by the step key from a pool "
        f"of {s['pool_n']}). Every method spends the same robot-steps: "
        f"{s['steps'] + 1} x ({rollouts} training rollouts + "
        f"{s['validation_n']} validation rollouts) of {s['max_steps']} steps "
        "(the GA: its first population and generations; Adam: its steps). GA: "
        f"`evolve.default_ga_params()` (population {s['population']}, fitness = "
        f"mean cost on the step's {s['ga_batch']} tasks, elites re-scored on it). "
        f"Smoothed Adam: {s['num_samples']} antithetic perturbations (sigma "
        f"{s['sigma']:g} mm/s) x {rollouts // s['num_samples']} tasks, "
        f"{ESTIMATOR_TEXT.get(s.get('estimator'), s.get('estimator'))}, Adam "
        f"{s['learning_rate']:g} mm/s decaying by a cosine"
        + (
            f" (`smoothed_adam:{s['also_estimator']}`: the same Adam with "
            f"{ESTIMATOR_TEXT.get(s['also_estimator'], s['also_estimator'])})"
            if s.get("also_estimator") and s["also_estimator"] != s.get("estimator")
            else ""
        )
        + ". CMA-ES and OpenAI-ES: evosax's "
        "(`kdiff.optim.distribution_es`), a generation of "
        f"{s['population']} candidates on the step's {s['ga_batch']} tasks, the "
        f"mean validated; CMA-ES sigma {s.get('cma_sigma', 16.0):g} mm/s (the one "
        "tuning chose for Table 2, results/baselines.md), OpenAI-ES sigma "
        f"{s['sigma']:g} and rate {s['learning_rate']:g} as Adam's. The methods "
        "that use the simulator's gradient: first order, the same Adam on "
        "the smoothed first-order estimate through the "
        f"{s.get('first_order_gate', 'straight_through')} gate, each "
        "perturbation's gradient clipped to norm "
        f"{s.get('first_order_clip', 10.0):g} (stabilised: "
        "results/gradient_horizon.md); and guided ES (Maheswaranathan et al. "
        "2019, evosax's `GuidedES`): OpenAI-ES with the same sigma, rate and "
        "centred ranks, whose antithetic samples put "
        f"{100 * (1 - s.get('guided_alpha', 0.5)):g} % of their variance along "
        "the gradient of the step's mean cost at the mean (through the same "
        "gate, one value-and-gradient rollout of the step's tasks): the "
        "gradient chooses where to look, the ranked costs where to go. None "
        "of these settings was tuned on the "
        "held-out tasks. Each method returns, "
        "among its iterates that fail (collide or time out) on no more "
        "validation tasks than the defaults, the one with the lowest cost on a "
        f"fixed validation batch of {s['validation_n']} tasks (the cost's "
        "failure penalty alone lets shorter paths elsewhere buy a failure). "
        "All variants are then scored on "
        f"{s['test_n']} held-out tasks (seed {s['seed']}, split apart from the "
        f"pool and the validation batch); path excess over the shortest path "
        f"(`kdiff.analysis.lower_bound`) on the first {s['lb_subsample']} of them, as "
        "results/montecarlo.md reports it. Brackets: 95 % intervals (Wilson "
        "for rates, normal for the speed, bootstrap for the excess).",
        "",
        "| preset | conclusions | success % | collision % | timeout % | "
        "mean speed (mm/s) | path excess % (n) | validation cost | "
        "validation failures | selection cost | selection failures | "
        "robot-steps |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['preset']} | {r['variant']} | {_pct(r, 'success')} | "
            f"{_pct(r, 'collision')} | {_pct(r, 'timeout')} | "
            f"{_iv(r, 'mean_speed_mm_s', 'speed', 1)} | "
            f"{_iv(r, 'mean_excess_pct', 'excess', 2)} ({r['excess_n']}) | "
            f"{r['validation_cost'] or ''} | {r.get('validation_failures', '')} | "
            f"{r.get('selection_cost', '')} | {r.get('selection_failures', '')} | "
            f"{r['robot_steps'] or ''} |"
        )
    seeds = s.get("seeds", 1)
    out += [
        "",
        f"**Which run is judged.** Each method ran {seeds} times (run keys "
        "`fold_in(key, s)`, the same tasks); every run is in the table as "
        "`trained:<method>/seed<s>`. `trained:<method>` is the run that "
        "`kdiff.optim.distribution.select` keeps, before any held-out score is "
        f"seen, on a selection set of {s.get('selection_n', '?')} more tasks "
        "(drawn apart from the pool, the validation batch and the held-out "
        "set; the selection columns): the lowest selection cost among the runs "
        f"that fail on at most {100 * s.get('max_failure_rate', 0.0):g} % of "
        "them (the success target), else the one that fails least. The "
        "1,024 validation tasks cannot resolve a 0.1 % failure rate, and the "
        "lowest validation cost among many iterates and runs favours a lucky "
        "one.",
        "",
        "**Targets for the distribution-trained conclusions.**",
        "",
        *verdicts(rows),
        "",
        "Every seed:",
        "",
        *seed_spread(rows),
        "",
        *budgets_section(list(budgets), prov),
        *outcomes_section(list(outcomes)),
    ]
    best = ", ".join(f"{p}: {m}" for p, m in prov["best_methods"].items())
    out += [
        "The run the same rule keeps among the methods' judged runs is saved as "
        "`results/trained_conclusions_<preset>.npz` (`avoid` (27, 2), `goal` "
        f"(9, 2), mm/s; {best}) with their provenance in the JSON beside them; "
        "`python -m kdiff simulate --preset khepera --conclusions "
        "results/trained_conclusions_khepera.npz --start 0,0 --target 400,300` "
        "runs them on a task of your own.",
        "",
        "![validation cost against robot-steps](distribution.png)",
        "",
    ]
    return "\n".join(out)


def budgets_section(rows: list[dict], prov: dict) -> list[str]:
    """The gradient method at the best baseline's three budgets, and the
    wall-time target (the baseline's held-out excess in half its time)."""
    if not rows:
        return []
    ratios = {  # {preset: {method: ratio}} (older runs: the first order's only)
        p: {"first_order": r} if "median" in r else r
        for p, r in prov.get("gradient_ratios", {}).items()
    }
    load = prov.get("load_average")
    out = [
        "**At three budgets.** Each gradient-using method's judged run against "
        "the best derivative-free method (the lowest held-out excess at >= "
        f"{100 * TARGET_SUCCESS:.1f} % success; `own`: its judged run), read at "
        "the baseline's robot-steps (`forward`: the first order's whole run, "
        "equal by construction; guided ES's gradient rollouts are forward "
        "robot-steps too, so its last steps fall outside), at its "
        "robot-step equivalents (each value-and-gradient rollout charged the "
        "measured ratio of its time to a forward rollout's, "
        "`kdiff.studies.bench.population_gradient_ratio` at the population the "
        "method differentiates: the first order's perturbations, guided ES's "
        "mean, each on the step's tasks; "
        + "; ".join(
            f"{p} {m} {r['median']:.2f} [{r['min']:.2f}, {r['max']:.2f}]"
            for p, rs in ratios.items()
            for m, r in rs.items()
        )
        + "), at its wall time and at half of it: the best iterate after that "
        "many steps (the same run cut short), judged on the held-out tasks. "
        "Wall time per run, compilation excluded, each run alone on the "
        "machine's 2 cores"
        + (
            f" (load average {load:.1f} at the end: other work shared them)"
            if load
            else ""
        )
        + ".",
        "",
        "| preset | method | budget | steps | robot-steps | equivalents | "
        "wall (s) | success % | path excess % (n) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['preset']} | {r['method']} | {r['budget']} | {r['steps']} | "
            f"{float(r['robot_steps']):.4g} | {float(r['equivalents']):.4g} | "
            f"{r['wall_s']} | {_pct(r, 'success')} | "
            f"{_iv(r, 'mean_excess_pct', 'excess', 2)} ({r['excess_n']}) |"
        )
    out += [
        "",
        "Target (a gradient method reaches the best baseline's held-out "
        "excess in at most half its wall time):",
        "",
    ]
    pairs = dict.fromkeys(
        (r["preset"], r["method"]) for r in rows if r["budget"] != "own"
    )
    for preset, method in pairs:
        here = [r for r in rows if r["preset"] == preset]
        own = next((r for r in here if r["budget"] == "own"), None)
        half = next(
            (r for r in here if r["method"] == method and r["budget"] == "half_wall"),
            None,
        )
        if not own or not half:
            continue
        if not own["mean_excess_pct"]:
            out.append(
                f"- **{preset}**, {method}: n/a (no successful baseline run to match)."
            )
            continue
        target = float(own["mean_excess_pct"])
        got = float(half["mean_excess_pct"]) if half["mean_excess_pct"] else None
        success = float(half["success_rate"])
        if got is not None and got <= target and success >= TARGET_SUCCESS:
            verdict = "met"
        elif got is None:
            verdict = "missed (no successful run in the excess subsample)"
        else:
            verdict = f"missed by {got - target:.2f} points of excess" + (
                f" and {100 * (TARGET_SUCCESS - success):.2f} points of success"
                if success < TARGET_SUCCESS
                else ""
            )
        out.append(
            f"- **{preset}**: {own['method']} {target:.2f} % in {own['wall_s']} s; "
            f"{method} at half that time ({half['steps']} steps): "
            + ("n/a" if got is None else f"{got:.2f} %")
            + f" at {100 * success:.2f} % success: {verdict}."
        )
    return out + [""]


def outcomes_section(rows: list[dict]) -> list[str]:
    """How the held-out runs end (distribution_outcomes.csv), as Markdown."""
    if not rows:
        return []
    out = [
        "**How the held-out runs fail.** The defaults and each method's judged "
        "run, by how a run ends: the count, and the medians of its mean speed, "
        "final distance to the target, smallest clearance to an obstacle "
        "(negative: inside it) and path length.",
        "",
        "| preset | conclusions | ends in | n | speed (mm/s) | final distance "
        "(mm) | smallest clearance (mm) | path (mm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['preset']} | {r['variant']} | {r['kind']} | {r['n']} | "
            f"{r['median_speed_mm_s']} | {r['median_final_distance_mm']} | "
            f"{r['median_min_clearance_mm']} | {r['median_path_mm']} |"
        )
    out.append("")
    for preset in dict.fromkeys(r["preset"] for r in rows):
        mine = [r for r in rows if r["preset"] == preset]

        def of_kind(kind, mine=mine):
            picked = [r for r in mine if r["kind"] == kind and int(r["n"])]
            return picked, sum(int(r["n"]) for r in picked)

        collisions, n_col = of_kind("collision")
        timeouts, n_out = of_kind("timeout")
        successes, _ = of_kind("success")
        if not (n_col or n_out):
            continue

        def span(picked, field):
            values = [float(r[field]) for r in picked]
            return f"{min(values):.3g} to {max(values):.3g}"

        parts = [
            f"- {preset}: {n_col} collisions and {n_out} timeouts over these "
            f"{len({r['variant'] for r in mine})} variants."
        ]
        if successes:
            speed = span(successes, "median_speed_mm_s")
            parts.append(f" Successes move at a median {speed} mm/s.")
        if n_col:
            parts.append(
                f" Collisions: median speed {span(collisions, 'median_speed_mm_s')} "
                "mm/s, smallest clearance "
                f"{span(collisions, 'median_min_clearance_mm')} mm."
            )
        if n_out:
            parts.append(
                f" Timeouts: median speed {span(timeouts, 'median_speed_mm_s')} "
                "mm/s, ending "
                f"{span(timeouts, 'median_final_distance_mm')} mm from the target."
            )
        out.append("".join(parts))
    out.append("")
    return out


def figure(path: str, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(dict.fromkeys(h["preset"] for h in history))
    fig, axes = plt.subplots(1, len(presets), figsize=(4.2 * len(presets), 3.0))
    for ax, preset in zip(list(getattr(axes, "flat", [axes])), presets, strict=True):
        for method in dict.fromkeys(h["method"] for h in history):
            color = None
            for seed in dict.fromkeys(h.get("seed", "0") for h in history):
                hs = [
                    h
                    for h in history
                    if h["preset"] == preset
                    and h["method"] == method
                    and h.get("seed", "0") == seed
                ]
                if not hs:
                    continue
                x = [float(h["robot_steps"]) for h in hs]
                if color is None:  # the first seed: its iterates, faint
                    ax.plot(x, [float(h["cost"]) for h in hs], alpha=0.3, lw=0.7)
                    color = ax.lines[-1].get_color()
                ax.plot(
                    x,
                    [float(h["best_cost"]) for h in hs],
                    label=method if seed == "0" else None,
                    lw=1.2,
                    color=color,
                )
        ax.set_title(f"{preset}/short", fontsize=9)
        ax.set_xlabel("robot-steps")
        ax.set_ylabel("validation cost (mm)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    plotting.save_figure(fig, path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    args = parser.parse_args(argv)
    rows = read_csv(os.path.join(args.out, "distribution.csv"))
    history = read_csv(os.path.join(args.out, "distribution_history.csv"))
    outcomes_path = os.path.join(args.out, "distribution_outcomes.csv")
    outcomes = read_csv(outcomes_path) if os.path.exists(outcomes_path) else []
    budgets_path = os.path.join(args.out, "distribution_budgets.csv")
    budgets = read_csv(budgets_path) if os.path.exists(budgets_path) else []
    with open(os.path.join(args.out, "distribution_provenance.json")) as f:
        prov = json.load(f)
    figure(os.path.join(args.out, "distribution.png"), history)
    provenance.write_text_atomic(
        os.path.join(args.out, "distribution.md"),
        markdown(rows, prov, outcomes, budgets),
    )


if __name__ == "__main__":
    main()
