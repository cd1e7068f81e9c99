"""Conclusions fitted to the task distribution, judged on held-out tasks.

For each preset (short sensor), the conclusions are trained on the mean
episode cost over a fresh batch of random tasks per iteration
(:mod:`kdiff.optim.distribution`) by the GA (default settings) and by Adam on
a gradient estimate of the smoothed cost (``--estimator``: by default the
zeroth-order estimate of the perturbations' centered cost ranks; a second
Adam run with ``--also-estimator``, the unranked zeroth-order one by
default, shows what the ranking buys), at the same robot-step budget (equal
rollouts per step, equal steps; validation rollouts counted for all). Each
returns its best iterate on a fixed validation batch among those failing on
no more of its tasks than the defaults. Every finished run (and the
defaults) is then scored on a selection set of ``--selection-n`` more tasks
(:func:`kdiff.optim.distribution.selection_scores`), and
:func:`kdiff.optim.distribution.select` keeps, of each method's runs and then
of those, the cheapest that fails on at most ``--max-failure-rate`` of them
(the success target), else the one that fails least. Then every variant --
the default conclusions, the per-task ones of
results/table2_conclusions.npz (row 1, full-horizon gradient and GA seed 0)
and the distribution-trained ones -- runs the same ``--test-n`` held-out
tasks drawn with another seed, as one population batch per preset.

Seeds: the training pool, the validation batch and the held-out set come
from ``jax.random.split(key(seed), 4)`` (the fourth key runs the methods),
the selection set from ``fold_in(key(seed), 4)``; the Monte-Carlo study
draws its tasks from ``key(0)``'s split, so with the default seed 1 none of
these tasks is one of its tasks either.

Writes results/distribution.csv (one row per preset x variant: success,
collision, timeout with Wilson intervals, mean speed, path excess over the
geometric lower bound on the first ``--lb-subsample`` held-out tasks, as
results/montecarlo.md reports it), distribution_history.csv (per step),
distribution_outcomes.csv (how the held-out runs of the defaults and of the
judged runs end: success, collision, timeout, with the medians of their
speed, final distance, clearance and path, :func:`outcome_rows`),
trained_conclusions_<preset>.npz (arrays ``avoid`` (27, 2), ``goal`` (9, 2)
in mm/s: ``python -m kdiff simulate --conclusions FILE``) with a JSON of
provenance beside it, and distribution_provenance.json; the report step
(:mod:`experiments.report.distribution`) writes distribution.md and
distribution.png.

``--quick`` (tests): tiny pool, batches and held-out set, two steps of
40-step rollouts, the paper preset only.
Usage: ``python -m experiments.distribution [--quick] [--out results]``.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import kdiff
from experiments import _common
from experiments.report import distribution as report
from kdiff import optim, sim
from kdiff.analysis.outcomes import (
    EXCESS_COLUMNS,
    RATE_COLUMNS,
    lower_bounds,
    outcome_cells,
    summarise,
)
from kdiff.config import PRESETS, to_dict
from kdiff.io import conclusions as conclusion_files
from kdiff.io import provenance
from kdiff.model.controllers import GATES, Conclusions
from kdiff.optim import distribution as dist
from kdiff.optim.distribution_adam import ESTIMATORS as ADAM_ESTIMATORS
from kdiff.optim.distribution_adam import distribution_adam
from kdiff.optim.distribution_es import distribution_es
from kdiff.optim.distribution_ga import distribution_ga
from kdiff.studies import bench, protocol

PER_TASK = ("row1/full_horizon_gradient", "row1/ga/seed0")
COLUMNS = (
    "preset",
    "variant",
    *RATE_COLUMNS,
    *EXCESS_COLUMNS,
    "robot_steps",
    "validation_cost",
    "validation_failures",
    "selection_cost",
    "selection_failures",
)
HISTORY = (
    "preset",
    "method",
    "seed",
    "step",
    "robot_steps",
    "cost",
    "best_cost",
    "gradient_robot_steps",
    "wall_s",
)
FIRST_ORDER = "first_order"
GUIDED = "guided_es"
GRADIENT_METHODS = (FIRST_ORDER, GUIDED)
BASELINES = ("ga", "cma_es", "open_es", "smoothed_adam")
# One row per preset x gradient method x budget of the best baseline.
BUDGET_COLUMNS = (
    "preset",
    "method",
    "baseline",
    "budget",
    "steps",
    "robot_steps",
    "equivalents",
    "wall_s",
    "baseline_robot_steps",
    "baseline_wall_s",
    "ratio",
    *RATE_COLUMNS,
    *EXCESS_COLUMNS,
)
# How the held-out runs end, by kind, for the defaults and the judged runs.
OUTCOME_COLUMNS = (
    "preset",
    "variant",
    "kind",
    "n",
    "median_speed_mm_s",
    "median_final_distance_mm",
    "median_min_clearance_mm",
    "median_path_mm",
)
OUTCOME_FIELDS = (
    "mean_speed_mm_s",
    "final_distance_mm",
    "min_clearance_mm",
    "path_length_mm",
)


def per_task_conclusions(path: str, preset: str) -> dict[str, Conclusions]:
    """Table 2's per-task conclusions of ``preset`` (:data:`PER_TASK`) found."""
    if not os.path.exists(path):
        return {}
    out = {}
    try:
        saved = conclusion_files.read_arrays(path)
        for spec in PER_TASK:
            key = f"{preset}/{spec}"
            if all(f"{key}/{part}" in saved for part in conclusion_files.SHAPES):
                avoid, goal = conclusion_files.conclusions_in(saved, path, key)
                out[f"per_task:{spec}"] = Conclusions(avoid=avoid, goal=goal)
    except ValueError as e:
        raise _common.UsageError(f"--conclusions: {e}") from None
    return out


def methods(args, cfg, pool, validation) -> dict[str, optim.Optimizer]:
    """Every method of the comparison, at the same robot-steps a step.

    Baselines (no simulator gradient): the paper's GA, evosax's CMA-ES and
    OpenAI-ES (:func:`kdiff.optim.distribution_es.distribution_es`, a
    generation of ``--population`` candidates on ``--ga-batch`` tasks) and
    ``smoothed_adam`` (Adam on the ``--estimator`` estimate, by default the
    ranked zeroth-order one: an ES with Adam). Gradient-using
    (:data:`GRADIENT_METHODS`): ``first_order``, the smoothed first-order
    estimate through ``--first-order-gate`` with each perturbation's gradient
    clipped to ``--first-order-clip`` (the stabilisation the gradient-horizon
    study found to keep the best cosine on both presets), and ``guided_es``,
    OpenAI-ES (the same sigma and rate) sampling half its variance
    (``--guided-alpha``) along the last gradient through the same gate
    (:func:`kdiff.optim.distribution_es.distribution_es`). ``--also-estimator``
    (if set and different) adds Adam with that estimator as
    ``smoothed_adam:<estimator>``.
    """
    rollouts = args.population * args.ga_batch

    def adam(estimator, **extra):
        return distribution_adam(
            cfg,
            pool,
            validation,
            batch_size=rollouts // args.num_samples,
            num_samples=args.num_samples,
            sigma_mm_s=args.sigma,
            learning_rate=args.learning_rate,
            decay_steps=args.steps + 1,
            estimator=estimator,
            **extra,
        )

    def es(algorithm, sigma, rate, **extra):
        return distribution_es(
            cfg,
            pool,
            validation,
            batch_size=args.ga_batch,
            algorithm=algorithm,
            population_size=args.population,
            sigma_mm_s=sigma,
            learning_rate=rate,
            **extra,
        )

    out = {
        "ga": distribution_ga(cfg, pool, validation, batch_size=args.ga_batch),
        "cma_es": es("cma_es", args.cma_sigma, 1.0),
        "open_es": es("open_es", args.sigma, args.learning_rate),
        "smoothed_adam": adam(args.estimator),
    }
    if args.also_estimator and args.also_estimator != args.estimator:
        out[f"smoothed_adam:{args.also_estimator}"] = adam(args.also_estimator)
    out[FIRST_ORDER] = adam(
        "smoothed_first_order",
        gradient_gate=args.first_order_gate,
        max_sample_norm=args.first_order_clip,
    )
    out[GUIDED] = es(
        "guided_es",
        args.sigma,
        args.learning_rate,
        gradient_gate=args.first_order_gate,
        alpha=args.guided_alpha,
    )
    return out


def gradient_populations(args) -> dict[str, int]:
    """The candidates each gradient method differentiates a step (on the
    step's ``--ga-batch`` tasks): first order its ``--num-samples``
    perturbations, guided ES its mean."""
    return {FIRST_ORDER: args.num_samples, GUIDED: 1}


def num_steps(name: str, steps: int) -> int:
    """Steps at equal robot-steps: the GA's init scores a population as a
    step does, Adam's simulates nothing and the ES's init only validates
    ``x0``, so those take one step more (the ES then 0.3 % more rollouts)."""
    return steps + (name != "ga")


def train(args, opts: dict, x0, key, preset: str):
    """``--seeds`` runs of every method (run key ``fold_in(key, seed)``):
    ``({method: [RunResult of seed 0, 1, ...]}, {method: [wall (n,)]},
    [work record per method])`` (:meth:`kdiff.studies.protocol.BatchWork.record`).

    Wall time per run is measured step by step (the driver's ``on_step``)
    after a two-step warm-up run has compiled the method's init and step, so
    it excludes compilation; ``walls[m][s][i]`` is the seconds seed ``s`` had
    spent when step ``i`` ended.
    """
    out = {name: [] for name in opts}
    walls = {name: [] for name in opts}
    work = []
    for name, opt in opts.items():
        # Two steps: an evosax state after init and after a step differ in
        # weak types, so its step compiles twice.
        t0 = time.perf_counter()
        optim.run(opt, jax.random.fold_in(key, 10_000), x0, 2)  # compile
        warm_up = time.perf_counter() - t0
        for seed in range(args.seeds):
            ends = np.zeros(num_steps(name, args.steps))
            t0 = time.perf_counter()

            def on_step(i, _info, ends=ends, t0=t0):
                ends[i] = time.perf_counter() - t0

            run = optim.run(
                opt,
                jax.random.fold_in(key, seed),
                x0,
                len(ends),
                on_step=on_step,
            )
            out[name].append(run)
            walls[name].append(ends)
            print(
                f"[distribution] {preset} {name} seed {seed}: validation cost "
                f"{run.best_cost:.1f} after {run.robot_steps:.3g} robot-steps in "
                f"{ends[-1]:.0f} s",
                flush=True,
            )
        steps = len(walls[name][0])
        seconds = sum(float(w[-1]) for w in walls[name])
        done = protocol.work_of([r.history for r in out[name]], steps, seconds)
        # The warm-up: compilation and two steps of one seed.
        share = 2 * seconds / (args.seeds * steps)
        done = done._replace(compile_s=max(0.0, warm_up - share), batched=False)
        work.append(
            done.record(args.max_steps, preset=preset, part="train", method=name)
        )
    return out, walls, work


def equivalents_of(run, ratio: float) -> np.ndarray:
    """Robot-step equivalents spent by the end of each step of ``run``."""
    return protocol.equivalents(run.history, ratio)[0]


def budget_steps(forward, equiv, wall, baseline_steps, baseline_wall) -> dict[str, int]:
    """Steps of a gradient run within each budget of the best baseline's run.

    ``forward``: the steps whose robot-steps (``forward``, cumulative) fit in
    the baseline's (the first order's all of them, equal by construction;
    guided ES's gradient rollouts are forward robot-steps too, 1.6 % more a
    step at the default sizes); ``equivalents``: the steps whose robot-step
    equivalents fit in the baseline's robot-steps; ``wall`` and
    ``half_wall``: those ended within its wall time and half of it. 0 where
    not even the first step fits.
    """
    return {
        "forward": int(np.searchsorted(forward, baseline_steps, side="right")),
        "equivalents": int(np.searchsorted(equiv, baseline_steps, side="right")),
        "wall": int(np.searchsorted(wall, baseline_wall, side="right")),
        "half_wall": int(np.searchsorted(wall, 0.5 * baseline_wall, side="right")),
    }


def _cells(row: dict) -> list:
    cells = outcome_cells(row)
    return [cells[c] for c in (*RATE_COLUMNS, *EXCESS_COLUMNS)]


def best_baseline(summary: dict, chosen: dict, max_failure_rate: float) -> str:
    """The strongest derivative-free method on the held-out tasks: of the
    judged runs of every method but :data:`GRADIENT_METHODS`, the lowest mean path
    excess among those succeeding on at least ``1 - max_failure_rate`` of
    the tasks, else the most successful (the comparison's reference, so it
    is picked in the baseline's favour)."""

    def cells(m):
        return outcome_cells(summary[f"trained:{m}"])

    names = [m for m in chosen if m not in GRADIENT_METHODS]
    ok = [m for m in names if float(cells(m)["success_rate"]) >= 1 - max_failure_rate]
    if ok:
        return min(ok, key=lambda m: float(cells(m)["mean_excess_pct"] or "inf"))
    return max(names, key=lambda m: float(cells(m)["success_rate"]))


def budget_rows(
    args, preset, opts, x0, key, runs, walls, chosen, summary, ratios, judge
):
    """Each gradient method's judged run read at the best baseline's three
    budgets (:func:`budget_steps`): its best iterate after that many steps
    (the same run cut short: same key and schedule, so the same first
    steps) judged on the held-out tasks; one row per method and budget
    (``ratios[method]``: its measured value-and-gradient / forward ratio),
    and one for the baseline's own run."""
    base = best_baseline(summary, chosen, args.max_failure_rate)
    b_run = runs[base][chosen[base]]
    b_steps, b_wall = float(b_run.robot_steps), float(walls[base][chosen[base]][-1])
    rows = [
        [preset, base, base, "own", len(b_run.history["cost"]), b_steps, b_steps]
        + [f"{b_wall:.4g}", b_steps, f"{b_wall:.4g}", ""]
        + _cells(summary[f"trained:{base}"])
    ]
    for method in (m for m in GRADIENT_METHODS if m in runs):
        seed = chosen[method]
        run, wall = runs[method][seed], walls[method][seed]
        equiv = equivalents_of(run, ratios[method].median)
        forward = np.asarray(run.history["robot_steps"], float)
        steps = budget_steps(forward, equiv, wall, b_steps, b_wall)
        cut = {}
        for n in sorted(set(steps.values())):
            if n == len(equiv):
                cut[n] = run.best
            elif n == 0:  # not one step fits: the starting conclusions
                cut[n] = x0
            else:
                cut[n] = optim.run(
                    opts[method], jax.random.fold_in(key, seed), x0, n
                ).best
        scored, _ = judge({f"steps{n}": c for n, c in cut.items()})
        common = [b_steps, f"{b_wall:.4g}", f"{ratios[method].median:.4g}"]
        for budget, n in steps.items():
            i = n - 1
            spent = [float(run.history["robot_steps"][i]), f"{equiv[i]:.6g}"]
            spent.append(f"{wall[i]:.4g}")
            if n == 0:
                spent = [0.0, "0", "0"]
            rows.append(
                [preset, method, base, budget, n, *spent, *common]
                + _cells(scored[f"steps{n}"])
            )
    return rows


def selection(cfg, runs: dict, default: Conclusions, tasks, max_failure_rate):
    """Every run's (and the defaults') score on the selection tasks, and the
    choices made from them before any held-out score is seen.

    Returns ``(scores, chosen, best_method)``: ``scores[variant] = (mean
    cost, failures)`` for ``default``, ``<method>/seed<s>`` and
    ``<method>`` (its chosen run); ``chosen[method]``, the seed
    :func:`kdiff.optim.distribution.select` keeps of the method's runs;
    ``best_method``, the method whose chosen run it keeps of those (saved
    as the preset's trained conclusions).
    """
    names = ["default"] + [
        f"{m}/seed{s}" for m, rs in runs.items() for s in range(len(rs))
    ]
    candidates = [default] + [r.best for rs in runs.values() for r in rs]
    costs, failures = dist.selection_scores(cfg, tasks, candidates)
    scores = {n: (c, int(f)) for n, c, f in zip(names, costs, failures, strict=True)}
    n = tasks.start.shape[0]

    def pick(options):
        c = [scores[o][0] for o in options]
        f = [scores[o][1] for o in options]
        return options[dist.select(c, f, n, max_failure_rate)]

    chosen = {}
    for m, rs in runs.items():
        seed_names = [f"{m}/seed{s}" for s in range(len(rs))]
        chosen[m] = seed_names.index(pick(seed_names))
        scores[m] = scores[seed_names[chosen[m]]]
    best_method = pick(list(runs))
    return scores, chosen, best_method


def held_out(cfg, variants: dict[str, Conclusions], test) -> dict[str, dict]:
    """Metrics (NumPy) of every variant on the held-out tasks, one batch."""
    names = list(variants)
    pop = jax.tree_util.tree_map(
        lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]),
        *variants.values(),
    )
    metrics = jax.device_get(sim.metrics_batch(cfg, test, pop))
    fields = metrics._asdict()
    return {
        n: {k: np.asarray(v[i]) for k, v in fields.items()} for i, n in enumerate(names)
    }


def outcome_rows(preset: str, metrics: dict, names) -> list[list]:
    """How the held-out runs of the variants ``names`` end, one row per kind.

    Kinds: ``success`` (reached without collision), ``collision`` and
    ``timeout`` (neither reached nor collided within the step budget); per
    kind the count and the medians of the runs' mean speed, final distance
    to the target, smallest clearance and path length (empty when there is
    none), so a failure can be told apart from a success by how it moves.
    """
    rows = []
    for name in names:
        m = metrics[name]
        collided = np.asarray(m["collided"], bool)
        reached = np.asarray(m["reached"], bool)
        kinds = (
            ("success", reached & ~collided),
            ("collision", collided),
            ("timeout", ~reached & ~collided),
        )
        for kind, mask in kinds:
            n = int(mask.sum())
            medians = [
                f"{float(np.median(np.asarray(m[f])[mask])):.4g}" if n else ""
                for f in OUTCOME_FIELDS
            ]
            rows.append([preset, name, kind, n, *medians])
    return rows


def csv_row(preset, variant, row, run=None, validation_failures="", scored=None):
    """One CSV row; ``run`` (a RunResult) for a trained variant, ``scored``
    its ``(cost, failures)`` on the selection tasks."""
    if run is not None:
        validation_failures = int(run.state.best_failures)
    cells = {
        "preset": preset,
        "variant": variant,
        "robot_steps": "" if run is None else run.robot_steps,
        "validation_cost": "" if run is None else f"{run.best_cost:.6g}",
        "validation_failures": validation_failures,
        "selection_cost": "" if scored is None else f"{scored[0]:.6g}",
        "selection_failures": "" if scored is None else scored[1],
        **outcome_cells(row),
    }
    return [cells[c] for c in COLUMNS]


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--pool-n", type=int, default=8192)
    # 1024 validation tasks: the GA iterate that 256 of them had put 5.3
    # below the defaults is 0.5 above them on 1024 (with 2 failures).
    parser.add_argument("--validation-n", type=int, default=1024)
    parser.add_argument("--test-n", type=int, default=10_000)
    # Which run to keep is chosen on this many more tasks: 1024 validation
    # tasks cannot tell a 0.1 % failure rate from 0 (the GA's khepera run
    # they kept, with as many validation failures as the defaults, failed
    # on 0.30 % of the held-out tasks; results of 461fd20).
    parser.add_argument("--selection-n", type=int, default=10_000)
    # The success target (>= 99.9 % of held-out tasks) as the selection's bound.
    parser.add_argument("--max-failure-rate", type=float, default=0.001)
    parser.add_argument("--lb-subsample", type=int, default=1000)
    # 151 x (1024 + 1024) rollouts = 1.2e8 robot-steps a run (about 4.5 min
    # a seed for both presets and all three methods on the 2-core CPU; 14 min
    # at 3 seeds). At 31 steps the path-excess cuts were 0-3 % for Adam and
    # at most 17.5 % for the GA (results of 1481906).
    parser.add_argument("--steps", type=int, default=150)
    # Runs per method (run keys fold_in(key, s); same pool, validation and
    # held-out tasks): the table shows each, and "trained:<method>" is the
    # one the selection set keeps. Two since five methods run (three with
    # three methods took 26 min of the stage's time on the loaded machine).
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--population", type=int, default=64)
    parser.add_argument("--ga-batch", type=int, default=16)
    # Adam's perturbations: 64 x 16 tasks, as many points as the GA's
    # population. Chosen on development runs (paper preset, 150 steps, one
    # run each, seed 1): validation cost 422.9 ranked at sigma 10 and rate 2,
    # against 428.0-433.6 for 8 x 128 or 64 x 16 unranked at sigma 5-20 and
    # rates 1-4, and 430.9 ranked at rate 4. The held-out cuts of those runs
    # were seen too and rank them the same way (38.5 % ranked, 0.7-18.3 %
    # otherwise); with --seed 2 (other pool, validation and held-out tasks)
    # the ranked run cut 41.6 %, the unranked 17.5 %.
    parser.add_argument("--num-samples", type=int, default=64)
    parser.add_argument("--sigma", type=float, default=10.0)
    parser.add_argument("--learning-rate", type=float, default=2.0)
    parser.add_argument(
        "--estimator", default="ranked_zeroth_order", choices=ADAM_ESTIMATORS
    )
    # The unranked zeroth-order Adam (what the ranking buys: 13.6 / 15.0 %
    # cuts against 35.8 / 23.2 % ranked, results of cf7c275) is off by
    # default since CMA-ES and OpenAI-ES joined, to keep the stage's time.
    parser.add_argument(
        "--also-estimator",
        default="",
        choices=("", *ADAM_ESTIMATORS),
        help="a second Adam run with this estimator ('' for none)",
    )
    # CMA-ES's initial step: the sigma protocol.tune chose on random tasks for
    # Table 2 (studies.budget; results/baselines.md). OpenAI-ES runs Adam's
    # perturbation sigma and rate above.
    parser.add_argument("--cma-sigma", type=float, default=16.0)
    # The first-order arm's gate and per-perturbation clip: in the gradient
    # horizon study (results/gradient_horizon.md, 400 steps, 16 tasks) the
    # straight-through gradient clipped to 10 kept a cosine of 0.805 / 0.761
    # (paper / khepera) to the smoothed cost's gradient, the best mean of the
    # options over both presets.
    parser.add_argument("--first-order-gate", default="straight_through", choices=GATES)
    parser.add_argument("--first-order-clip", type=float, default=10.0)
    # Guided ES's share of the full space: evosax's (and the paper's
    # experiments') default; not tuned here.
    parser.add_argument("--guided-alpha", type=float, default=0.5)
    # Forward vs value-and-gradient timing rounds of the first-order step's
    # population (robot-step equivalents' ratio, measured per preset).
    parser.add_argument("--ratio-rounds", type=int, default=3)
    parser.add_argument("--conclusions", default=None, help="table2_conclusions.npz")
    parser.add_argument("--presets", default=",".join(PRESETS), help="e.g. paper")
    args = parser.parse_args(argv)
    if args.quick:
        args.pool_n, args.validation_n, args.test_n = 64, 8, 32
        args.selection_n = 16
        args.lb_subsample, args.steps, args.ga_batch = 8, 2, 2
        args.seeds, args.ratio_rounds = 2, 1
        args.max_steps = 40
        # Compilation dominates at toy size; the paper preset compiles fastest.
        args.presets = "paper"
    else:
        args.max_steps = dist.MAX_STEPS
    _common.at_least(
        args,
        2,
        "pool_n",
        "validation_n",
        "test_n",
        "selection_n",
        "lb_subsample",
        "steps",
    )
    if not 0.0 <= args.max_failure_rate <= 1.0:
        raise _common.UsageError(
            f"--max-failure-rate must be in [0, 1], got {args.max_failure_rate}"
        )
    _common.at_least(args, 1, "seeds", "ratio_rounds")
    if not 0.0 < args.guided_alpha <= 1.0:
        raise _common.UsageError(
            f"--guided-alpha must be in (0, 1], got {args.guided_alpha}"
        )
    if not args.first_order_clip > 0 or not args.cma_sigma > 0:
        raise _common.UsageError(
            "--first-order-clip and --cma-sigma must be positive, got "
            f"{args.first_order_clip} and {args.cma_sigma}"
        )
    rollouts = args.population * args.ga_batch
    if rollouts % args.num_samples:
        raise _common.UsageError(
            f"--population x --ga-batch ({rollouts}) must be a multiple of "
            f"--num-samples ({args.num_samples}): both methods run equal rollouts"
        )
    presets = _common.preset_list("--presets", args.presets)
    args.lb_subsample = min(args.lb_subsample, args.test_n)
    _common.prepare_out(args.out)
    t_start = time.perf_counter()
    root = jax.random.key(args.seed)
    k_pool, k_val, k_test, k_run = jax.random.split(root, 4)
    pool = dist.random_tasks(k_pool, args.pool_n)
    validation = dist.random_tasks(k_val, args.validation_n)
    test = dist.random_tasks(k_test, args.test_n)
    chooser = dist.random_tasks(jax.random.fold_in(root, 4), args.selection_n)
    sub = dist.take(test, slice(0, args.lb_subsample))
    per_task_file = args.conclusions or os.path.join(args.out, "table2_conclusions.npz")
    per_task = {p: per_task_conclusions(per_task_file, p) for p in presets}  # early

    rows, history, results, timings, outcomes = [], [], {}, {}, []
    work = []
    budgets, ratios = [], {}
    for pi, preset in enumerate(presets):
        t0 = time.perf_counter()
        cfg = kdiff.preset(preset, "short", max_steps=args.max_steps)
        x0 = Conclusions.of(cfg.controller)
        opts = methods(args, cfg, pool, validation)
        fo_batch = dist.draw(jax.random.key(7), pool, args.ga_batch)
        ratio = {
            method: bench.population_gradient_ratio(
                cfg,
                fo_batch,
                population,
                args.first_order_gate,
                rounds=args.ratio_rounds,
            )
            for method, population in gradient_populations(args).items()
        }
        ratios[preset] = {m: r._asdict() for m, r in ratio.items()}
        timings[f"{preset}/ratio"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        runs, walls, trained = train(args, opts, x0, k_run, preset)
        work += trained
        timings[f"{preset}/train"] = time.perf_counter() - t0
        for method, rs in runs.items():
            for seed, r in enumerate(rs):
                cols = dict(r.history, wall_s=walls[method][seed])
                for i in range(len(r.history["cost"])):
                    history.append(
                        [preset, method, seed, i]
                        + [f"{float(cols[c][i]):.6g}" for c in HISTORY[4:]]
                    )
        t0 = time.perf_counter()
        default = Conclusions.of(cfg.controller)
        scores, chosen, best_method = selection(
            cfg, runs, default, chooser, args.max_failure_rate
        )
        timings[f"{preset}/selection"] = time.perf_counter() - t0
        # Each trained variant's run: the method's judged one, then every seed.
        trained = {m: runs[m][s] for m, s in chosen.items()}
        trained.update(
            {f"{m}/seed{s}": r for m, rs in runs.items() for s, r in enumerate(rs)}
        )
        variants = {"default": default}
        variants.update(per_task[preset])
        variants.update({f"trained:{n}": r.best for n, r in trained.items()})
        t0 = time.perf_counter()
        bound = lower_bounds(
            sub, float(cfg.robot.radius_mm), float(cfg.sim.goal_tolerance_mm)
        )

        def judge(variants, pi=pi, bound=bound, cfg=cfg):
            metrics = held_out(cfg, variants, test)
            key = jax.random.fold_in(k_test, pi)
            return {v: summarise(key, m, bound) for v, m in metrics.items()}, metrics

        summary, metrics = judge(variants)
        timings[f"{preset}/held_out"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        budgets += budget_rows(
            args, preset, opts, x0, k_run, runs, walls, chosen, summary, ratio, judge
        )
        timings[f"{preset}/budgets"] = time.perf_counter() - t0
        judged = ["default", *(f"trained:{m}" for m in chosen)]
        outcomes += outcome_rows(preset, metrics, judged)
        best = trained[best_method].best
        npz = os.path.join(args.out, f"trained_conclusions_{preset}.npz")
        with provenance.atomic_path(npz, ".npz") as tmp:
            np.savez(tmp, avoid=np.asarray(best.avoid), goal=np.asarray(best.goal))
        provenance.write_json_atomic(
            npz[: -len(".npz")] + ".json",
            provenance.provenance(
                preset=preset,
                sensor="short",
                method=best_method,
                run_seed=chosen[best_method],
                validation_cost=trained[best_method].best_cost,
                selection_cost=scores[best_method][0],
                selection_failures=scores[best_method][1],
                selection_n=args.selection_n,
                robot_steps=trained[best_method].robot_steps,
                seed=args.seed,
                settings=optim.describe(vars(args)),
                config=to_dict(cfg),
                units="mm/s",
                load=f"python -m kdiff simulate --preset {preset} --conclusions {npz}",
            ),
        )
        for v, row in summary.items():
            name = v.split(":", 1)[1] if v.startswith("trained:") else v
            run = trained.get(name)
            # Every run scored the defaults (its seed) first: their failures
            # are the bound the trained ones kept to.
            seed_failures = int(runs["ga"][0].state.allowed_failures)
            fails = seed_failures if v == "default" else ""
            rows.append(csv_row(preset, v, row, run, fails, scores.get(name)))
        results[preset] = {"summary": summary, "best_method": best_method}

    provenance.write_csv_atomic(
        os.path.join(args.out, "distribution.csv"), COLUMNS, rows
    )
    provenance.write_csv_atomic(
        os.path.join(args.out, "distribution_history.csv"), HISTORY, history
    )
    provenance.write_csv_atomic(
        os.path.join(args.out, "distribution_outcomes.csv"), OUTCOME_COLUMNS, outcomes
    )
    provenance.write_csv_atomic(
        os.path.join(args.out, "distribution_budgets.csv"), BUDGET_COLUMNS, budgets
    )
    timings["total"] = time.perf_counter() - t_start
    prov = provenance.provenance(
        settings=optim.describe(vars(args)),
        per_task_file=per_task_file,
        timings_s=timings,
        work=work,
        gradient_ratios=ratios,
        load_average=bench.load_average(),
        best_methods={p: r["best_method"] for p, r in results.items()},
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "distribution_provenance.json"), prov
    )
    report.main(["--out", args.out])
    print(
        f"[distribution] wrote {args.out}/distribution.* in {timings['total']:.0f} s",
        flush=True,
    )
    return results


if __name__ == "__main__":
    _common.command_line(main, "distribution")
