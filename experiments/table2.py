"""Reproduce Table 2: distances with and without optimisation -> results/table2.*

For each of the paper's five Table 2 scenarios and both presets, runs the
unoptimised controller, the paper's online gradient rule, the full-horizon
gradient and the GA (several seeds; evosax's SimpleGA as an outside check when
installed) through :func:`kdiff.compare.compare_methods`, and writes

- results/table2.csv: one row per scenario x preset x method;
- results/table2_conclusions.npz: the optimised conclusions of every row
  (key ``preset/rowI/method[/seedS]/avoid|goal``) so any row re-simulates;
- results/table2.md: the tables with the paper's numbers and the geometric
  lower bound beside ours, the equal-budget comparison, the figures;
- results/table2_fig12.png, results/table2_convergence.png.

Usage: ``python -m experiments.table2 [--quick] [--out results]``.
"""

from __future__ import annotations

import argparse
import csv
import io
import os

import jax
import numpy as np

import kdiff
from kdiff import compare, plotting, provenance, shortest_path
from kdiff.cli import csv_cell, write_csv_atomic

PAPER_CSV = os.path.join(os.path.dirname(__file__), "paper", "table2_optimization.csv")
PAPER_COLUMN = {
    "unoptimised": 2,
    "online_gradient": 3,
    "full_horizon_gradient": 3,
    "ga": 4,
    "evosax_ga": 4,
}
COLUMNS = (
    "preset",
    "start_x_mm",
    "start_y_mm",
    "target_x_mm",
    "target_y_mm",
    "obstacle_x_mm",
    "obstacle_y_mm",
    "method",
    "distance_mm",
    "distance_std_mm",
    "seeds",
    "reached",
    "collided",
    "lower_bound_mm",
    "excess_pct",
    "robot_steps_spent",
    "cost",
    "paper_mm",
)


def load_paper_rows(path: str = PAPER_CSV):
    """The paper's Table 2: ((target), (obstacle), unoptimised, gradient, GA)."""
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return tuple(
        (
            (float(r["target_x_mm"]), float(r["target_y_mm"])),
            (float(r["obstacle_x_mm"]), float(r["obstacle_y_mm"])),
            float(r["paper_distance_unoptimized_mm"]),
            float(r["paper_distance_gradient_mm"]),
            float(r["paper_distance_ga_mm"]),
        )
        for r in rows
    )


def lower_bound_mm(target, obstacle, radius_mm, tolerance_mm) -> float:
    """Shortest collision-free path to within the goal tolerance of the target."""
    return shortest_path.lower_bound_to_goal(
        (0.0, 0.0),
        target,
        np.array([obstacle], float),
        np.array([50.0]),
        radius_mm,
        tolerance_mm,
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument("--presets", default="paper,khepera")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    rows_in = load_paper_rows()
    budgets = compare.Budgets()
    max_steps = args.max_steps
    if args.quick:
        rows_in = rows_in[:1]
        budgets = compare.Budgets(
            online_eps=(0.01,),
            online_episodes=1,
            full_horizon_iterations=3,
            ga_generations=2,
            ga_population=6,
            ga_seeds=2,
            evosax=False,
        )
        max_steps = 40
    presets = args.presets.split(",")
    table, saved, fig_runs, histories = [], {}, [], []
    key = jax.random.key(args.seed)
    for preset in presets:
        cfg = kdiff.preset(preset, max_steps=max_steps)
        radius = float(cfg.robot.radius_mm)
        tol = float(cfg.sim.goal_tolerance_mm)
        for i, (target, obstacle, *paper) in enumerate(rows_in):
            print(
                f"[table2] {preset} row {i + 1}: target {target} obstacle {obstacle}",
                flush=True,
            )
            scenario = kdiff.make_scenario(
                (0.0, 0.0), target, [obstacle], robot_radius_mm=radius
            )
            lb = lower_bound_mm(target, obstacle, radius, tol)
            res = compare.compare_methods(
                jax.random.fold_in(key, i), cfg, scenario, budgets
            )
            base = {
                "preset": preset,
                "start_x_mm": 0.0,
                "start_y_mm": 0.0,
                "target_x_mm": target[0],
                "target_y_mm": target[1],
                "obstacle_x_mm": obstacle[0],
                "obstacle_y_mm": obstacle[1],
                "lower_bound_mm": lb,
            }
            for method in (
                "unoptimised",
                "online_gradient",
                "full_horizon_gradient",
                "ga",
                "evosax_ga",
            ):
                if method not in res:
                    continue
                runs = res[method] if isinstance(res[method], list) else [res[method]]
                dist = np.array([r.distance_mm for r in runs])
                row = dict(base)
                row.update(
                    method=method,
                    distance_mm=float(dist.mean()),
                    distance_std_mm=float(dist.std(ddof=1)) if len(dist) > 1 else 0.0,
                    seeds=len(runs),
                    reached=all(r.reached for r in runs),
                    collided=any(r.collided for r in runs),
                    excess_pct=100.0 * (dist.mean() / lb - 1.0),
                    robot_steps_spent=int(np.mean([r.robot_steps for r in runs])),
                    cost=float(np.mean([r.cost for r in runs])),
                    paper_mm=paper[PAPER_COLUMN[method] - 2],
                )
                table.append(row)
                for s, r in enumerate(runs):
                    tag = f"{preset}/row{i + 1}/{method}" + (
                        f"/seed{s}" if len(runs) > 1 else ""
                    )
                    for name, value in r.conclusions.items():
                        saved[f"{tag}/{name}"] = value
            histories.append((preset, i, res))
            fig_runs.append((preset, i, cfg, scenario, res))
    write_csv_atomic(
        os.path.join(args.out, "table2.csv"),
        COLUMNS,
        ([csv_cell(r[c]) for c in COLUMNS] for r in table),
    )
    buf = io.BytesIO()
    np.savez_compressed(buf, **saved)
    provenance.write_bytes_atomic(
        os.path.join(args.out, "table2_conclusions.npz"), buf.getvalue()
    )
    _figures(args.out, fig_runs, histories)
    prov = provenance.provenance(
        seed=args.seed, max_steps=max_steps, budgets=repr(budgets), quick=args.quick
    )
    provenance.write_json_atomic(os.path.join(args.out, "table2_provenance.json"), prov)
    provenance.write_text_atomic(
        os.path.join(args.out, "table2.md"), _report(table, histories, budgets, prov)
    )
    print(f"[table2] wrote {args.out}/table2.csv, table2.md", flush=True)
    return table


def _equal_budget(histories):
    """Per row: the GA's best cost when the full-horizon method had finished."""
    out = []
    for preset, i, res in histories:
        fh = res["full_horizon_gradient"].history
        budget = fh["robot_steps"][-1]
        fh_cost = compare.best_at_budget(fh, budget)
        ga_costs = compare.best_at_budget(res["ga_history"], budget)
        ga_final = res["ga_history"]["best_cost"][:, -1]
        out.append(
            (
                preset,
                i,
                budget,
                float(fh_cost),
                ga_costs,
                ga_final,
                res["ga_history"]["robot_steps"][-1],
            )
        )
    return out


def _report(table, histories, budgets, prov) -> str:
    lines = ["## Table 2: distances with and without optimisation", ""]
    lines += [
        "Start (0, 0), start heading facing the target (the paper does not give "
        "it), obstacle side 50 mm. Distances in mm; `lb` is the shortest "
        "collision-free path for the same clearance (point robot for `paper`, "
        "35 mm body for `khepera`) minus the 2 mm goal tolerance; excess is over "
        "`lb`. GA: mean +- std over seeds. Every distance is a re-simulation "
        "of the optimised conclusions with the paper's hard switch; `ok` means "
        "it reached the target without collision.",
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
    lines += _verdicts(table)
    lines += ["### Gradient versus GA at equal budgets", ""]
    lines.append(
        "| preset | row | budget (robot-steps) | full-horizon best cost | GA best cost "
        "at that budget (median over seeds) | GA final (its budget) |"
    )
    lines.append("|---|---|---|---|---|---|")
    wins_equal, wins_final, n = 0, 0, 0
    for preset, i, budget, fh_cost, ga_costs, ga_final, ga_budget in _equal_budget(
        histories
    ):
        ga_med = (
            float(np.nanmedian(ga_costs)) if np.isfinite(ga_costs).any() else np.nan
        )
        n += 1
        wins_equal += int(fh_cost <= ga_med) if np.isfinite(ga_med) else 1
        wins_final += int(fh_cost <= float(np.median(ga_final)))
        lines.append(
            f"| {preset} | {i + 1} | {budget:.0f} | {fh_cost:.2f} | {ga_med:.2f} "
            f"| {np.median(ga_final):.2f} ({ga_budget:.0f}) |"
        )
    lines += [
        "",
        f"The full-horizon gradient's cost is at or below the GA's on {wins_equal} of "
        f"{n} rows at equal budget, and on {wins_final} of {n} rows against the GA "
        "run to its own (larger) budget. The paper's claim is that the gradient "
        "beats the GA on every row: for us it "
        + ("holds" if wins_equal == n else "does not hold")
        + " at equal budget, and "
        + ("holds" if wins_final == n else "does not hold")
        + " against the GA at its own budget. (The paper gives neither its GA's "
        "settings nor its budget.)",
        "",
        "![Fig. 12 analogue](table2_fig12.png)",
        "",
        "![objective vs robot-steps](table2_convergence.png)",
        "",
        f"Budgets: `{budgets!r}`.",
        "",
        f"Provenance: git {prov['git']['revision']} (dirty={prov['git']['dirty']}), "
        f"jax {prov['jax']}, {prov['device']}, seed {prov['seed']}.",
        "",
    ]
    return "\n".join(lines)


def _verdicts(table) -> list[str]:
    """The paper's claims, checked row by row on the distances travelled."""
    by = {
        (r["preset"], r["target_x_mm"], r["target_y_mm"], r["method"]): r for r in table
    }
    lines = ["### The paper's claims, row by row", ""]
    for preset in sorted({r["preset"] for r in table}):
        keys = sorted({(k[1], k[2]) for k in by if k[0] == preset})
        n = len(keys)
        for method in ("online_gradient", "full_horizon_gradient"):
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
        for method in ("online_gradient", "full_horizon_gradient", "ga"):
            rows = [
                by[(preset, *k, method)] for k in keys if (preset, *k, method) in by
            ]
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


def _figures(out, fig_runs, histories):
    import matplotlib.pyplot as plt

    chosen = [fr for fr in fig_runs if fr[0] == "paper"][:2] or fig_runs[:2]
    fig, axes = plt.subplots(
        1, len(chosen), figsize=(5 * len(chosen), 4.6), squeeze=False
    )
    for ax, (preset, i, cfg, scenario, res) in zip(axes[0], chosen, strict=True):
        runs = []
        for method, color in (
            ("unoptimised", "tab:gray"),
            ("full_horizon_gradient", "tab:blue"),
            ("ga", "tab:orange"),
        ):
            r = res[method][0] if isinstance(res[method], list) else res[method]
            c = kdiff.config.with_conclusions(cfg, r.conclusions)
            traj, _ = jax.jit(kdiff.rollout)(c, scenario)
            runs.append((traj, f"{method} {r.distance_mm:.1f} mm", color))
        plotting.plot_path_comparison(ax, runs, scenario)
        ax.legend(fontsize=7)
        ax.set_title(f"{preset}, row {i + 1}", fontsize=9)
    fig.tight_layout()
    plotting.save_figure(fig, os.path.join(out, "table2_fig12.png"), dpi=90)

    fig, axes = plt.subplots(
        1,
        len(histories),
        figsize=(2.6 * len(histories), 2.8),
        squeeze=False,
        sharey=False,
    )
    for ax, (preset, i, res) in zip(axes[0], histories, strict=True):
        fh = res["full_horizon_gradient"].history
        ax.plot(
            fh["robot_steps"], fh["best_cost"], color="tab:blue", label="full-horizon"
        )
        gh = res["ga_history"]
        best = np.asarray(gh["best_cost"])
        ax.plot(gh["robot_steps"], np.median(best, 0), color="tab:orange", label="GA")
        ax.fill_between(
            gh["robot_steps"], best.min(0), best.max(0), color="tab:orange", alpha=0.25
        )
        ax.set_xscale("log")
        ax.set_title(f"{preset} {i + 1}", fontsize=8)
        ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6)
    axes[0][0].set_ylabel("best cost (mm)", fontsize=7)
    fig.supxlabel("simulated robot-steps", fontsize=8)
    fig.tight_layout()
    plotting.save_figure(fig, os.path.join(out, "table2_convergence.png"))


if __name__ == "__main__":
    main()
