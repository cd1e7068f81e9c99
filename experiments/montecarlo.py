"""Success rate and average speed over random scenarios -> results/montecarlo.*

The abstract of the paper claims "a good average speed and a satisfactory
target-reaching success rate" but never gives a number. This experiment
measures both, with 95 % confidence intervals (:mod:`kdiff.analysis.stats`), on
``--n`` random navigation tasks from :func:`kdiff.world.random_scenarios`
(start and target in a 600 mm arena at least 200 mm apart, a uniform start
heading, one to three 50 mm squares at 20-80 % of the straight line from
start to target with a N(0, 25 mm) lateral offset). Every controller variant
(the ``paper`` and ``khepera`` presets with the short and long sensor, and
the conclusions optimised by experiments/table2.py where
results/table2_conclusions.npz exists) runs the same scenarios as ONE batched
call (:func:`kdiff.sim.metrics_batch`). A replicate of ``--replicate-n``
scenarios from an independent key rides in the same batch (lanes do not
interact, so this is the same as a separate run without a second compile) and
is checked against the main sample with two-sample intervals.

Per variant: success (reached the target), collision and timeout rates
(Wilson intervals), the mean speed of the successful runs (path length over
time to target; normal interval), and the path excess over the geometric
lower bound of :mod:`kdiff.analysis.lower_bound` (percentile bootstrap), the latter
on the first ``--lb-subsample`` scenarios because one visibility-graph solve
costs milliseconds. Writes results/montecarlo.csv and
montecarlo_provenance.json; its report step (:mod:`experiments.report.montecarlo`)
writes montecarlo.md and montecarlo_failures.png.

``--quick`` (tests): 256 + 128 tasks, a 24-task excess subsample and two
variants (paper/short, khepera/short; the optimised ones reuse their compiled
batches), because at that size compilation dominates the run time.
Usage: ``python -m experiments.montecarlo [--quick] [--out results]
[--variants all|paper/short,...] [--conclusions FILE] [--optimised row1/METHOD]``.
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import kdiff
from experiments import _common
from experiments.report import montecarlo as report
from kdiff import config as kconfig
from kdiff import sim, validate
from kdiff.analysis.outcomes import (
    EXCESS_COLUMNS,
    FAILURE_CLASSES,
    RATE_COLUMNS,
    agreement,
    classify,
    diagnose,
    lower_bounds,
    min_obstacle_gap,
    outcome_cells,
    summarise,
)
from kdiff.io import conclusions as conclusion_files
from kdiff.io import provenance
from kdiff.io.provenance import write_csv_atomic
from kdiff.model.controllers import Conclusions
from kdiff.optim.distribution import MAX_STEPS, random_tasks
from kdiff.world.scenario import Scenario

BASE_VARIANTS = (
    ("paper", "short"),
    ("paper", "long"),
    ("khepera", "short"),
    ("khepera", "long"),
)
COLUMNS = (
    "variant",
    "preset",
    "sensor",
    "conclusions",
    "sample",
    "seed",
    *RATE_COLUMNS,
    "mean_time_to_target_s",
    *EXCESS_COLUMNS,
    "median_excess_pct",
)


class Variant(NamedTuple):
    """One controller to evaluate: a resolved config and where it came from."""

    name: str
    config: kconfig.Config
    conclusions: str  # "default" or the npz key prefix of the optimised ones


def base_variants(max_steps: int, names: str = "all") -> list[Variant]:
    """Preset x sensor combinations with the default rule bases.

    Args:
        max_steps: rollout budget.
        names: ``"all"`` (the four of ``BASE_VARIANTS``) or a comma-separated
            subset such as ``"paper/short,khepera/long"``.
    """
    known = [f"{p}/{s}" for p, s in BASE_VARIANTS]
    wanted = known if names == "all" else [n.strip() for n in names.split(",")]
    unknown = sorted(set(wanted) - set(known))
    if unknown or not wanted:
        raise ValueError(f"unknown variants {unknown}; choose from {known} or 'all'")
    return [
        Variant(name, kdiff.preset(*name.split("/"), max_steps=max_steps), "default")
        for name in known
        if name in wanted
    ]


def optimised_variants(path: str, spec: str, max_steps: int):
    """Variants with the conclusions experiments/table2.py saved, if present.

    ``spec`` is ``row/method`` (e.g. ``row1/full_horizon_gradient``); the npz
    key of preset ``P`` is ``P/row/method[/seed0]/avoid|goal``. Table 2
    optimises with the short sensor, so that is the sensor used here.

    Returns:
        ``(variants, notes)``: the variants found and one line per preset or
        file that was not, for the report.
    """
    if not os.path.exists(path):
        return [], [f"`{path}` not found (run experiments.table2 first)"]
    try:
        saved = conclusion_files.read_arrays(path)
    except ValueError as e:
        raise _common.UsageError(f"--conclusions: {e}") from None
    out, notes = [], []

    def checked(name, shape):
        try:
            return validate.check_array(f"{path!r}: {name!r}", saved[name], shape)
        except ValueError as e:
            raise _common.UsageError(f"--conclusions: {e}") from None

    for preset_name in kconfig.PRESETS:
        found = None
        for prefix in (f"{preset_name}/{spec}", f"{preset_name}/{spec}/seed0"):
            parts = {
                part: checked(f"{prefix}/{part}", shape)
                for part, shape in conclusion_files.SHAPES.items()
                if f"{prefix}/{part}" in saved
            }
            if parts:
                found = prefix, parts
                break
        if found is None:
            notes.append(f"no `{preset_name}/{spec}` conclusions in `{path}`")
            continue
        prefix, parts = found
        cfg = kconfig.with_conclusions(
            kdiff.preset(preset_name, "short", max_steps=max_steps),
            Conclusions(**{part: jnp.asarray(v) for part, v in parts.items()}),
        )
        kconfig.check(cfg)
        out.append(Variant(f"{preset_name}/short/optimised", cfg, prefix))
    return out, notes


# The batched entry points take the config as a traced argument, so a variant
# that differs only in conclusions (the optimised ones) reuses the compiled
# batch of its base preset.
_batched_metrics = sim.metrics_batch
_batched_rollout = sim.rollout_batch


def concat(a: Scenario, b: Scenario) -> Scenario:
    """Two scenario batches (same slot count) as one."""
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)


def take(scenarios: Scenario, idx) -> Scenario:
    """The scenarios at ``idx`` (an index array or a slice)."""
    return jax.tree_util.tree_map(lambda x: x[idx], scenarios)


def run_batch(cfg: kconfig.Config, scenarios: Scenario) -> dict:
    """Metrics of every scenario as a dict of NumPy arrays."""
    metrics = jax.block_until_ready(_batched_metrics(cfg, scenarios))
    return {k: np.asarray(v) for k, v in metrics._asdict().items()}


def slice_metrics(metrics: dict, idx) -> dict:
    return {k: v[idx] for k, v in metrics.items()}


def csv_row(variant: Variant, sample: str, seed: int, row: dict) -> list:
    def num(v, digits=6):
        return "" if v is None else f"{v:.{digits}g}"

    cells = {
        "variant": variant.name,
        "preset": variant.config.preset,
        "sensor": variant.config.sensor,
        "conclusions": variant.conclusions,
        "sample": sample,
        "seed": seed,
        "mean_time_to_target_s": num(row["time_to_target_s"]),
        "median_excess_pct": num(row["median_excess"]),
        **outcome_cells(row),
    }
    return [cells[c] for c in COLUMNS]


def pick_failures(variants, results, max_picks: int = 6) -> list[tuple[int, int, int]]:
    """``(variant index, scenario index, class)``: one example per failure mode.

    For every variant and failure class that occurred, the first such
    scenario (in scenario order); the default rule bases come first, then
    the optimised ones, each class by class, at most ``max_picks`` in all.
    """
    picks = []
    for optimised in (False, True):
        for c in range(len(FAILURE_CLASSES)):
            for v, r in enumerate(results):
                if (variants[v].conclusions != "default") != optimised:
                    continue
                hits = np.flatnonzero(r["classes"] == c)
                if hits.size and len(picks) < max_picks:
                    picks.append((v, int(hits[0]), c))
    return sorted(picks, key=lambda p: (p[0], p[2]))


def failure_trajectories(variants, scenarios: Scenario, picks) -> dict:
    """Full trajectories of the picked runs, ``{(variant, scenario): Trajectory}``.

    One batched rollout per variant involved (NumPy leaves, unbatched).
    """
    out = {}
    for v in sorted({p[0] for p in picks}):
        idx = np.array([i for vv, i, _ in picks if vv == v])
        traj, _ = _batched_rollout(variants[v].config, take(scenarios, idx))
        for j, i in enumerate(idx):
            out[(v, int(i))] = jax.tree_util.tree_map(
                lambda x, j=j: np.asarray(x[j]), traj
            )
    return out


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--replicate-n", type=int, default=2_000)
    parser.add_argument("--lb-subsample", type=int, default=1_000)
    parser.add_argument("--max-steps", type=int, default=MAX_STEPS)
    parser.add_argument(
        "--conclusions",
        default=None,
        help="npz of optimised conclusions (default: <out>/table2_conclusions.npz)",
    )
    parser.add_argument("--optimised", default="row1/full_horizon_gradient")
    parser.add_argument(
        "--variants", default=None, help="'all' or e.g. paper/short,khepera/long"
    )
    args = parser.parse_args(argv)
    if args.quick:
        # Toy size: compile time dominates, so two variants whose compiled
        # batches the optimised variants (short sensor) reuse.
        args.n, args.replicate_n, args.lb_subsample = 256, 128, 24
        args.variants = args.variants or "paper/short,khepera/short"
    args.variants = args.variants or "all"
    _common.at_least(args, 2, "n", "replicate_n", "lb_subsample", "max_steps")
    args.lb_subsample = min(args.lb_subsample, args.n)
    try:
        variants = base_variants(args.max_steps, args.variants)
    except ValueError as e:
        raise _common.UsageError(f"--variants: {e}") from None
    _common.prepare_out(args.out)
    t_start = time.perf_counter()
    key = jax.random.key(args.seed)
    k_main, k_rep, k_boot = jax.random.split(key, 3)
    # The task distribution (one function, shared with experiments/distribution.py).
    main_sc = random_tasks(k_main, args.n)
    rep_sc = random_tasks(k_rep, args.replicate_n)
    batch = concat(main_sc, rep_sc)
    print(
        f"[montecarlo] {args.n} + {args.replicate_n} scenarios drawn in "
        f"{time.perf_counter() - t_start:.1f} s",
        flush=True,
    )
    conclusions = args.conclusions or os.path.join(args.out, "table2_conclusions.npz")
    extra, notes = optimised_variants(conclusions, args.optimised, args.max_steps)
    variants += extra

    t0 = time.perf_counter()
    sub = take(main_sc, slice(0, args.lb_subsample))
    bounds = {}
    for v in variants:
        r, tol = float(v.config.robot.radius_mm), float(v.config.sim.goal_tolerance_mm)
        if (r, tol) not in bounds:
            bounds[(r, tol)] = lower_bounds(sub, r, tol)
    t_lb = time.perf_counter() - t0
    print(
        f"[montecarlo] lower bounds on {args.lb_subsample} scenarios x "
        f"{len(bounds)} clearances in {t_lb:.1f} s",
        flush=True,
    )

    results, timings = [], {"lower_bounds": t_lb}
    for vi, v in enumerate(variants):
        t0 = time.perf_counter()
        metrics = run_batch(v.config, batch)
        wall = time.perf_counter() - t0
        timings[v.name] = wall
        m_main = slice_metrics(metrics, slice(0, args.n))
        m_rep = slice_metrics(metrics, slice(args.n, None))
        lb = bounds[
            (float(v.config.robot.radius_mm), float(v.config.sim.goal_tolerance_mm))
        ]
        main_row = summarise(jax.random.fold_in(k_boot, vi), m_main, lb)
        rep_row = summarise(k_boot, m_rep, None)
        results.append(
            {
                "main": main_row,
                "replicate": rep_row,
                "checks": agreement(main_row, rep_row, m_main, m_rep),
                "classes": classify(m_main),
                "metrics": m_main,
            }
        )
        print(
            f"[montecarlo] {v.name:24s} {len(batch.sides)} runs in {wall:5.1f} s: "
            f"success {report.fmt_interval(main_row['success'], 100, 2)} %, "
            f"collision {report.fmt_interval(main_row['collision'], 100, 2)} %, "
            f"timeout {report.fmt_interval(main_row['timeout'], 100, 2)} %, "
            f"speed {report.fmt_interval(main_row['speed'], 1, 1)} mm/s, "
            f"excess {report.fmt_interval(main_row['excess'], 1, 2)} %",
            flush=True,
        )

    write_csv_atomic(
        os.path.join(args.out, "montecarlo.csv"),
        COLUMNS,
        [
            csv_row(v, sample, args.seed, r[sample])
            for v, r in zip(variants, results, strict=True)
            for sample in ("main", "replicate")
        ],
    )
    t0 = time.perf_counter()
    picks = pick_failures(variants, results)
    trajectories = failure_trajectories(variants, main_sc, picks)
    report.failure_figure(
        os.path.join(args.out, "montecarlo_failures.png"),
        variants,
        main_sc,
        picks,
        trajectories,
    )
    diagnoses = {
        (v, i): diagnose(
            trajectories[(v, i)], take(main_sc, i), float(variants[v].config.robot.dt_s)
        )
        for v, i, _ in picks
    }
    timings["failure_figure"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    prov = provenance.provenance(
        seed=args.seed,
        n=args.n,
        replicate_n=args.replicate_n,
        lb_subsample=args.lb_subsample,
        max_steps=args.max_steps,
        quick=args.quick,
        variants_arg=args.variants,
        conclusions_file=conclusions,
        variants={v.name: v.conclusions for v in variants},
        configs={v.name: kconfig.to_dict(v.config) for v in variants},
        timings_s=timings,
        load_average=os.getloadavg() if hasattr(os, "getloadavg") else None,
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "montecarlo_provenance.json"), prov
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "montecarlo.md"),
        report.markdown(
            args,
            variants,
            results,
            notes,
            main_sc,
            min_obstacle_gap(main_sc),
            picks,
            diagnoses,
            timings,
            prov,
        ),
    )
    print(
        f"[montecarlo] wrote {args.out}/montecarlo.csv, montecarlo.md, "
        f"montecarlo_failures.png in {timings['total']:.1f} s",
        flush=True,
    )
    return results


if __name__ == "__main__":
    _common.command_line(main, "montecarlo")
