"""Gradient against derivative-free as the controller grows -> results/dimension.*

Four parameter pytrees (:data:`DIMENSIONS`): the paper's 72 conclusions,
then :class:`kdiff.model.learnable.Learnable` with the memberships of 3, 5
and 7 Gaussian sets per input (102, 350 and 854 parameters; the finer
partitions start on the paper's surface, :mod:`kdiff.model.partitions`).
At each, the full-horizon gradient's Adam (:func:`kdiff.optim.full_horizon`,
deterministic: one run) against evosax's CMA-ES (separable CMA-ES above
:data:`FULL_COVARIANCE_MAX` parameters, where a full covariance update costs
more than the rollouts), ``--seeds`` seeds, in two problems:

- **Table 2 rows** (``--rows``, ``--presets``; the row definitions of
  :func:`kdiff.paper.table2`): the budget is Table 2's, the GA's rollouts of
  :func:`kdiff.optim.genetic.default_ga_params` over 22 generations, counted
  in robot-step equivalents: each value-and-gradient rollout is charged
  ``1 + r`` forward ones, ``1 + r`` measured by
  :func:`kdiff.studies.bench.value_and_grad_ratio` on that rollout
  (:func:`kdiff.studies.protocol.equivalents`); also read at equal wall time
  (the shorter run's, compilation excluded);
- **distribution fit** (``--distribution-preset``): the mean cost over fresh
  batches of random tasks (:mod:`kdiff.optim.distribution`), the smoothed
  first-order estimate's Adam (:func:`kdiff.optim.distribution_adam`) against
  :func:`kdiff.optim.distribution_es`, at the ES's robot-steps in
  equivalents; every result then scored on ``--test-n`` held-out tasks.

Writes results/dimension.csv (one row per problem x dimension x method),
dimension.md and dimension.png (:mod:`experiments.report.dimension`: the
ratio of the final costs, gradient / baseline, against the parameter count),
dimension_provenance.json, each Table 2 row's best controller as
table2_controllers/<preset>_row<N>.npz and the best distribution-trained one
as trained_controller_<preset>.npz (:mod:`kdiff.io.controller`: ``python -m
kdiff simulate --controller FILE``). Everything is computed before the first
file is written. ``--quick``: one row, two dimensions, toy budgets.
Usage: ``python -m experiments.dimension [--quick] [--out results]``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import kdiff
from experiments import _common
from experiments.report import dimension as report
from kdiff import config as kconfig
from kdiff import sim
from kdiff.analysis.outcomes import lower_bounds, summarise
from kdiff.io import controller as controller_files
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.optim import distribution as dist
from kdiff.optim.distribution_adam import distribution_adam
from kdiff.optim.distribution_es import distribution_es
from kdiff.optim.evolution import cma_es, sep_cma_es
from kdiff.optim.full_horizon import cosine_adam, full_horizon
from kdiff.optim.genetic import default_ga_params
from kdiff.optim.objective import ObjectiveWeights, conclusion_cost, population_cost
from kdiff.studies import bench, protocol

DIMENSIONS = (
    ("conclusions", 3, False),
    ("sets3", 3, True),
    ("sets5", 5, True),
    ("sets7", 7, True),
)
"""``(label, sets per input, memberships learned)`` of each pytree."""
FULL_COVARIANCE_MAX = 200
"""Above this many parameters the baseline is separable CMA-ES."""
TABLE2_GENERATIONS = 22  # Table 2's GA budget (experiments/table2.py)
MAX_STEPS = 260  # Table 2's rollouts
COLUMNS = (
    "problem",
    "preset",
    "dimension",
    "parameters",
    "method",
    "seeds",
    "ratio_vg",
    "budget_equivalents",
    "steps_run",
    "cost_at_budget",
    "cost_at_wall",
    "wall_s",
    "common_wall_s",
    "distance_mm",
    "reached",
    "collided",
    "lower_bound_mm",
    "excess_pct",
    "held_out_n",
    "success_pct",
    "path_excess_pct",
)


def baseline_name(num_params: int) -> str:
    """The derivative-free baseline at this size (see the module doc)."""
    return "cma_es" if num_params <= FULL_COVARIANCE_MAX else "sep_cma_es"


def num_params(x) -> int:
    return int(jax.flatten_util.ravel_pytree(x)[0].size)


def _stack(xs):
    return jax.tree_util.tree_map(
        lambda *a: jnp.stack([jnp.asarray(v, jnp.float32) for v in a]), *xs
    )


def _ratio(cost, x, rounds):
    r = bench.value_and_grad_ratio(cost, x, rounds=rounds, repeats=2)
    return max(1.0, float(r.median))


def _median(values) -> float:
    """np.nanmedian without its warning: NaN if every value is NaN."""
    x = np.asarray(values, float)
    x = x[~np.isnan(x)]
    return float(np.median(x)) if x.size else math.nan


def _row_of(problem, preset, label, n, method, **cells):
    """One CSV row; a non-finite number (e.g. no step ended within the
    common wall time) is left blank, never written as NaN."""
    row = dict.fromkeys(COLUMNS, "")
    row.update(problem=problem, preset=preset, dimension=label, parameters=n)
    blank = {
        k: "" for k, v in cells.items() if isinstance(v, float) and not math.isfinite(v)
    }
    row.update(method=method, **{**cells, **blank})
    return row


def table2_dimension(args, preset, label, sets, learn_memberships, rows_in, key):
    """Both methods on each row at one dimension: (csv rows, {row: best})."""
    cfg = kdiff.preset(preset, max_steps=args.max_steps, sets_per_input=sets)
    x0 = kconfig.learnable_of(cfg, memberships=learn_memberships)
    n = num_params(x0)
    radius, tol = float(cfg.robot.radius_mm), float(cfg.sim.goal_tolerance_mm)
    ga = default_ga_params()
    rollouts = ga.population_size + (ga.population_size - ga.num_elites) * (
        args.generations
    )
    budget = rollouts * args.max_steps  # robot-step equivalents
    out, best = [], {}
    ratio, fh_steps = None, None
    for row in rows_in:
        sc = kdiff.make_scenario(
            row.start_mm, row.target_mm, [row.obstacle_mm], robot_radius_mm=radius
        )
        if ratio is None:  # one rollout, the same shapes on every row
            ratio = _ratio(
                lambda p, sc=sc: conclusion_cost(p, cfg, sc), x0, args.ratio_rounds
            )
            fh_steps = max(1, int(budget // (ratio * args.max_steps)))
        problem = (cfg, sc, ObjectiveWeights())
        keys = [jax.random.fold_in(key, s) for s in range(args.seeds)]
        fh = full_horizon(cfg, sc, optimizer=cosine_adam(5.0, fh_steps))
        grad = protocol.run_seeds(fh, keys[:1], x0, fh_steps, problem=problem)
        make = cma_es if baseline_name(n) == "cma_es" else sep_cma_es
        es = make(cfg, sc, x0, population_size=args.population, sigma_mm_s=16.0)
        generations = max(1, math.ceil((rollouts - 1) / args.population))
        base = protocol.run_seeds(es, keys, x0, generations, problem=problem)
        at_budget = {
            "full_horizon": protocol.best_at_equivalents(grad.history, budget, ratio),
            baseline_name(n): protocol.best_at_equivalents(base.history, budget, 1.0),
        }
        walls = {
            "full_horizon": float(grad.history["wall_s"][0, -1]),
            baseline_name(n): float(np.median(base.history["wall_s"][:, -1])),
        }
        common = min(walls.values())
        at_wall = {
            "full_horizon": protocol.best_at_time(grad.history, common),
            baseline_name(n): protocol.best_at_time(base.history, common),
        }
        finals = {"full_horizon": grad.best, baseline_name(n): base.best}
        lb = _common.lower_bound_mm(
            row.start_mm[:2], row.target_mm, row.obstacle_mm, radius, tol
        )
        candidates = [c for m in finals for c in finals[m]]
        batch = jax.tree_util.tree_map(lambda a: a[None], sc)
        _, m = sim.rollout_learnable(cfg, batch, _stack(candidates), record=False)
        m = jax.device_get(m)
        costs = [float(c) for c in np.concatenate(
            [grad.history["best_cost"][:, -1], base.history["best_cost"][:, -1]]
        )]  # fmt: skip
        i_best = int(np.argmin(costs))
        best[row.row] = (cfg, candidates[i_best], costs[i_best], label, n)
        i = 0
        for method, runs in finals.items():
            k = slice(i, i + len(runs))
            i += len(runs)
            dist_mm = float(np.mean(m.path_length_mm[k, 0]))
            out.append(
                _row_of(
                    f"table2_row{row.row}",
                    preset,
                    label,
                    n,
                    method,
                    seeds=len(runs),
                    ratio_vg=ratio if method == "full_horizon" else 1.0,
                    budget_equivalents=budget,
                    steps_run=grad.robot_steps
                    if method == "full_horizon"
                    else base.robot_steps,  # fmt: skip
                    cost_at_budget=_median(at_budget[method]),
                    cost_at_wall=_median(at_wall[method]),
                    wall_s=walls[method],
                    common_wall_s=common,
                    distance_mm=dist_mm,
                    reached=bool(np.all(m.reached[k, 0])),
                    collided=bool(np.any(m.collided[k, 0])),
                    lower_bound_mm=lb,
                    excess_pct=100.0 * (dist_mm / lb - 1.0),
                )
            )
        print(
            f"[dimension] {preset} row {row.row} {label} ({n} parameters, 1 + r = "
            f"{ratio:.2f}): full_horizon {out[-2]['cost_at_budget']:.2f}, "
            f"{out[-1]['method']} {out[-1]['cost_at_budget']:.2f}",
            flush=True,
        )
    return out, best


def distribution_dimension(args, label, sets, learn_memberships, tasks, key):
    """Both methods' distribution fits at one dimension, scored held out."""
    preset = args.distribution_preset
    pool, validation, test, lb = tasks
    cfg = kdiff.preset(preset, max_steps=args.distribution_steps, sets_per_input=sets)
    x0 = kconfig.learnable_of(cfg, memberships=learn_memberships)
    n = num_params(x0)
    es_per_step = args.population * args.es_batch
    samples = args.num_samples
    batch = max(1, es_per_step // samples)
    train = dist.take(pool, slice(0, batch))
    pop = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (samples,) + jnp.shape(a)), x0
    )
    ratio = _ratio(
        lambda p: jnp.sum(population_cost(p, cfg, train)), pop, args.ratio_rounds
    )
    t = cfg.sim.max_steps
    v = validation.start.shape[0] * t
    baseline = baseline_name(n)
    es = distribution_es(
        cfg,
        pool,
        validation,
        batch_size=args.es_batch,
        algorithm=baseline,
        population_size=args.population,
        sigma_mm_s=16.0,
    )
    keys = [jax.random.fold_in(key, s) for s in range(args.seeds)]
    base = protocol.run_seeds(es, keys, x0, args.es_generations)
    # The gradient gets the ES's robot-steps in equivalents (Adam's init
    # simulates nothing; each of its steps validates as the ES's do).
    budget = float(base.robot_steps)
    per_grad_step = samples * batch * t * ratio + v
    grad_steps = max(1, int(budget // per_grad_step))
    adam = distribution_adam(
        cfg,
        pool,
        validation,
        batch_size=batch,
        num_samples=samples,
        sigma_mm_s=10.0,
        learning_rate=2.0,
        decay_steps=grad_steps + 1,
        estimator="smoothed_first_order",
        gradient_gate="straight_through",
        max_sample_norm=10.0,
    )
    grad = protocol.run_seeds(adam, keys[:1], x0, grad_steps)
    at_budget = {
        "smoothed_first_order": protocol.best_at_equivalents(
            grad.history, budget, ratio
        ),
        baseline: protocol.best_at_equivalents(base.history, budget, 1.0),
    }
    walls = {
        "smoothed_first_order": float(grad.history["wall_s"][0, -1]),
        baseline: float(np.median(base.history["wall_s"][:, -1])),
    }
    common = min(walls.values())
    at_wall = {
        "smoothed_first_order": protocol.best_at_time(grad.history, common),
        baseline: protocol.best_at_time(base.history, common),
    }
    finals = {"default": [x0], "smoothed_first_order": grad.best, baseline: base.best}
    candidates = [c for m in finals for c in finals[m]]
    _, metrics = sim.rollout_learnable(cfg, test, _stack(candidates), record=False)
    metrics = jax.device_get(metrics)._asdict()
    out, i, scored = [], 0, []
    for method, runs in finals.items():
        summaries = []
        for _ in runs:
            one = {k: np.asarray(val[i]) for k, val in metrics.items()}
            summaries.append(summarise(jax.random.key(i), one, lb))
            i += 1
        success = 100.0 * float(np.mean([s["success"].estimate for s in summaries]))
        excess = [s["excess"].estimate for s in summaries if s["excess"] is not None]
        excess = float(np.mean(excess)) if excess else float("nan")
        for r, s in zip(runs, summaries, strict=True):
            scored.append((method, r, s))
        out.append(
            _row_of(
                "distribution",
                preset,
                label,
                n,
                method,
                seeds=len(runs),
                ratio_vg={"smoothed_first_order": ratio, "default": ""}.get(
                    method, 1.0
                ),
                budget_equivalents=budget if method != "default" else "",
                steps_run=""
                if method == "default"
                else (grad if method == "smoothed_first_order" else base).robot_steps,
                cost_at_budget=""
                if method == "default"
                else _median(at_budget[method]),
                cost_at_wall="" if method == "default" else _median(at_wall[method]),
                wall_s="" if method == "default" else walls[method],
                common_wall_s="" if method == "default" else common,
                held_out_n=int(test.start.shape[0]),
                success_pct=success,
                path_excess_pct=excess,
            )
        )
    print(
        f"[dimension] distribution {label} ({n} parameters, 1 + r = {ratio:.2f}): "
        f"first order {out[1]['cost_at_budget']:.2f}, {baseline} "
        f"{out[2]['cost_at_budget']:.2f}",
        flush=True,
    )
    # The saved controller is chosen by validation cost, never held out.
    trained = [
        (float(r_cost), method, r)
        for method, runs, hist in (
            ("smoothed_first_order", grad.best, grad.history),
            (baseline, base.best, base.history),
        )
        for r, r_cost in zip(runs, hist["best_cost"][:, -1], strict=True)
    ]
    return out, (cfg, label, n, min(trained, key=lambda t: t[0]))


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", default="2", help="Table 2 rows, e.g. 2,3")
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--seeds", type=int, default=2, help="baseline seeds")
    parser.add_argument("--generations", type=int, default=TABLE2_GENERATIONS)
    parser.add_argument("--max-steps", type=int, default=MAX_STEPS)
    parser.add_argument("--population", type=int, default=16)
    parser.add_argument("--ratio-rounds", type=int, default=2)
    parser.add_argument("--distribution-preset", default="khepera")
    parser.add_argument("--distribution-steps", type=int, default=dist.MAX_STEPS)
    parser.add_argument("--es-generations", type=int, default=60)
    parser.add_argument("--es-batch", type=int, default=4)
    parser.add_argument("--num-samples", type=int, default=8)
    parser.add_argument("--pool-n", type=int, default=1024)
    parser.add_argument("--validation-n", type=int, default=64)
    parser.add_argument("--test-n", type=int, default=1000)
    parser.add_argument("--lb-subsample", type=int, default=300)
    parser.add_argument("--dimensions", default=",".join(d[0] for d in DIMENSIONS))
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="rewrite dimension.md/png from dimension.csv and its provenance",
    )
    parser.add_argument(
        "--distribution-dimensions",
        default="conclusions,sets3,sets5",
        help="of the distribution fit (sets7's 400-step kernels cost minutes)",
    )
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "seeds", "generations", "max_steps", "es_generations")
    _common.at_least(args, 1, "es_batch", "test_n", "validation_n", "lb_subsample")
    _common.at_least(args, 2, "population", "num_samples", "pool_n")
    _common.at_least(args, 1, "ratio_rounds", "distribution_steps")
    if args.num_samples % 2:
        raise _common.UsageError(
            f"--num-samples must be even (antithetic pairs), got {args.num_samples}"
        )
    rows_in = _common.table2_rows("--rows", args.rows)
    presets = _common.preset_list("--presets", args.presets)
    _common.preset_list("--distribution-preset", args.distribution_preset)
    known = {d[0]: d for d in DIMENSIONS}
    wanted = [p.strip() for p in args.dimensions.split(",")]
    if [w for w in wanted if w not in known]:
        raise _common.UsageError(
            f"--dimensions: expected some of {tuple(known)}, got {args.dimensions!r}"
        )
    dims = [known[w] for w in wanted]
    wanted = [p.strip() for p in args.distribution_dimensions.split(",")]
    if [w for w in wanted if w not in known]:
        raise _common.UsageError(
            f"--distribution-dimensions: expected some of {tuple(known)}, got "
            f"{args.distribution_dimensions!r}"
        )
    dist_dims = [known[w] for w in wanted]
    _common.prepare_out(args.out)
    if args.report_only:
        with open(os.path.join(args.out, "dimension_provenance.json")) as fh:
            prov = json.load(fh)
        with open(os.path.join(args.out, "dimension.csv")) as fh:
            table = list(csv.DictReader(fh))
        report.write(args.out, table, prov)
        return table
    if args.quick:
        # One learnable dimension: the Learnable path of every piece.
        rows_in, presets, dims = rows_in[:1], presets[:1], [DIMENSIONS[1]]
        dist_dims = dims
        # The paper preset's kernels compile fastest (compilation is most of
        # a toy run's time), so the toy distribution fit runs it too.
        args.distribution_preset = "paper"
        args.generations, args.max_steps, args.seeds = 1, 20, 2
        args.distribution_steps, args.es_generations = 20, 4
        args.pool_n, args.validation_n, args.test_n, args.lb_subsample = 16, 4, 8, 4
        args.population, args.es_batch, args.num_samples, args.ratio_rounds = 4, 2, 4, 1
    t0 = time.perf_counter()
    key = jax.random.key(args.seed)
    table, saved_rows, trained = [], {}, []
    for preset in presets:
        for label, sets, learn in dims:
            jax.clear_caches()
            rows, best = table2_dimension(
                args, preset, label, sets, learn, rows_in, jax.random.fold_in(key, 1)
            )
            table += rows
            for r, b in best.items():
                if (preset, r) not in saved_rows or b[2] < saved_rows[(preset, r)][2]:
                    saved_rows[(preset, r)] = b
    k_pool, k_val, k_test, k_run = jax.random.split(jax.random.key(args.seed + 1), 4)
    test = dist.random_tasks(k_test, args.test_n)
    lb_n = min(args.lb_subsample, args.test_n)
    radius = float(kdiff.preset(args.distribution_preset).robot.radius_mm)
    tol = float(kdiff.preset(args.distribution_preset).sim.goal_tolerance_mm)
    tasks = (
        dist.random_tasks(k_pool, args.pool_n),
        dist.random_tasks(k_val, args.validation_n),
        test,
        lower_bounds(dist.take(test, slice(0, lb_n)), radius, tol),
    )
    for label, sets, learn in dist_dims:
        jax.clear_caches()
        rows, fitted = distribution_dimension(args, label, sets, learn, tasks, k_run)
        table += rows
        trained.append(fitted)
    wall = time.perf_counter() - t0
    prov = provenance.provenance(
        seed=args.seed,
        rows=[r.row for r in rows_in],
        presets=presets,
        dimensions=[d[0] for d in dims],
        distribution_dimensions=[d[0] for d in dist_dims],
        seeds=args.seeds,
        generations=args.generations,
        max_steps=args.max_steps,
        population=args.population,
        distribution=dict(
            preset=args.distribution_preset,
            max_steps=args.distribution_steps,
            es_generations=args.es_generations,
            es_batch=args.es_batch,
            num_samples=args.num_samples,
            pool_n=args.pool_n,
            validation_n=args.validation_n,
            test_n=args.test_n,
            lb_subsample=lb_n,
        ),
        quick=args.quick,
        wall_s=wall,
        timings_s={"total": wall},
    )
    # Everything is computed: now the files, each written atomically.
    files = {}
    for (preset, r), (cfg, x, cost, label, n) in saved_rows.items():
        files[os.path.join("table2_controllers", f"{preset}_row{r}.npz")] = (
            kconfig.with_parameters(cfg, x),
            dict(preset=preset, row=r, dimension=label, parameters=n, cost=cost),
        )
    cfg, label, n, (cost, method, x) = min(trained, key=lambda t: t[3][0])
    files[f"trained_controller_{args.distribution_preset}.npz"] = (
        kconfig.with_parameters(cfg, x),
        dict(
            preset=args.distribution_preset,
            dimension=label,
            parameters=n,
            method=method,
            validation_cost=cost,
        ),
    )
    os.makedirs(os.path.join(args.out, "table2_controllers"), exist_ok=True)
    for name, (c, meta) in files.items():
        meta.update(git=prov["git"]["revision"], quick=args.quick)
        controller_files.save_controller(os.path.join(args.out, name), c, metadata=meta)
    write_csv_atomic(
        os.path.join(args.out, "dimension.csv"),
        COLUMNS,
        ([csv_cell(r[c]) for c in COLUMNS] for r in table),
    )
    prov["controllers"] = sorted(files)
    prov["trained"] = dict(dimension=label, method=method, validation_cost=cost)
    provenance.write_json_atomic(
        os.path.join(args.out, "dimension_provenance.json"), prov
    )
    report.write(args.out, table, prov)
    print(f"[dimension] {wall:.1f} s -> {args.out}/dimension.md", flush=True)
    return table


if __name__ == "__main__":
    _common.command_line(main, "dimension")
