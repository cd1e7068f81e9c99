"""Reproduce Table 2: distances with and without optimisation -> results/table2.*

For each preset, first chooses one method of each gradient family
(:data:`FAMILIES`: ``batched_gradient``, K Adam runs on smoothed gradients;
``memetic_gradient``, the GA with its best individuals refined by gradient
steps; ``gradient_ga``, the GA with a line search along its best individual's
gradient in a few child slots; ``warm_gradient_ga``, the full-horizon
gradient's Adam for a few steps, then a gradient GA from its best) by
:func:`kdiff.studies.protocol.tune` over its candidates on random tasks with
a fixed seed, not Table 2's rows. Then for
each of the paper's five Table 2 scenarios runs the unoptimised controller,
the paper's online gradient rule, the full-horizon gradient, the GA
(:func:`kdiff.optim.genetic.default_ga_params`, ``--seeds`` seeds; evosax's SimpleGA
as an outside check when installed) and the four chosen gradient methods
(the GA's seeds and exactly its robot-steps:
:func:`kdiff.studies.protocol.common_generations`) through
:func:`kdiff.studies.compare.compare_methods`, and writes

- results/table2.csv: one row per scenario x preset x method;
- results/table2_protocol.csv: per row, preset and budget (robot-steps, and
  the GA's wall time) the medians over seeds and the paired bootstrap
  interval against the GA; results/table2_tuning.csv: the tuning runs;
- results/table2_long.csv: the long budget (the GA and the best gradient
  method of Table 2's budget, both run again, from the same seeds, to the
  robot-steps of ``--long-generations`` GA generations): medians, the paired
  interval and the excess over the lower bound;
- results/table2_conclusions.npz: the optimised conclusions of every row
  (key ``preset/rowI/method[/seedS]/avoid|goal``) so any row re-simulates;
  results/table2_histories.npz: the best-cost histories;
- through :mod:`experiments.report.table2`: results/table2.md,
  results/table2_fig12.png, results/table2_convergence.png.

Usage: ``python -m experiments.table2 [--quick] [--out results]``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import time

import jax
import numpy as np

import kdiff
from experiments import _common
from experiments.report import table2 as report
from kdiff.analysis import lower_bound as shortest_path
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.model.controllers import Conclusions
from kdiff.optim.genetic import default_ga_params, genetic
from kdiff.optim.objective import ObjectiveWeights
from kdiff.paper import TABLE2_CSV as PAPER_CSV
from kdiff.studies import compare
from kdiff.studies import protocol as fair_comparison

PAPER_COLUMN = {
    "unoptimised": 2,
    "online_gradient": 3,
    "full_horizon_gradient": 3,
    "ga": 4,
    "evosax_ga": 4,
    "batched_gradient": 3,
    "memetic_gradient": 3,
    "gradient_ga": 3,
    "gradient_ga_random": 4,
    "warm_gradient_ga": 3,
}
_K_ADAM = fair_comparison.GradientSpec
_MEMETIC = fair_comparison.MemeticSpec
_GGA = fair_comparison.GradientGASpec
_WARM = fair_comparison.WarmStartSpec
# Candidates per gradient family, tuned on random tasks. Batched: randomized
# smoothing with the straight-through gate (the estimator probe,
# results/estimator_probe.md: best on khepera). Memetic: two individuals
# refined per generation by 62 rollouts, as many as the generation's
# children, so every candidate of both families
# spends a whole number of steps in the GA's 22 generations (371,280
# robot-steps at 260 steps a rollout). Gradient GA: the GA whose rollouts
# also return their gradients, a line search along the best individual's
# gradient in 2-4 of its 62 child slots (the GA's budget exactly), one way or
# both ways along the gradient's line.
FAMILIES = {
    "batched_gradient": (
        _K_ADAM("sfo_s20_n16_k1_lr4", sigma_mm_s=20.0),
        _K_ADAM("sfo_s40_n16_k1_lr4", sigma_mm_s=40.0),
        _K_ADAM("sfo_s40_n6_k2_lr4", num_samples=6, num_starts=2),
    ),
    "memetic_gradient": (
        _MEMETIC("mem_r2_5x6_s40_lr8", num_refined=2, refine_steps=5),
        _MEMETIC("mem_r2_5x6_s20_lr8", num_refined=2, refine_steps=5, sigma_mm_s=20.0),
        _MEMETIC("mem_r2_3x10_s40_lr8", num_refined=2, refine_steps=3, num_samples=10),
    ),
    "gradient_ga": (
        _GGA("gga_l2_s2-16", num_line_search=2, step_range_mm_s=(2.0, 16.0)),
        _GGA("gga_l3_s2-32", num_line_search=3, step_range_mm_s=(2.0, 32.0)),
        _GGA("gga_l4_s1-64", num_line_search=4, step_range_mm_s=(1.0, 64.0)),
        _GGA(
            "gga_l4_pm_s2-16",
            num_line_search=4,
            step_range_mm_s=(2.0, 16.0),
            both_signs=True,
        ),
        # Short steps: on paper-preset development tasks the gradient beat
        # its random-direction control only at steps of 0.25-4 mm/s.
        _GGA("gga_l4_s0.25-4", num_line_search=4, step_range_mm_s=(0.25, 4.0)),
    ),
    # Warm start: the full-horizon gradient's Adam for 124 or 248 steps (2 or
    # 4 generations' worth of rollouts), then a gradient GA from its best in
    # 2 or 4 fewer generations (the GA's budget exactly).
    "warm_gradient_ga": (
        _WARM(
            "warm124_gga_l4_s0.25-4",
            then=_GGA("g", num_line_search=4, step_range_mm_s=(0.25, 4.0)),
        ),
        _WARM(
            "warm124_gga_l4_pm_s2-16",
            then=_GGA(
                "g", num_line_search=4, step_range_mm_s=(2.0, 16.0), both_signs=True
            ),
        ),
        _WARM(
            "warm248_gga_l4_pm_s2-16",
            first_steps=248,
            then=_GGA(
                "g", num_line_search=4, step_range_mm_s=(2.0, 16.0), both_signs=True
            ),
        ),
        # Two anchors: half the GA's first population around the defaults,
        # so it keeps their basin where the gradient's plateau is worse.
        _WARM(
            "warm124_gga_l4_s0.25-4_2a",
            then=_GGA("g", num_line_search=4, step_range_mm_s=(0.25, 4.0)),
            two_anchors=True,
        ),
        _WARM(
            "warm248_gga_l4_pm_s2-16_2a",
            first_steps=248,
            then=_GGA(
                "g", num_line_search=4, step_range_mm_s=(2.0, 16.0), both_signs=True
            ),
            two_anchors=True,
        ),
        # The same two, their GA's first population spread 128 mm/s around
        # the anchors (16x the mutation std): the gradient ends on a plateau
        # where the mutation's neighbourhood is flat. On 12 khepera
        # development tasks (seed 4242, 5 seeds) the 248-step one's mean
        # relative cost fell from 0.852 to 0.843, at or below on 11 of 12;
        # on paper tasks the 124-step one moved by 0.001 (0.941).
        _WARM(
            "warm124_gga_l4_s0.25-4_2a_i128",
            then=_GGA(
                "g",
                num_line_search=4,
                step_range_mm_s=(0.25, 4.0),
                init_std_mm_s=128.0,
            ),
            two_anchors=True,
        ),
        _WARM(
            "warm248_gga_l4_pm_s2-16_2a_i128",
            first_steps=248,
            then=_GGA(
                "g",
                num_line_search=4,
                step_range_mm_s=(2.0, 16.0),
                both_signs=True,
                init_std_mm_s=128.0,
            ),
            two_anchors=True,
        ),
    ),
}
GRADIENTS = tuple(FAMILIES)
# The control of the chosen gradient_ga: its line search along a random
# direction instead of the gradient (everything else equal). Not a gradient
# method: it is reported beside the others but never chosen as the best.
CONTROL = "gradient_ga_random"
BUDGETS = (50_000, 320_000)  # read-off budgets below the largest (robot-steps)
# The long budget: the GA and the best gradient method at Table 2's budget
# (report.best_method), again with the same seeds, to --long-generations GA
# generations (124: about 2e6 robot-steps, the largest budget the
# gradient-method targets name), so the results say whether the gradient's
# lead at Table 2's budget lasts and whether 0.5% above the lower bound is
# within reach of either.
TUNING_SEED = 1234  # random tuning tasks, never Table 2's rows
TUNING_TASKS = 3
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
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--seeds", type=int, default=5, help="GA/gradient seeds")
    parser.add_argument(
        "--generations", type=int, default=22, help="at least this many GA generations"
    )
    parser.add_argument(
        "--long-generations",
        type=int,
        default=124,
        help="GA generations of the long-budget comparison (0: none)",
    )
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "max_steps", "generations")
    _common.at_least(args, 2, "seeds")  # a paired interval needs two
    _common.at_least(args, 0, "long_generations")
    if 0 < args.long_generations <= args.generations:
        raise _common.UsageError(
            "--long-generations must be 0 (none) or more than --generations "
            f"({args.generations}), got {args.long_generations}"
        )
    presets = _common.preset_list("--presets", args.presets)
    _common.prepare_out(args.out)
    rows_in = load_paper_rows()
    ga_params = default_ga_params()
    families, budgets_read, tasks = FAMILIES, BUDGETS, TUNING_TASKS
    max_steps = args.max_steps
    online_budget = {}
    if args.quick:
        rows_in = rows_in[:1]
        online_budget = dict(online_eps=(0.01,), online_episodes=1)
        ga_params = default_ga_params(population_size=6)
        families = {
            "batched_gradient": (
                _K_ADAM("sfo_n4", num_samples=4),
                _K_ADAM("sfo_n2", num_samples=2),
            ),
            "memetic_gradient": (
                _MEMETIC("mem_q", refine_steps=1, num_samples=2, ga_params=ga_params),
            ),
            "gradient_ga": (_GGA("gga_q", num_line_search=1, ga_params=ga_params),),
            "warm_gradient_ga": (
                _WARM(
                    "warm_q",
                    first_steps=4,
                    then=_GGA("g", num_line_search=1, ga_params=ga_params),
                    two_anchors=True,
                ),
            ),
        }
        budgets_read, tasks = (200,), 1
        args.generations, max_steps = 2, 40
        args.long_generations = min(args.long_generations, 4)
    t_start = time.perf_counter()
    work, seconds = [], {}
    table, saved, fig_runs, histories, protocol = [], {}, [], [], []
    pending, long = [], []
    tuning, chosen, tuning_rows = {}, {}, []
    key = jax.random.key(args.seed)
    for preset in presets:
        jax.clear_caches()  # the last preset's kernels: memory mappings only
        cfg = kdiff.preset(preset, max_steps=max_steps)
        radius = float(cfg.robot.radius_mm)
        tol = float(cfg.sim.goal_tolerance_mm)
        specs, tuning[preset] = {}, {}
        t0 = time.perf_counter()
        for family, candidates in families.items():
            works = []
            spec, tuning[preset][family] = _tune(
                cfg, candidates, tasks, radius, ga_params, args, works
            )
            work += _work(preset, f"tuning {family}", works, max_steps)
            chosen.setdefault(preset, {})[family] = spec.name
            tuning_rows += [
                dict(preset=preset, family=family, **r)
                for r in tuning[preset][family]["records"]
            ]
            specs[family] = dataclasses.replace(spec, name=family)
        seconds[f"{preset}/tuning"] = time.perf_counter() - t0
        controls = {}
        if "gradient_ga" in specs:
            controls[CONTROL] = dataclasses.replace(
                specs["gradient_ga"], name=CONTROL, direction="random"
            )
        one = _one(tasks_of(cfg, 1, radius))
        generations = fair_comparison.common_generations(
            ga_params,
            args.generations,
            [
                (
                    g.robot_steps_per_step(cfg, one) // max_steps,
                    g.initial_robot_steps(cfg, one) // max_steps,
                )
                for g in specs.values()
            ],
        )
        budgets = compare.Budgets(
            **online_budget,
            full_horizon_iterations=3 if args.quick else 200,
            ga_generations=generations,
            ga_params=ga_params,
            ga_seeds=args.seeds,
            evosax=not args.quick,
        )
        print(f"[table2] {preset}: chose {chosen[preset]}; {budgets!r}", flush=True)
        scenarios = [
            kdiff.make_scenario((0.0, 0.0), target, [obstacle], robot_radius_mm=radius)
            for target, obstacle, *_ in rows_in
        ]
        print(f"[table2] {preset}: {len(scenarios)} rows, batched", flush=True)
        t0 = time.perf_counter()
        works = []
        results = compare.compare_rows(
            [jax.random.fold_in(key, i) for i in range(len(scenarios))],
            cfg,
            scenarios,
            budgets,
            gradients=(*specs.values(), *controls.values()),
            works=works,
        )
        work += _work(preset, "rows", works, max_steps)
        seconds[f"{preset}/rows"] = time.perf_counter() - t0
        for i, (target, obstacle, *paper) in enumerate(rows_in):
            scenario, res = scenarios[i], results[i]
            lb = lower_bound_mm(target, obstacle, radius, tol)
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
                *GRADIENTS,
                CONTROL,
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
                    for name in r.conclusions.adapted:
                        saved[f"{tag}/{name}"] = getattr(r.conclusions, name)
            names = (*specs, *controls)
            histories.append(_history(preset, i, lb, res, names))
            protocol += _protocol(key, preset, i, res, budgets_read, names)
            pending.append((preset, i, lb, cfg, scenario, specs, budgets))
            if preset == "paper" and len(fig_runs) < 2:
                fig_runs.append(_paths(preset, i, cfg, scenario, res))
    largest = max(int(h["ga_robot_steps"][-1]) for h in histories)
    best = report.best_method(protocol, GRADIENTS, largest)
    for n, preset in enumerate(dict.fromkeys(p[0] for p in pending)):
        if not args.long_generations:
            break
        if n:
            jax.clear_caches()
        t0 = time.perf_counter()
        works = []
        rows = [p for p in pending if p[0] == preset]
        long += _long(key, rows, best, args, works)
        work += _work(preset, "long budget", works, rows[0][3].sim.max_steps)
        seconds[f"{preset}/long"] = time.perf_counter() - t0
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
    flat = {
        f"{h['preset']}/row{h['row']}/{k}": v
        for h in histories
        for k, v in h.items()
        if isinstance(v, np.ndarray)
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **flat)
    provenance.write_bytes_atomic(
        os.path.join(args.out, "table2_histories.npz"), buf.getvalue()
    )
    _write_rows(os.path.join(args.out, "table2_protocol.csv"), protocol)
    _write_rows(os.path.join(args.out, "table2_tuning.csv"), tuning_rows)
    _write_rows(os.path.join(args.out, "table2_long.csv"), long)
    prov = provenance.provenance(
        seed=args.seed,
        max_steps=max_steps,
        budgets=repr(budgets),
        read_off_budgets=list(budgets_read),
        long_generations=args.long_generations,
        long_method=best if long else None,
        chosen=chosen,
        quick=args.quick,
        work=work,
        timings_s={**seconds, "total": time.perf_counter() - t_start},
    )
    provenance.write_json_atomic(os.path.join(args.out, "table2_provenance.json"), prov)
    report.path_figure(os.path.join(args.out, "table2_fig12.png"), fig_runs)
    report.convergence_figure(
        os.path.join(args.out, "table2_convergence.png"), histories, GRADIENTS
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "table2.md"),
        report.markdown(
            table, protocol, tuning, chosen, budgets, largest, prov, GRADIENTS, long
        ),
    )
    print(f"[table2] wrote {args.out}/table2.csv, table2.md", flush=True)
    return table


def tasks_of(config, num, radius_mm):
    """The fixed random tuning tasks (never Table 2's rows)."""
    return kdiff.world.random_scenarios(
        jax.random.key(TUNING_SEED),
        num,
        num_obstacles=(1, 1),
        robot_radius_mm=radius_mm,
    )


def _one(batch, i=0):
    return jax.tree_util.tree_map(lambda x: x[i], batch)


def _tune(cfg, candidates, num_tasks, radius, ga_params, args, works):
    """Choose the gradient method on random tasks, at the GA's budget there."""
    batch = tasks_of(cfg, num_tasks, radius)
    scenarios = [_one(batch, t) for t in range(num_tasks)]
    per_eval = cfg.sim.max_steps
    budget = (
        ga_params.population_size
        + (ga_params.population_size - ga_params.num_elites) * args.generations
    ) * per_eval
    spec, records = fair_comparison.tune(
        jax.random.key(TUNING_SEED),
        candidates,
        cfg,
        scenarios,
        budget,
        batched=True,
        works=works,
    )
    scores = {}
    for r in records:
        scores.setdefault(r["candidate"], []).append(r["best_cost"] / r["start_cost"])
    print(f"[table2] tuning: { ({k: np.mean(v) for k, v in scores.items()}) }")
    return spec, {
        "records": records,
        "scores": [(k, float(np.mean(v))) for k, v in scores.items()],
        "budget": budget,
    }


def _history(preset, i, lb, res, gradients):
    """The best-cost histories of one row: GA, full horizon, gradient methods."""
    fh = res["full_horizon_gradient"].history
    out = {
        "preset": preset,
        "row": i + 1,
        "lower_bound_mm": lb,
        "full_horizon_robot_steps": np.asarray(fh["robot_steps"], float),
        "full_horizon_best": np.asarray(fh["best_cost"]),
    }
    for name in ("ga", *gradients):
        h = res[f"{name}_history"]
        out[f"{name}_robot_steps"] = h["robot_steps"]
        out[f"{name}_best"] = h["best_cost"]
        out[f"{name}_wall_s"] = h["wall_s"]
    return out


def _protocol(key, preset, i, res, budgets_read, gradients):
    """Per gradient method: medians and paired intervals at each budget and
    at the GA's wall time."""
    gh = res["ga_history"]
    fh = res["full_horizon_gradient"].history
    largest = int(gh["robot_steps"][-1])
    points = [(str(b), b) for b in budgets_read if b < largest] + [
        (str(largest), largest)
    ]
    ga_wall = float(np.median(gh["wall_s"][:, -1]))
    out = []
    k = jax.random.fold_in(jax.random.fold_in(key, 7919), i)
    for name in gradients:
        dh = res[f"{name}_history"]
        for label, b in [*points, ("wall=GA", None)]:
            if b is None:
                ga = gh["best_cost"][:, -1]
                grad = fair_comparison.best_at_time(dh, ga_wall)
                fh_cost = np.nan
            else:
                ga = fair_comparison.best_at_budget(gh, b)
                grad = fair_comparison.best_at_budget(dh, b)
                fh_cost = float(fair_comparison.best_at_budget(fh, b))
                if b > fh["robot_steps"][-1]:
                    fh_cost = np.nan
            out.append(
                {
                    "preset": preset,
                    "row": i + 1,
                    "method": name,
                    "budget": label,
                    "ga_median": _median(ga),
                    "gradient_median": _median(grad),
                    "difference": _paired(k, grad, ga),
                    "full_horizon": fh_cost,
                    "ga_wall_s": ga_wall,
                    "gradient_wall_s": float(np.median(dh["wall_s"][:, -1])),
                }
            )
    return out


def _long(key, rows, best, args, works):
    """The long budget of one preset's rows (``pending`` entries): the GA to
    ``args.long_generations`` generations and the gradient method ``best``
    to its robot-steps, with the main comparison's seed keys, each method's
    rows x seeds as one batch; per row the medians, the paired interval and
    the excess of the best evaluated costs over the row's lower bound."""
    preset, _, _, cfg, _, specs, budgets = rows[0]
    spec = specs[best]
    x0 = Conclusions.of(cfg.controller)
    problems = [(cfg, r[4], ObjectiveWeights()) for r in rows]
    keys = [compare.seed_keys(jax.random.fold_in(key, r[1]), budgets) for r in rows]
    print(
        f"[table2] {preset}, long budget: the GA ({args.long_generations} "
        f"generations) and {spec.name}, {len(rows)} rows as one batch",
        flush=True,
    )
    ga_opts = [genetic(cfg, r[4], budgets.ga_params) for r in rows]
    ga_runs = fair_comparison.run_batched(
        ga_opts, keys, x0, args.long_generations, problems=problems
    )
    works.append(("ga", ga_runs[0].work))
    budget = ga_runs[0].robot_steps
    (n,) = {spec.num_steps(cfg, r[4], budget) for r in rows}
    opts = [spec.optimizer(cfg, r[4], n, ObjectiveWeights(), x0=x0) for r in rows]
    grad_runs = fair_comparison.run_batched(opts, keys, x0, n, problems=problems)
    works.append((spec.name, grad_runs[0].work))
    out = []
    for (_, i, lb, *_), ga_run, runs in zip(rows, ga_runs, grad_runs, strict=True):
        ga = ga_run.history["best_cost"][:, -1]
        grad = fair_comparison.best_at_budget(runs.history, budget)
        found = np.nanmin(np.concatenate([ga, grad]))
        k = jax.random.fold_in(jax.random.fold_in(key, 104729), i)
        out.append(
            {
                "preset": preset,
                "row": i + 1,
                "method": spec.name,
                "budget": budget,
                "gradient_robot_steps": runs.robot_steps,
                "lower_bound_mm": lb,
                "ga_median": _median(ga),
                "gradient_median": _median(grad),
                "difference": _paired(k, grad, ga),
                "ga_excess_pct": 100.0 * (_median(ga) / lb - 1.0),
                "gradient_excess_pct": 100.0 * (_median(grad) / lb - 1.0),
                "best_found_excess_pct": 100.0 * (found / lb - 1.0),
            }
        )
    return out


def _work(preset, part, works, max_steps):
    """Provenance records of the batches ``works`` (``(method, BatchWork)``)."""
    return [w.record(max_steps, preset=preset, part=part, method=n) for n, w in works]


def _median(costs) -> float:
    return float(np.nanmedian(costs)) if np.isfinite(costs).any() else np.nan


def _paired(key, grad, ga):
    """(estimate, lo, hi) of the paired difference over the seeds both have."""
    both = np.isfinite(ga) & np.isfinite(grad)
    if both.sum() < 2:
        return (np.nan, np.nan, np.nan)
    iv = fair_comparison.paired_difference(key, grad[both], ga[both])
    return (iv.estimate, iv.lo, iv.hi)


def _paths(preset, i, cfg, scenario, res):
    paths = []
    for method, color in (
        ("unoptimised", "tab:gray"),
        ("full_horizon_gradient", "tab:green"),
        ("batched_gradient", "tab:blue"),
        ("memetic_gradient", "tab:purple"),
        ("gradient_ga", "tab:red"),
        ("warm_gradient_ga", "tab:brown"),
        ("ga", "tab:orange"),
    ):
        if method not in res:
            continue
        r = res[method][0] if isinstance(res[method], list) else res[method]
        c = kdiff.config.with_conclusions(cfg, r.conclusions)
        traj, _ = jax.jit(kdiff.rollout)(c, scenario)
        paths.append((traj, f"{method} {r.distance_mm:.1f} mm", color))
    return (f"{preset}, row {i + 1}", scenario, paths)


def _write_rows(path, rows):
    """``rows`` (dicts with the same keys) as a CSV at ``path``, atomically;
    no rows remove an earlier run's file there (it is not this run's)."""
    if not rows:
        if os.path.exists(path):
            os.remove(path)
        return
    columns = list(rows[0])
    write_csv_atomic(
        path,
        columns,
        (
            [
                csv_cell(v)
                if not isinstance(v, tuple)
                else " ".join(csv_cell(x) for x in v)
                for v in (r[c] for c in columns)
            ]
            for r in rows
        ),
    )


if __name__ == "__main__":
    _common.command_line(main, "table2")
