"""Gradient estimators on Table 2 rows: quality, and best cost at equal budget.

Two measurements, on Table 2 rows of both presets:

1. Gradient quality at the hand-designed conclusions: the cosine between each
   estimator of :mod:`kdiff.optim.estimators` (N samples, sigma mm/s) and a
   large-sample zeroth-order reference of the evaluated (hard-gate) cost,
   with the gradients taken through the hard, smooth and straight-through
   gates; mean over repeated draws.
2. With ``--budget``: best evaluated (hard-gate) cost at equal robot-steps
   (Table 2's protocol measures this on every row): plain Adam (the
   exact gradient), smoothed first-order Adam, alpha-order Adam, K-Adam
   (:mod:`kdiff.optim.k_adam`), the memetic GA (:mod:`kdiff.optim.memetic`)
   and the GA of :mod:`kdiff.optim.genetic` with its default settings; budgets
   counted as the repo counts them (a rollout whose gradient is taken counts
   its forward steps once).

Writes results/estimator_probe_cosine.csv, results/estimator_probe_budget.csv,
results/estimator_probe.md and results/estimator_probe_provenance.json.

Usage: ``python -m experiments.estimator_probe [--quick] [--out results]``;
``--presets paper --out A`` and ``--presets khepera --out B`` in two processes,
then ``--merge A B --out results``, runs the presets side by side.
"""

from __future__ import annotations

import csv
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import kdiff
from experiments import _common
from kdiff.config import with_gradient_gate
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.model.controllers import Conclusions
from kdiff.optim import estimators, run
from kdiff.optim.genetic import default_ga_params, optimize_ga
from kdiff.optim.k_adam import k_adam
from kdiff.optim.memetic import memetic
from kdiff.optim.objective import conclusion_cost, robot_steps_per_evaluation
from kdiff.studies import protocol as fair_comparison

GATES = ("hard", "smooth", "straight_through")
COSINE_COLUMNS = ("preset", "row", "gate", "estimator", "cosine_mean", "cosine_std")
BUDGET_COLUMNS = (
    "preset",
    "row",
    "method",
    "seed",
    "robot_steps_budget",
    "robot_steps_spent",
    "best_cost",
    "unoptimised_cost",
)


def _cosine(a, b):
    return float(jnp.dot(a, b) / (jnp.linalg.norm(a) * jnp.linalg.norm(b) + 1e-30))


@functools.partial(jax.jit, static_argnames=("gate", "num_samples", "reference"))
def _estimates(key, x0, cfg, sc, gate, num_samples, sigma, gamma, reference):
    """Every estimator at ``x0`` from the same perturbations, flattened."""
    evaluated = functools.partial(conclusion_cost, config=cfg, scenario=sc)
    if reference:
        ref = estimators.zeroth_order(
            key,
            x0,
            jax.vmap(evaluated),
            num_samples=num_samples,
            sigma=sigma,
        )
        return {"reference": ravel_pytree(ref.grad)[0]}
    grad_cfg = with_gradient_gate(cfg, gate, None)
    cost = functools.partial(conclusion_cost, config=grad_cfg, scenario=sc)
    batch = estimators.vmapped_value_and_grad(cost)
    kw = {"num_samples": num_samples, "sigma": sigma}
    out = {
        "first_order": estimators.first_order(key, x0, batch),
        "smoothed_first_order": estimators.smoothed_first_order(key, x0, batch, **kw),
        "zeroth_order": estimators.zeroth_order(key, x0, jax.vmap(cost), **kw),
        "alpha_order": estimators.alpha_order(key, x0, batch, **kw),
        "alpha_order_constrained": estimators.alpha_order(
            key, x0, batch, gamma=gamma, **kw
        ),
    }
    flat = {k: ravel_pytree(v.grad)[0] for k, v in out.items()}
    flat["alpha"] = out["alpha_order"].diagnostics.alpha
    flat["alpha_constrained"] = out["alpha_order_constrained"].diagnostics.alpha
    return flat


def cosine_rows(key, preset, row, cfg, sc, x0, args):
    ref = _estimates(
        key, x0, cfg, sc, "hard", args.reference_samples, args.sigma, 0.0, True
    )["reference"]
    gamma = 0.5 * float(jnp.linalg.norm(ref))
    rows = []
    for gate in GATES:
        draws = [
            _estimates(
                jax.random.fold_in(key, 1 + r),
                x0,
                cfg,
                sc,
                gate,
                args.num_samples,
                args.sigma,
                gamma,
                False,
            )
            for r in range(args.repeats)
        ]
        for name in (
            "first_order",
            "smoothed_first_order",
            "zeroth_order",
            "alpha_order",
            "alpha_order_constrained",
        ):
            cos = np.array([_cosine(d[name], ref) for d in draws])
            rows.append((preset, row, gate, name, cos.mean(), cos.std()))
        alphas = [float(d["alpha"]) for d in draws]
        alphas_c = [float(d["alpha_constrained"]) for d in draws]
        print(
            f"  {gate}: alpha {np.mean(alphas):.3f}, "
            f"constrained {np.mean(alphas_c):.3f}",
            flush=True,
        )
    return rows


def budget_rows(key, preset, row, cfg, sc, x0, args):
    per = robot_steps_per_evaluation(cfg, sc)
    params = default_ga_params(ravel_pytree(x0)[0].shape[0])
    generations = max(
        1,
        round(
            (args.budget_rollouts - params.population_size)
            / (params.population_size - params.num_elites)
        ),
    )
    budget = per * (
        params.population_size
        + generations * (params.population_size - params.num_elites)
    )
    unopt = float(conclusion_cost(x0, cfg, sc))

    def steps_for(rollouts_per_step):
        return max(1, budget // (per * rollouts_per_step))

    n, sigma = args.num_samples, args.sigma_opt
    methods = {
        "adam_exact": dict(
            estimator="first_order", num_starts=1, evaluate_center=False
        ),
        "adam_smoothed_first_order": dict(
            estimator="smoothed_first_order",
            num_starts=1,
            num_samples=n,
            sigma_mm_s=sigma,
        ),
        "adam_alpha_order": dict(
            estimator="alpha_order", num_starts=1, num_samples=n, sigma_mm_s=sigma
        ),
        "k_adam": dict(
            estimator="smoothed_first_order",
            num_starts=args.k,
            num_samples=n // 2,
            sigma_mm_s=sigma,
        ),
    }
    rows = []
    for seed in range(args.seeds):
        skey = jax.random.fold_in(key, seed)
        t = time.time()
        ga = optimize_ga(skey, cfg, sc, num_generations=generations)
        rows.append(
            (
                preset,
                row,
                "ga",
                seed,
                budget,
                int(ga.robot_steps),
                float(ga.best_cost),
                unopt,
            )
        )
        print(f"  ga: {float(ga.best_cost):.1f} ({time.time() - t:.0f} s)", flush=True)
        for name, kw in methods.items():
            rollouts = kw["num_starts"] * (
                (kw.get("num_samples", 1) if kw["estimator"] != "first_order" else 1)
                + int(kw.get("evaluate_center", True))
            )
            steps = steps_for(rollouts)
            t = time.time()
            res = run(k_adam(cfg, sc, num_steps=steps, **kw), skey, x0, steps)
            best = fair_comparison.best_at_budget(res.history, budget)
            rows.append(
                (preset, row, name, seed, budget, res.robot_steps, float(best), unopt)
            )
            print(f"  {name}: {float(best):.1f} ({time.time() - t:.0f} s)", flush=True)
        opt = memetic(cfg, sc, x0, num_samples=n // 2, sigma_mm_s=sigma)
        per_step = opt.settings["ga"]["population_size"] - 2 + 2 * (3 * n // 2 + 1)
        steps = max(1, (budget // per - params.population_size) // per_step)
        t = time.time()
        res = run(opt, skey, x0, steps)
        best = float(res.best_cost)
        rows.append(
            (preset, row, "memetic", seed, budget, res.robot_steps, best, unopt)
        )
        print(f"  memetic: {best:.1f} ({time.time() - t:.0f} s)", flush=True)
    return rows


def _report(cos_rows, budget_rows_, prov, args) -> str:
    lines = [
        "# Gradient estimators on Table 2 rows: quality and cost at equal budget",
        "",
        f"Rows {args.rows} of Table 2, {args.max_steps}-step rollouts, the episode "
        "cost of `kdiff.optim.objective.conclusion_cost` on all 72 conclusions. "
        f"Revision {prov['git'].get('revision', '?')[:10]}, seed {args.seed}, "
        f"jax {prov['jax']}, {prov['device']}.",
        "",
        f"## Cosine to a {args.reference_samples}-sample zeroth-order reference "
        f"(hard gate, sigma {args.sigma} mm/s)",
        "",
        f"Each estimator at the hand-designed conclusions, N = {args.num_samples}, "
        f"sigma {args.sigma} mm/s, mean (std) over {args.repeats} draws; the "
        "gradient taken through each gate, the reference always of the evaluated "
        "(hard) cost. Constrained alpha: gamma = half the reference's norm.",
        "",
        "| preset | row | estimator | " + " | ".join(GATES) + " |",
        "|---|---|---|" + "---|" * len(GATES),
    ]
    table = {}
    for preset, row, gate, name, mean, std in cos_rows:
        table.setdefault((preset, row, name), {})[gate] = f"{mean:.2f} ({std:.2f})"
    for (preset, row, name), cells in table.items():
        lines.append(
            f"| {preset} | {row} | {name} | "
            + " | ".join(cells.get(g, "") for g in GATES)
            + " |"
        )
    if not budget_rows_:
        lines += [
            "",
            "The best cost at equal budget is measured by Table 2's fair "
            "comparison (table2.md); `--budget` adds this probe's own.",
        ]
        return "\n".join(lines) + "\n"
    lines += [
        "",
        "## Best evaluated cost at the GA's robot-step budget",
        "",
        f"GA: `kdiff.optim.genetic` defaults (population 64); the others spend at most "
        f"the same robot-steps; sigma {args.sigma_opt} mm/s, K = {args.k}. "
        f"Mean over {args.seeds} seed(s).",
        "",
        "| preset | row | budget (robot-steps) | unoptimised | method | best cost |",
        "|---|---|---|---|---|---|",
    ]
    groups = {}
    for preset, row, method, _seed, budget, _spent, best, unopt in budget_rows_:
        groups.setdefault((preset, row, method, budget, unopt), []).append(best)
    for (preset, row, method, budget, unopt), bests in groups.items():
        lines.append(
            f"| {preset} | {row} | {budget} | {unopt:.1f} | {method} | "
            f"{np.mean(bests):.1f} |"
        )
    return "\n".join(lines) + "\n"


def _read_rows(path, floats):
    with open(path) as fh:
        rows = list(csv.reader(fh))[1:]
    return [
        tuple(
            float(v) if i in floats else (int(v) if v.isdigit() else v)
            for i, v in enumerate(r)
        )
        for r in rows
    ]


def _merge(args) -> int:
    """Concatenate earlier runs' CSVs and write one report (their settings)."""
    cos_rows, b_rows = [], []
    for d in args.merge:
        cos_rows += _read_rows(os.path.join(d, "estimator_probe_cosine.csv"), {4, 5})
        b_rows += _read_rows(os.path.join(d, "estimator_probe_budget.csv"), {6, 7})
    with open(os.path.join(args.merge[0], "estimator_probe_provenance.json")) as fh:
        first = json.load(fh)
    for key, val in first["settings"].items():
        if key not in ("presets", "out", "merge"):
            setattr(args, key, val)
    prov = provenance.provenance(merged_from=args.merge, runs=first)
    _write(args.out, cos_rows, b_rows, prov, args)
    return 0


def _write(out, cos_rows, b_rows, prov, args) -> None:
    os.makedirs(out, exist_ok=True)
    write_csv_atomic(
        os.path.join(out, "estimator_probe_cosine.csv"),
        COSINE_COLUMNS,
        [[csv_cell(v) for v in r] for r in cos_rows],
    )
    write_csv_atomic(
        os.path.join(out, "estimator_probe_budget.csv"),
        BUDGET_COLUMNS,
        [[csv_cell(v) for v in r] for r in b_rows],
    )
    provenance.write_text_atomic(
        os.path.join(out, "estimator_probe.md"), _report(cos_rows, b_rows, prov, args)
    )
    provenance.write_json_atomic(
        os.path.join(out, "estimator_probe_provenance.json"), prov
    )


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--rows", default="5,1", help="Table 2 rows, from 1")
    parser.add_argument("--num-samples", type=int, default=16)
    parser.add_argument("--sigma", type=float, default=20.0)
    parser.add_argument("--sigma-opt", type=float, default=40.0)
    parser.add_argument("--reference-samples", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--budget-rollouts", type=int, default=1300)
    parser.add_argument("--k", type=int, default=4)
    parser.add_argument(
        "--budget",
        action="store_true",
        help="also the best cost at equal budget (slow; Table 2 measures it)",
    )
    parser.add_argument(
        "--merge",
        nargs="+",
        metavar="DIR",
        help="only merge the CSVs of earlier runs (e.g. one per preset) into --out",
    )
    args = parser.parse_args(argv)
    _common.at_least(
        args,
        1,
        "seeds",
        "max_steps",
        "reference_samples",
        "repeats",
        "budget_rollouts",
        "k",
    )
    _common.at_least(args, 2, "num_samples")
    if args.merge:
        return _merge(args)
    if args.quick:
        args.max_steps, args.reference_samples, args.repeats = 40, 16, 2
        args.num_samples, args.budget_rollouts, args.rows = 8, 130, "5"
    presets = _common.preset_list("--presets", args.presets)
    rows = _common.table2_rows("--rows", args.rows)
    _common.prepare_out(args.out)
    key = jax.random.key(args.seed)
    cos_rows, b_rows = [], []
    for preset in presets:
        cfg = kdiff.preset(preset, max_steps=args.max_steps)
        radius = float(cfg.robot.radius_mm)
        x0 = Conclusions.of(cfg.controller)
        for table_row in rows:
            row, target = table_row.row, table_row.target_mm
            obstacle = table_row.obstacle_mm
            sc = kdiff.make_scenario(
                (0.0, 0.0), target, [obstacle], robot_radius_mm=radius
            )
            rkey = jax.random.fold_in(key, row)
            print(f"[estimator_probe] {preset} row {row}", flush=True)
            cos_rows += cosine_rows(rkey, preset, row, cfg, sc, x0, args)
            if args.budget:
                b_rows += budget_rows(rkey, preset, row, cfg, sc, x0, args)
    prov = provenance.provenance(seed=args.seed, settings=vars(args))
    _write(args.out, cos_rows, b_rows, prov, args)
    return 0


if __name__ == "__main__":
    _common.command_line(main, "estimator_probe")
