"""Table 2's rows against the strongest baselines, at three budgets.

The question kdiff exists to answer: when do gradients through the simulator
beat the best population method? Here, on the paper's five Table 2 rows and
both presets, every method of two groups:

- derivative-free baselines: the GA (the paper's, Table 2's settings) and
  evosax's CMA-ES, separable CMA-ES and OpenAI-ES
  (:mod:`kdiff.optim.evolution`);
- gradient-using methods: Table 2's best family, the warm-started gradient
  GA (:class:`kdiff.studies.protocol.WarmStartSpec`), and three built to beat
  CMA-ES: CMA-ES (full or separable) warm-started at the full-horizon
  gradient's end (its initial covariance isotropic, or shaped by the
  gradient's recent steps),
  Guided ES (samples mixing the full space with the recent simulator
  gradients' subspace) and CMA-ES whose mean takes gradient steps each
  generation.

Every family but the GA (whose settings are the paper's baseline, never
weakened) chooses its settings with :func:`kdiff.studies.protocol.tune`
among its candidates (:data:`FAMILIES`) on random tasks (seed
:data:`TUNING_SEED`, never Table 2's rows) at the GA's forward budget, so
the baselines are tuned by the same protocol and budget as the gradient
methods (a candidate's tasks one batch). Then each family runs 5 seeds
(seed ``s`` of every method from the same key, so differences pair) on each
row to the GA's forward budget, all its rows x seeds as one batch
(:func:`kdiff.studies.protocol.run_batched`: a CMA-ES generation of 25 runs
is one rollout batch of 25 x 16 robots), and its best cost is read off at
three budgets:

- ``forward``: the GA's forward robot-steps (371,280);
- ``equivalents``: the same number of robot-step equivalents, every
  value-and-gradient rollout charged its measured time in forward rollouts
  (:func:`kdiff.studies.bench.gradient_cost_ratio`, measured here per preset
  for the gate each method differentiates through, :data:`GATE_OF`, at the
  batch the gradients run in: one one-robot rollout per run, rows x seeds),
  the gradient GA's uncounted re-runs in full;
- ``wall``: the wall time per seed (compilation excluded) the best baseline
  took to its forward budget; every method batched the same way, a run's
  wall time is its batch's over its runs.

Per row and budget the best baseline (lowest median over seeds) meets the
best gradient-using method; the paired bootstrap interval of their per-seed
difference is reported. Writes results/baselines.csv, baselines.md and
baselines_provenance.json.

Usage: ``python -m experiments.baselines [--quick] [--out results]
[--presets paper,khepera] [--name baselines]``.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import jax
import numpy as np

import kdiff
from experiments import _common
from kdiff.io import provenance
from kdiff.io.provenance import csv_cell, write_csv_atomic
from kdiff.model.controllers import Conclusions
from kdiff.optim.genetic import default_ga_params, genetic
from kdiff.optim.objective import ObjectiveWeights
from kdiff.studies import bench, compare
from kdiff.studies import protocol as fair

_ES = fair.ESSpec
_GGA = fair.GradientGASpec
_WARM = fair.WarmStartSpec
BASELINES = ("ga", "cma_es", "sep_cma_es", "open_es")
GRADIENT_METHODS = ("warm_gradient_ga", "warm_cma_es", "guided_es", "cma_refine")
# The gate of most of each gradient method's value-and-gradient rollouts,
# whose measured ratio charges all of them: the warm starts' Adam steps
# differentiate the evaluated (hard) switch, 124-248 rollouts against at most
# one re-run a generation of the gradient GA's (straight-through, cheaper:
# charging it at the hard gate's ratio overcharges it).
GATE_OF = {
    "warm_gradient_ga": "hard",
    "warm_cma_es": "hard",
    "guided_es": "straight_through",
    "cma_refine": "straight_through",
}
# Candidates per family (the GA has none: the paper's baseline as Table 2
# runs it). Steps in mm/s on every conclusion (the GA mutates by 8 mm/s).
FAMILIES = {
    "cma_es": (
        _ES("cma_l16_s8", population_size=16, sigma_mm_s=8.0),
        _ES("cma_l16_s16", population_size=16, sigma_mm_s=16.0),
        _ES("cma_l32_s16", population_size=32, sigma_mm_s=16.0),
        _ES("cma_l16_s32", population_size=16, sigma_mm_s=32.0),
    ),
    "sep_cma_es": (
        _ES("sep_l16_s8", "sep_cma_es", population_size=16, sigma_mm_s=8.0),
        _ES("sep_l16_s16", "sep_cma_es", population_size=16, sigma_mm_s=16.0),
        _ES("sep_l32_s16", "sep_cma_es", population_size=32, sigma_mm_s=16.0),
    ),
    "open_es": (
        _ES("oes_l32_s8_lr2", "open_es", population_size=32, sigma_mm_s=8.0),
        _ES(
            "oes_l32_s16_lr4",
            "open_es",
            population_size=32,
            sigma_mm_s=16.0,
            learning_rate=4.0,
        ),
        _ES(
            "oes_l64_s16_lr4",
            "open_es",
            population_size=64,
            sigma_mm_s=16.0,
            learning_rate=4.0,
        ),
    ),
    # Table 2's two chosen warm starts (paper, khepera), tuned again here.
    "warm_gradient_ga": (
        _WARM(
            "warm124_gga_l4_s0.25-4_2a",
            then=_GGA("g", num_line_search=4, step_range_mm_s=(0.25, 4.0)),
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
    # The full-horizon gradient's Adam for 124 or 248 steps (its fast descent
    # from the defaults: a seventh of the budget or less), then CMA-ES with
    # its mean at the gradient's best; the "shaped" ones also put half or a
    # quarter of CMA-ES's initial variance along the gradient's recent steps
    # (kdiff.optim.full_horizon.recent_direction); the "sep" ones start
    # separable CMA-ES instead, the best baseline on khepera's rows.
    "warm_cma_es": (
        _WARM("warm124_cma_l16_s4", then=_ES("c", sigma_mm_s=4.0)),
        _WARM("warm124_cma_l16_s8", then=_ES("c", sigma_mm_s=8.0)),
        _WARM("warm124_cma_l16_s16", then=_ES("c", sigma_mm_s=16.0)),
        _WARM("warm248_cma_l16_s8", first_steps=248, then=_ES("c", sigma_mm_s=8.0)),
        _WARM(
            "warm124_cma_l16_s8_shaped0.5",
            then=_ES("c", sigma_mm_s=8.0, shape_alpha=0.5),
        ),
        _WARM(
            "warm124_cma_l16_s16_shaped0.25",
            then=_ES("c", sigma_mm_s=16.0, shape_alpha=0.25),
        ),
        _WARM("warm124_sep_l16_s8", then=_ES("s", "sep_cma_es", sigma_mm_s=8.0)),
        _WARM("warm124_sep_l16_s16", then=_ES("s", "sep_cma_es", sigma_mm_s=16.0)),
        _WARM(
            "warm248_sep_l16_s16",
            first_steps=248,
            then=_ES("s", "sep_cma_es", sigma_mm_s=16.0),
        ),
    ),
    "guided_es": (
        _ES("ges_l16_s8_k1", "guided_es", sigma_mm_s=8.0),
        _ES(
            "ges_l32_s16_k2_lr4",
            "guided_es",
            population_size=32,
            sigma_mm_s=16.0,
            subspace_dims=2,
            learning_rate=4.0,
        ),
        _ES("ges_l16_s8_k4_a0.25", "guided_es", subspace_dims=4, alpha=0.25),
    ),
    "cma_refine": (
        _ES("cmar_l16_s8_r1x1", "cma_refine", refine_rate_mm_s=1.0),
        _ES("cmar_l16_s16_r1x2", "cma_refine", sigma_mm_s=16.0),
        _ES("cmar_l16_s8_r2x0.5", "cma_refine", refine_steps=2, refine_rate_mm_s=0.5),
    ),
}
TUNING_SEED = 1234  # the random tuning tasks of Table 2, never its rows
TUNING_TASKS = 3
COLUMNS = (
    "preset",
    "row",
    "method",
    "group",
    "chosen",
    "budget",
    "budget_value",
    "median_cost",
    "min_cost",
    "max_cost",
    "seeds_finite",
    "median_distance_mm",
    "lower_bound_mm",
    "wall_s_median",
    "robot_steps",
    "equivalents_median",
)


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--generations", type=int, default=22, help="GA generations")
    parser.add_argument("--rows", default="1,2,3,4,5", help="Table 2 rows")
    parser.add_argument(
        "--name",
        default="baselines",
        help="stem of the files written under --out (a subset's own files)",
    )
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "max_steps", "generations")
    _common.at_least(args, 2, "seeds")
    presets = _common.preset_list("--presets", args.presets)
    rows = _common.table2_rows("--rows", args.rows)
    if not args.name.replace("_", "").replace("-", "").isalnum():
        raise _common.UsageError(
            f"--name must be letters, digits, '_' or '-', got {args.name!r}"
        )
    _common.prepare_out(args.out)
    ga_params = default_ga_params()
    families, tasks, max_steps = FAMILIES, TUNING_TASKS, args.max_steps
    if args.quick:
        ga_params = default_ga_params(population_size=6)
        families = {
            "cma_es": (_ES("cma_q", population_size=4),),
            "sep_cma_es": (_ES("sep_q", "sep_cma_es", population_size=4),),
            "open_es": (_ES("oes_q", "open_es", population_size=4),),
            "warm_gradient_ga": (
                _WARM(
                    "warm_q",
                    first_steps=4,
                    then=_GGA("g", num_line_search=1, ga_params=ga_params),
                ),
            ),
            "warm_cma_es": (
                _WARM(
                    "wcma_q",
                    first_steps=4,
                    then=_ES("c", population_size=4, shape_alpha=0.5),
                ),
            ),
            "guided_es": (_ES("ges_q", "guided_es", population_size=4),),
            "cma_refine": (_ES("cmar_q", "cma_refine", population_size=4),),
        }
        tasks, max_steps, rows = 1, 40, rows[:1]
        args.generations = min(args.generations, 3)
    per_rollout = max_steps
    budget = (
        ga_params.population_size
        + (ga_params.population_size - ga_params.num_elites) * args.generations
    ) * per_rollout
    key = jax.random.key(args.seed)
    out_rows, chosen, tuning, ratios, work = [], {}, {}, {}, []
    for preset in presets:
        jax.clear_caches()
        cfg = kdiff.preset(preset, max_steps=max_steps)
        radius = float(cfg.robot.radius_mm)
        tol = float(cfg.sim.goal_tolerance_mm)
        tuning_tasks = kdiff.world.random_scenarios(
            jax.random.key(TUNING_SEED),
            tasks,
            num_obstacles=(1, 1),
            robot_radius_mm=radius,
        )
        scenarios = [
            jax.tree_util.tree_map(lambda a, t=t: a[t], tuning_tasks)
            for t in range(tasks)
        ]
        ratios[preset] = _ratios(cfg, scenarios[0], args.quick, len(rows) * args.seeds)
        charge = {m: ratios[preset][g]["median"] for m, g in GATE_OF.items()}
        specs = {}
        for family, candidates in families.items():
            tuned = []
            spec, records = fair.tune(
                jax.random.key(TUNING_SEED),
                candidates,
                cfg,
                scenarios,
                budget,
                batched=True,
                works=tuned,
            )
            work += [
                w.record(max_steps, preset=preset, part="tuning", method=name)
                for name, w in tuned
            ]
            chosen.setdefault(preset, {})[family] = spec.name
            tuning.setdefault(preset, {})[family] = _scores(records)
            specs[family] = spec
            print(
                f"[baselines] {preset} {family}: chose {spec.name} "
                f"{tuning[preset][family]}",
                flush=True,
            )
        table = [
            _Row(
                row,
                kdiff.make_scenario(
                    row.start_mm,
                    row.target_mm,
                    [row.obstacle_mm],
                    robot_radius_mm=radius,
                ),
                _common.lower_bound_mm(
                    row.start_mm, row.target_mm, row.obstacle_mm, radius, tol
                ),
                compare.seed_keys(
                    jax.random.fold_in(key, row.row - 1),
                    compare.Budgets(ga_seeds=args.seeds, ga_params=ga_params),
                ),
            )
            for row in rows
        ]
        print(
            f"[baselines] {preset}: rows {', '.join(str(r.row) for r in rows)} x "
            f"{args.seeds} seeds, one batch per method",
            flush=True,
        )
        out_rows += _rows(
            preset, table, cfg, specs, ga_params, args, budget, charge, chosen, work
        )
    headline = _headline(key, out_rows, presets, rows)
    write_csv_atomic(
        os.path.join(args.out, f"{args.name}.csv"),
        COLUMNS,
        ([csv_cell(r[c]) for c in COLUMNS] for r in out_rows),
    )
    prov = provenance.provenance(
        seed=args.seed,
        presets=presets,
        max_steps=max_steps,
        budget=budget,
        seeds=args.seeds,
        rows=[r.row for r in rows],
        chosen=chosen,
        tuning=tuning,
        gradient_cost_ratios=ratios,
        headline=headline,
        quick=args.quick,
        work=work,
    )
    provenance.write_json_atomic(
        os.path.join(args.out, f"{args.name}_provenance.json"), prov
    )
    provenance.write_text_atomic(
        os.path.join(args.out, f"{args.name}.md"),
        _markdown(out_rows, headline, ratios, budget, prov, args.seed),
    )
    print(f"[baselines] wrote {args.out}/{args.name}.csv, .md", flush=True)
    return out_rows


def _ratios(cfg, scenario, quick, batch):
    """The measured value-and-gradient / forward ratio for both gates the
    gradient methods differentiate through (straight-through and hard), at
    the batch their gradients run in: one rollout per run of a method's
    batch (rows x seeds)."""
    out = {}
    for gate in ("straight_through", "hard"):
        r = bench.gradient_cost_ratio(
            cfg,
            scenario,
            gate,
            rounds=2 if quick else 5,
            repeats=2 if quick else 5,
            batch=batch,
        )
        out[gate] = {"median": r.median, "min": r.min, "max": r.max, "batch": batch}
        print(
            f"[baselines] value_and_grad / forward ({gate}, batch {batch}): "
            f"{r.median:.2f} (rounds {r.min:.2f}-{r.max:.2f})",
            flush=True,
        )
    return out


def _scores(records):
    scores = {}
    for r in records:
        scores.setdefault(r["candidate"], []).append(r["best_cost"] / r["start_cost"])
    return {k: round(float(np.mean(v)), 4) for k, v in scores.items()}


class _Row(NamedTuple):
    """One Table 2 row of a preset: its scenario, lower bound and seed keys."""

    row: Any  # kdiff.paper's Table 2 row
    scenario: Any
    lower_bound_mm: float
    keys: list


def _rows(preset, table, cfg, specs, ga_params, args, budget, charge, chosen, work):
    """Every family on every row: each family's rows x seeds as one batch
    (:func:`kdiff.studies.protocol.run_batched`; a run's wall time is the
    batch's over its runs), read per row at the three budgets; each batch's
    :class:`kdiff.studies.protocol.BatchWork` record appended to ``work``."""
    x0 = Conclusions.of(cfg.controller)
    problems = [(cfg, t.scenario, ObjectiveWeights()) for t in table]
    keys = [t.keys for t in table]
    opts = [genetic(cfg, t.scenario, ga_params) for t in table]
    runs = {"ga": fair.run_batched(opts, keys, x0, args.generations, problems=problems)}
    for family, spec in specs.items():
        (n,) = {spec.num_steps(cfg, t.scenario, budget) for t in table}
        opts = [spec.optimizer(cfg, t.scenario, n, x0=x0) for t in table]
        runs[family] = fair.run_batched(opts, keys, x0, n, problems=problems)
    work += [
        r[0].work.record(cfg.sim.max_steps, preset=preset, part="rows", method=m)
        for m, r in runs.items()
    ]
    out = []
    for i, t in enumerate(table):
        out += _reads(
            preset, t, cfg, {m: r[i] for m, r in runs.items()}, budget, charge, chosen
        )
    return out


def _reads(preset, t, cfg, runs, budget, charge, chosen):
    """One row's records: every method's seeds read at the three budgets."""
    finals = {m: fair.best_at_budget(runs[m].history, budget) for m in BASELINES}
    best_baseline = min(BASELINES, key=lambda m: np.nanmedian(finals[m]))
    wall = float(np.median(runs[best_baseline].history["wall_s"][:, -1]))
    out = []
    for method, r in runs.items():
        h = r.history
        gradient = method in GRADIENT_METHODS
        ratio = charge[method] if gradient else 1.0
        spent = fair.equivalents(h, ratio)
        reads = {
            "forward": (budget, fair.best_at_budget(h, budget)),
            "equivalents": (budget, fair.best_at_equivalents(h, budget, ratio)),
            "wall": (wall, fair.best_at_time(h, wall)),
        }
        distance = _distances(cfg, t.scenario, r.best)
        for kind, (value, costs) in reads.items():
            costs = np.asarray(costs, float)
            finite = np.isfinite(costs)
            out.append(
                {
                    "preset": preset,
                    "row": t.row.row,
                    "method": method,
                    "group": "gradient" if gradient else "baseline",
                    "chosen": chosen.get(preset, {}).get(method, "paper's GA"),
                    "budget": kind,
                    "budget_value": value,
                    "median_cost": float(np.median(costs[finite]))
                    if finite.any()
                    else np.nan,
                    "min_cost": float(costs[finite].min()) if finite.any() else np.nan,
                    "max_cost": float(costs[finite].max()) if finite.any() else np.nan,
                    "seeds_finite": int(finite.sum()),
                    "median_distance_mm": distance,
                    "lower_bound_mm": t.lower_bound_mm,
                    "wall_s_median": float(np.median(h["wall_s"][:, -1])),
                    "robot_steps": int(h["robot_steps"][-1]),
                    "equivalents_median": float(np.median(spent[:, -1])),
                    "_costs": costs,
                }
            )
    return out


def _distances(cfg, scenario, bests):
    """The median over seeds of the distance travelled by each seed's best
    conclusions, re-simulated with the hard switch."""
    return float(
        np.median([compare.resimulate(cfg, scenario, b).path_length_mm for b in bests])
    )


def _headline(key, rows, presets, table_rows):
    """Per preset and budget: rows where the best gradient-using method's
    median is at or below the best baseline's, with paired intervals."""
    out = {}
    for preset in presets:
        for kind in ("forward", "equivalents", "wall"):
            wins, detail = 0, []
            for row in table_rows:
                here = [
                    r
                    for r in rows
                    if r["preset"] == preset
                    and r["row"] == row.row
                    and r["budget"] == kind
                ]
                base = min(
                    (r for r in here if r["group"] == "baseline"),
                    key=lambda r: _nan_last(r["median_cost"]),
                )
                grad = min(
                    (r for r in here if r["group"] == "gradient"),
                    key=lambda r: _nan_last(r["median_cost"]),
                )
                win = grad["median_cost"] <= base["median_cost"]
                wins += bool(win)
                both = np.isfinite(grad["_costs"]) & np.isfinite(base["_costs"])
                k = jax.random.fold_in(jax.random.fold_in(key, 7919), row.row)
                if both.sum() >= 2:
                    iv = fair.paired_difference(
                        k, grad["_costs"][both], base["_costs"][both]
                    )
                    interval = (iv.estimate, iv.lo, iv.hi)
                else:
                    interval = (np.nan, np.nan, np.nan)
                detail.append(
                    {
                        "row": row.row,
                        "baseline": base["method"],
                        "baseline_median": base["median_cost"],
                        "gradient": grad["method"],
                        "gradient_median": grad["median_cost"],
                        "difference": [float(x) for x in interval],
                    }
                )
            out[f"{preset}/{kind}"] = {
                "wins": wins,
                "rows": len(table_rows),
                "detail": detail,
            }
    return out


def _nan_last(x):
    return np.inf if not np.isfinite(x) else x


def _markdown(rows, headline, ratios, budget, prov, seed):
    lines = [
        "## Against the strongest baselines: CMA-ES, separable CMA-ES, "
        "OpenAI-ES and the GA at three budgets",
        "",
        "Table 2's rows (start (0, 0), obstacle side 50 mm), 5 seeds each, "
        "every method to the GA's forward budget of "
        f"{budget:,} robot-steps and read off at three budgets: `forward` "
        "(robot-steps, the repo's old rule), `equivalents` (each "
        "value-and-gradient rollout charged its measured time in forward "
        "rollouts, the gradient GA's uncounted re-runs in full) and `wall` "
        "(the wall time per seed, compilation excluded, that the best "
        "baseline took to the forward budget). Costs are the episode cost "
        "(mm; the path length for a clean run), median over seeds. Every "
        "family but the GA chose its settings on 3 random tasks (never these "
        "rows) at the GA's forward budget, by the protocol the gradient "
        "methods use.",
        "",
        "Every method's rows x seeds ran as one batch; a seed's wall time is "
        "its batch's over its runs, compilation excluded. Measured "
        "value-and-gradient / forward time of the batch's gradient rollouts "
        "(reference path, one robot per run, vmapped over the batch's runs; "
        "median of rounds, range); each "
        "gradient method is charged the ratio of its gate (warm starts: "
        "hard; Guided ES and the refined CMA-ES: straight-through):",
        "",
    ]
    for preset, r in ratios.items():
        parts = [
            f"{gate} {v['median']:.2f} ({v['min']:.2f}-{v['max']:.2f}, "
            f"batch {v.get('batch', 1)})"
            for gate, v in r.items()
        ]
        lines.append(f"- `{preset}`: " + ", ".join(parts))
    lines += [
        "",
        "### Headline: the best gradient-using method against the best baseline",
        "",
    ]
    lines += [
        "| preset | budget | rows where gradient <= baseline | per row: baseline, "
        "gradient, paired difference (gradient - baseline, 95% interval) |",
        "|---|---|---|---|",
    ]
    for name, h in headline.items():
        preset, kind = name.split("/")
        cells = "; ".join(
            f"row {d['row']}: {d['baseline']} {d['baseline_median']:.1f}, "
            f"{d['gradient']} {d['gradient_median']:.1f}, "
            "{:+.1f} [{:+.1f}, {:+.1f}]".format(*d["difference"])
            for d in h["detail"]
        )
        lines.append(f"| {preset} | {kind} | {h['wins']} of {h['rows']} | {cells} |")
    lines += ["", "### Every method", ""]
    lines += [
        "| preset | row | method | group | chosen | forward | equivalents | wall | "
        "distance (mm) | excess % | wall s/seed | equivalents spent |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    by = {}
    for r in rows:
        by.setdefault((r["preset"], r["row"], r["method"]), {})[r["budget"]] = r
    for (preset, row, method), reads in by.items():
        f = reads["forward"]
        lines.append(
            f"| {preset} | {row} | {method} | {f['group']} | {f['chosen']} | "
            f"{f['median_cost']:.1f} | {reads['equivalents']['median_cost']:.1f} | "
            f"{reads['wall']['median_cost']:.1f} | {f['median_distance_mm']:.1f} | "
            f"{100 * (f['median_distance_mm'] / f['lower_bound_mm'] - 1):.2f} | "
            f"{f['wall_s_median']:.2f} | {f['equivalents_median']:,.0f} |"
        )
    lines += ["", _common.provenance_line(prov, seed), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    _common.command_line(main, "baselines")
