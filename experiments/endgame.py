"""The endgame: which method gains the most per robot-step near the optimum.

The paper-row target asks every paper row of Table 2 to end at most 0.5 %
above the lower bound. At Table 2's budget the best gradient method
(``warm_gradient_ga``) ends 0.7-1.3 % above it on paper rows 1-3, and
results/budget_floor.md shows that the GA needs 5-27 times that budget to bring
rows 1 and 3 under 0.5 %.
Could a local method finish the job faster? This experiment starts every
method at the same points, the best conclusions of each seed of a Table 2
method (results/table2_conclusions.npz, ``warm_gradient_ga`` by default), and
gives each the same extra robot-steps on the same row (by default the GA's
first population and 6 generations, 113,360 robot-steps, 31 % of Table 2's
budget):

- ``ga``: the GA of :func:`kdiff.optim.genetic.default_ga_params` continuing, its
  first population drawn around the start (row 0 is the start itself);
- ``adam_exact``: Adam on the exact gradient of one rollout through the
  straight-through gate (:func:`kdiff.optim.k_adam.k_adam`,
  ``first_order``), the full-horizon gradient continuing;
- ``adam_smoothed_s2``, ``adam_smoothed_s5``: Adam on the randomized-smoothing
  first-order estimate (8 antithetic perturbations of 2 or 5 mm/s, their
  exact straight-through gradients averaged);
- ``adam_ranked_zo_s2``: Adam on the ranked zeroth-order (ES) estimate
  (32 perturbations of 2 mm/s, costs only).

Every Adam run also evaluates its iterate each step (its best is the lowest
evaluated cost, the start's included) and its rate decays by a cosine over
the steps that fit the budget. The settings come from a development probe on
Table 2's rows 1 and 3 (seeds 0-1, 60,000 robot-steps); every setting that
probe tried is reported here, none selected. Each method is read at the
budget (:func:`kdiff.studies.protocol.best_at_budget`): none spends more, the
GA exactly it.

The starts' Table 2 run (``table2_provenance.json`` beside the file) must
have simulated the same ``--max-steps``; its git revision is recorded in
results/endgame_provenance.json.

Writes results/endgame.csv (one line per row, method and seed),
results/endgame.md and results/endgame_provenance.json.

Usage: ``python -m experiments.endgame [--quick] [--out results]
[--conclusions results/table2_conclusions.npz]``.
"""

from __future__ import annotations

import json
import os
import statistics
import time

import jax
import numpy as np

import kdiff
from experiments import _common
from kdiff import optim, paper
from kdiff.analysis import stats
from kdiff.io import conclusions as conclusion_files
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.model.controllers import Conclusions
from kdiff.optim.genetic import default_ga_params, genetic
from kdiff.optim.objective import conclusion_cost
from kdiff.studies import protocol as fair_comparison

COLUMNS = (
    "row",
    "method",
    "seed",
    "robot_steps",
    "start_cost_mm",
    "best_cost_mm",
    "lower_bound_mm",
    "start_excess_pct",
    "excess_pct",
)
TARGET_PCT = 0.5
TABLE2_GENERATIONS = 22  # Table 2's budget: the GA's first population and 22
_SPEC = fair_comparison.GradientSpec
# The local methods beside the GA (the development probe's settings, all of
# them): the exact gradient, two smoothing widths, and costs only.
METHODS = (
    _SPEC("adam_exact", estimator="first_order", start_std_mm_s=0.0, learning_rate=0.5),
    _SPEC(
        "adam_smoothed_s2",
        num_samples=8,
        sigma_mm_s=2.0,
        start_std_mm_s=0.0,
        learning_rate=0.5,
    ),
    _SPEC(
        "adam_smoothed_s5",
        num_samples=8,
        sigma_mm_s=5.0,
        start_std_mm_s=0.0,
        learning_rate=1.0,
    ),
    _SPEC(
        "adam_ranked_zo_s2",
        estimator="ranked_zeroth_order",
        num_samples=32,
        sigma_mm_s=2.0,
        start_std_mm_s=0.0,
        learning_rate=0.5,
        gradient_gate=None,
    ),
)


def load_starts(path: str, method: str, rows, seeds: int) -> dict:
    """``{(row, seed): Conclusions}`` of ``method`` on the paper preset.

    Raises :class:`experiments._common.UsageError` naming the file, or the
    first key it lacks (run experiments.table2 first).
    """
    if not os.path.exists(path):
        raise _common.UsageError(
            f"--conclusions: {path!r} does not exist (run experiments.table2 first)"
        )
    try:
        saved = conclusion_files.read_arrays(path)
        out = {}
        for row in rows:
            for seed in range(seeds):
                key = f"paper/row{row.row}/{method}/seed{seed}"
                avoid, goal = conclusion_files.conclusions_in(saved, path, key)
                out[row.row, seed] = Conclusions(avoid=avoid, goal=goal)
    except ValueError as e:
        raise _common.UsageError(
            f"--conclusions: {e} (--method {method!r}, --seeds {seeds})"
        ) from None
    return out


def starts_run(path: str, max_steps: int) -> dict | None:
    """The provenance of the Table 2 run that wrote ``path``, if beside it.

    ``table2_provenance.json`` in the same folder; None when there is none
    (a file of one's own). Raises :class:`experiments._common.UsageError`
    when that run simulated another horizon than ``--max-steps``: its
    conclusions were optimised for another problem.
    """
    beside = os.path.join(
        os.path.dirname(os.path.abspath(path)), "table2_provenance.json"
    )
    if not os.path.exists(beside):
        return None
    with open(beside) as fh:
        run = json.load(fh)
    if run.get("max_steps") is not None and int(run["max_steps"]) != max_steps:
        raise _common.UsageError(
            f"--max-steps {max_steps}: {path!r} comes from a Table 2 run of "
            f"{run['max_steps']}-step rollouts ({beside})"
        )
    return {"file": beside, "git": run.get("git"), "quick": run.get("quick")}


def budget_of(cfg, ga_params, generations: int) -> int:
    """Robot-steps of the GA's first population and ``generations`` more."""
    p, e = ga_params.population_size, ga_params.num_elites
    return (p + (p - e) * generations) * int(cfg.sim.max_steps)


def run_row(key, cfg, row: paper.Table2Row, starts: dict, args) -> list[dict]:
    """Every method from each seed's start on one row, read at the budget."""
    tol = float(cfg.sim.goal_tolerance_mm)
    lb = _common.lower_bound_mm((0.0, 0.0), row.target_mm, row.obstacle_mm, 0.0, tol)
    sc = kdiff.make_scenario((0.0, 0.0), row.target_mm, [row.obstacle_mm])
    ga_params = default_ga_params()
    budget = budget_of(cfg, ga_params, args.generations)
    out = []
    for seed in range(args.seeds):
        x0 = jax.tree_util.tree_map(jax.numpy.asarray, starts[row.row, seed])
        start = float(conclusion_cost(x0, cfg, sc))
        run_key = jax.random.fold_in(key, seed)
        runs = {
            "ga": optim.run(genetic(cfg, sc, ga_params), run_key, x0, args.generations)
        }
        for spec in METHODS:
            n = spec.num_steps(cfg, sc, budget)
            runs[spec.name] = optim.run(spec.optimizer(cfg, sc, n), run_key, x0, n)
        for name, res in runs.items():
            best = float(fair_comparison.best_at_budget(res.history, budget))
            spent = int(res.robot_steps)
            if spent > budget or not np.isfinite(best):
                raise RuntimeError(f"{name} spent {spent} of {budget} robot-steps")
            out.append(
                {
                    "row": row.row,
                    "method": name,
                    "seed": seed,
                    "robot_steps": spent,
                    "start_cost_mm": start,
                    "best_cost_mm": best,
                    "lower_bound_mm": lb,
                    "start_excess_pct": 100.0 * (start / lb - 1.0),
                    "excess_pct": 100.0 * (best / lb - 1.0),
                }
            )
        print(
            f"[endgame] row {row.row} seed {seed}: start "
            f"{100 * (start / lb - 1):.3f}%, then "
            + ", ".join(
                f"{r['method']} {r['excess_pct']:.3f}%" for r in out[-len(runs) :]
            ),
            flush=True,
        )
    return out


def report(lines: list[dict], prov: dict, args, key) -> str:
    """The markdown: per row and method, medians, gains and the paired
    difference against the GA (mean and percentile-bootstrap 95 % interval)."""
    rows = sorted({r["row"] for r in lines})
    methods = list(dict.fromkeys(r["method"] for r in lines))
    budget = max(r["robot_steps"] for r in lines if r["method"] == "ga")
    cfg = kdiff.preset("paper", max_steps=args.max_steps)
    table2 = budget_of(cfg, default_ga_params(), TABLE2_GENERATIONS)
    out = [
        "# The endgame: which method gains the most per robot-step near the optimum",
        "",
        f"Every method starts at the best conclusions of each seed of "
        f"`{args.method}` on a Table 2 row (`paper` preset, "
        f"{args.max_steps}-step rollouts; results/table2_conclusions.npz) and "
        f"gets the same {budget:,} more robot-steps (the GA's first population "
        f"and {args.generations} generations, {budget / table2:.2g}x "
        f"Table 2's budget); {args.seeds} seeds, the same starts for every "
        f"method. `ga`: the GA of `kdiff.optim.genetic.default_ga_params` continuing; "
        f"`adam_exact`: Adam on the exact straight-through gradient of one "
        f"rollout; `adam_smoothed_s2`/`_s5`: on the mean of the exact gradients "
        f"at 8 antithetic perturbations of 2 or 5 mm/s; `adam_ranked_zo_s2`: "
        f"on the ranked zeroth-order estimate of 32 perturbations of 2 mm/s "
        f"(`kdiff.optim.k_adam.k_adam`, each also evaluating its iterate). "
        f"Excess: the best cost over the lower bound (the shortest "
        f"collision-free path for a point robot minus the 2 mm goal "
        f"tolerance), in %; gain: start minus end excess, points, median over "
        f"seeds. Paired difference: end cost minus the GA's from the same "
        f"start, mm (negative: below the GA), mean over seeds and a "
        f"percentile-bootstrap 95 % interval. The paper-row target: at most "
        f"{TARGET_PCT} %.",
        "",
        "| row | method | start excess % | end excess %, median [min, max] | "
        "gain, points | paired diff vs GA, mm | robot-steps |",
        "|---|---|---|---|---|---|---|",
    ]
    leads, reached = {}, {}
    for row in rows:
        mine = {
            m: [r for r in lines if r["row"] == row and r["method"] == m]
            for m in methods
        }
        ga_end = {r["seed"]: r["best_cost_mm"] for r in mine["ga"]}
        medians = {}
        for m in methods:
            rs = mine[m]
            end = [r["excess_pct"] for r in rs]
            gain = [r["start_excess_pct"] - r["excess_pct"] for r in rs]
            medians[m] = statistics.median(end)
            if m == "ga":
                diff = "-"
            else:
                d = [r["best_cost_mm"] - ga_end[r["seed"]] for r in rs]
                iv = stats.bootstrap_mean_interval(
                    jax.random.fold_in(key, 100 * row + methods.index(m)), d
                )
                diff = f"{iv.estimate:+.2f} [{iv.lo:+.2f}, {iv.hi:+.2f}]"
                if iv.hi < 0:
                    leads.setdefault(m, []).append(row)
            out.append(
                f"| {row} | {m} | "
                f"{statistics.median(r['start_excess_pct'] for r in rs):.3f} | "
                f"{medians[m]:.3f} [{min(end):.3f}, {max(end):.3f}] | "
                f"{statistics.median(gain):+.3f} | {diff} | "
                f"{max(r['robot_steps'] for r in rs):,} |"
            )
        reached[row] = [m for m in methods if medians[m] <= TARGET_PCT]
        leads.setdefault("_best", []).append((row, min(medians, key=medians.get)))
    out += [""]
    best = ", ".join(f"row {r}: {m}" for r, m in leads.pop("_best"))
    out.append(f"- Lowest median end excess: {best}.")
    for m in methods[1:]:
        below = leads.get(m, [])
        out.append(
            f"- {m}: the whole paired interval below the GA's on "
            f"**{len(below)} of {len(rows)}** rows"
            + (f" ({', '.join(map(str, below))})" if below else "")
            + "."
        )
    hit = [f"row {r} ({', '.join(ms)})" for r, ms in reached.items() if ms]
    out.append(
        f"- Median at or below {TARGET_PCT} % after the extra robot-steps: "
        + ("; ".join(hit) if hit else "no row, by any method")
        + "."
    )
    out += [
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
    parser.add_argument("--seeds", type=int, default=5, help="Table 2's seeds used")
    parser.add_argument("--rows", default="1,2,3", help="Table 2 rows, from 1")
    parser.add_argument(
        "--generations", type=int, default=6, help="the budget: GA generations"
    )
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument(
        "--conclusions",
        default=None,
        help="npz of Table 2's conclusions (default: <out>/table2_conclusions.npz)",
    )
    parser.add_argument(
        "--method", default="warm_gradient_ga", help="the Table 2 method started from"
    )
    args = parser.parse_args(argv)
    _common.at_least(args, 2, "seeds")  # a paired interval needs two
    _common.at_least(args, 1, "generations", "max_steps")
    if args.quick:
        args.seeds, args.generations, args.max_steps, args.rows = 2, 1, 40, "1"
    rows = _common.table2_rows("--rows", args.rows)
    path = args.conclusions or os.path.join(args.out, "table2_conclusions.npz")
    starts = load_starts(path, args.method, rows, args.seeds)
    table2_run = starts_run(path, args.max_steps)
    _common.prepare_out(args.out)
    cfg = kdiff.preset("paper", max_steps=args.max_steps)
    key = jax.random.key(args.seed)
    lines = []
    for row in rows:
        t0 = time.perf_counter()
        lines += run_row(jax.random.fold_in(key, row.row), cfg, row, starts, args)
        print(f"[endgame] row {row.row}: {time.perf_counter() - t0:.0f} s", flush=True)
    prov = provenance.provenance(
        seed=args.seed, settings=vars(args), starts={"file": path, "run": table2_run}
    )
    md = report(lines, prov, args, jax.random.fold_in(key, 10_000))
    write_csv_atomic(
        os.path.join(args.out, "endgame.csv"),
        COLUMNS,
        [[csv_cell(r[c]) for c in COLUMNS] for r in lines],
    )
    provenance.write_text_atomic(os.path.join(args.out, "endgame.md"), md)
    provenance.write_json_atomic(
        os.path.join(args.out, "endgame_provenance.json"), prov
    )
    return lines


if __name__ == "__main__":
    _common.command_line(main, "endgame")
