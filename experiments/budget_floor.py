"""How close to the lower bound the paper preset's rows can get: the GA, long.

The paper-row target asks every paper row of Table 2 to end at most 0.5 %
above the lower bound (the shortest collision-free path minus the goal tolerance). At
Table 2's budget (371,280 robot-steps) the best method gets 2 of 5 rows
there; at the long budget (2,015,520) the GA and the best gradient method get
4 of 5, and paper row 2 stayed above 0.5 % for every run, which had been
read as the floor of this controller family (the paper's memberships, only
the 72 rule conclusions free). This experiment tests that reading: the GA of
:func:`kdiff.optim.genetic.default_ga_params` with a larger population (256 by
default) for many more generations (600: about 4e7 robot-steps, 100 times
Table 2's budget), on the rows that end above 0.5 % at Table 2's budget,
with several seeds. It reports the best cost read at Table 2's budget, at
the long budget, at 1e7 robot-steps and at the end. The GA here is a probe of
what the controller family can reach, not a method compared with others.

Writes results/budget_floor.csv (one line per row, seed and budget),
results/budget_floor.md and results/budget_floor_provenance.json.

Usage: ``python -m experiments.budget_floor [--quick] [--out results]``.
"""

from __future__ import annotations

import os
import statistics
import time

import jax

import kdiff
from experiments import _common
from kdiff import paper
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.optim.genetic import default_ga_params, optimize_ga
from kdiff.studies import protocol as fair_comparison

COLUMNS = (
    "row",
    "seed",
    "budget",
    "robot_steps",
    "best_cost_mm",
    "lower_bound_mm",
    "excess_pct",
)
# Table 2's budget and its long budget (experiments/table2.py, 260-step
# rollouts), then 1e7 robot-steps; the run's end is added.
BUDGETS = (371_280, 2_015_520, 10_000_000)
TARGET_PCT = 0.5


def run_row(key, cfg, row: paper.Table2Row, args) -> list[dict]:
    """The GA's best cost on one Table 2 row at each budget, for every seed."""
    tol = float(cfg.sim.goal_tolerance_mm)
    lb = _common.lower_bound_mm((0.0, 0.0), row.target_mm, row.obstacle_mm, 0.0, tol)
    sc = kdiff.make_scenario((0.0, 0.0), row.target_mm, [row.obstacle_mm])
    params = default_ga_params(population_size=args.population)
    out = []
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        res = optimize_ga(
            jax.random.fold_in(key, seed),
            cfg,
            sc,
            num_generations=args.generations,
            params=params,
            progress=args.progress,
        )
        spent = int(res.robot_steps)
        budgets = [b for b in BUDGETS if b < spent] + [spent]
        for budget in budgets:
            best = float(fair_comparison.best_at_budget(res.history, budget))
            out.append(
                {
                    "row": row.row,
                    "seed": seed,
                    "budget": "end" if budget == spent else budget,
                    "robot_steps": budget,
                    "best_cost_mm": best,
                    "lower_bound_mm": lb,
                    "excess_pct": 100.0 * (best / lb - 1.0),
                }
            )
        print(
            f"[budget_floor] row {row.row} seed {seed}: "
            f"{out[-1]['excess_pct']:.3f}% above the lower bound at {spent:.3g} "
            f"robot-steps ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    return out


def report(lines: list[dict], prov: dict, args) -> str:
    """The markdown: per row and budget, the median and best excess over seeds."""
    rows = sorted({r["row"] for r in lines})
    labels = [b for b in (*BUDGETS, "end") if any(r["budget"] == b for r in lines)]
    spent = max(r["robot_steps"] for r in lines)
    out = [
        "# How close the paper preset's rows get to the lower bound",
        "",
        f"The GA of `kdiff.optim.genetic.default_ga_params` with population "
        f"{args.population}, {args.generations} generations ({spent:,} "
        f"robot-steps, {spent / BUDGETS[0]:.3g}x Table 2's budget), "
        f"{args.seeds} seeds, `paper` preset, {args.max_steps}-step rollouts, "
        f"start facing the target: the best cost's excess over the lower bound "
        f"(the shortest collision-free path for a point robot minus the 2 mm goal "
        f"tolerance), in %, median over seeds (best seed in brackets), read at "
        f"Table 2's budget ({BUDGETS[0]:,}), its long budget ({BUDGETS[1]:,}), "
        f"{BUDGETS[2]:,} and at the end. The paper-row target: at most "
        f"{TARGET_PCT} %. A probe of what the controller family (the paper's "
        f"memberships, the 72 conclusions free) can reach, not a method "
        f"compared at equal budget: Table 2 does that.",
        "",
        "| row | target | obstacle | lower bound (mm) | "
        + " | ".join(
            f"excess % at {b:,}" if b != "end" else "excess % at the end"
            for b in labels
        )
        + " |",
        "|---|---|---|---|" + "---|" * len(labels),
    ]
    rows_of = {r.row: r for r in paper.table2()}
    reached = 0
    for row in rows:
        mine = [r for r in lines if r["row"] == row]
        cells = []
        for b in labels:
            ex = [r["excess_pct"] for r in mine if r["budget"] == b]
            cells.append(f"{statistics.median(ex):.3f} [{min(ex):.3f}]")
        end = [r["excess_pct"] for r in mine if r["budget"] == "end"]
        reached += statistics.median(end) <= TARGET_PCT
        t, o = rows_of[row].target_mm, rows_of[row].obstacle_mm
        out.append(
            f"| {row} | ({t[0]:g}, {t[1]:g}) | ({o[0]:g}, {o[1]:g}) | "
            f"{mine[0]['lower_bound_mm']:.2f} | " + " | ".join(cells) + " |"
        )
    out += [
        "",
        f"Rows whose median ends at or below {TARGET_PCT} %: **{reached} of "
        f"{len(rows)}**.",
        "",
        _common.provenance_line(prov, args.seed),
        "",
    ]
    return "\n".join(out)


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--rows", default="1,2,3", help="Table 2 rows, from 1")
    parser.add_argument("--population", type=int, default=256)
    parser.add_argument("--generations", type=int, default=600)
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument("--progress", action="store_true", help="a progress bar")
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "seeds", "generations", "max_steps")
    _common.at_least(args, 4, "population")
    if args.quick:
        args.seeds, args.population, args.generations = 2, 8, 3
        args.max_steps, args.rows = 40, "2"
    rows = _common.table2_rows("--rows", args.rows)
    _common.prepare_out(args.out)
    cfg = kdiff.preset("paper", max_steps=args.max_steps)
    key = jax.random.key(args.seed)
    lines = []
    for row in rows:
        lines += run_row(jax.random.fold_in(key, row.row), cfg, row, args)
    prov = provenance.provenance(seed=args.seed, settings=vars(args))
    write_csv_atomic(
        os.path.join(args.out, "budget_floor.csv"),
        COLUMNS,
        [[csv_cell(r[c]) for c in COLUMNS] for r in lines],
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "budget_floor.md"), report(lines, prov, args)
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "budget_floor_provenance.json"), prov
    )
    return lines


if __name__ == "__main__":
    _common.command_line(main, "budget_floor")
