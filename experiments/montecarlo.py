"""Success rate and average speed over random scenarios -> results/montecarlo.*

The abstract of the paper claims "a good average speed and a satisfactory
target-reaching success rate" but never gives a number. This experiment
measures both, with 95 % confidence intervals (:mod:`kdiff.stats`), on
``--n`` random navigation tasks from :func:`kdiff.scenario.random_scenarios`
(start and target in a 600 mm arena at least 200 mm apart, a uniform start
heading, one to three 50 mm squares at 20-80 % of the straight line from
start to target with a N(0, 25 mm) lateral offset). Every controller variant
(the ``paper`` and ``khepera`` presets with the short and long sensor, and
the conclusions optimised by experiments/table2.py where
results/table2_conclusions.npz exists) runs the same scenarios as ONE jitted,
vmapped batch. A replicate of ``--replicate-n`` scenarios from an independent
key rides in the same batch (vmapped lanes do not interact, so this is the
same as a separate run without a second compile) and is checked against the
main sample with two-sample intervals.

Per variant: success (reached the target), collision and timeout rates
(Wilson intervals), the mean speed of the successful runs (path length over
time to target; normal interval), and the path excess over the geometric
lower bound of :mod:`kdiff.shortest_path` (percentile bootstrap), the latter
on the first ``--lb-subsample`` scenarios because one visibility-graph solve
costs milliseconds. Writes results/montecarlo.csv, montecarlo.md,
montecarlo_failures.png and montecarlo_provenance.json.

``--quick`` (tests): 256 + 128 tasks, a 24-task excess subsample and two
variants (paper/short, khepera/short; the optimised ones reuse their compiled
batches), because at that size compilation dominates the run time.
Usage: ``python -m experiments.montecarlo [--quick] [--out results]
[--variants all|paper/short,...] [--conclusions FILE] [--optimised row1/METHOD]``.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import kdiff
from kdiff import config as kconfig
from kdiff import plotting, provenance, shortest_path, sim, stats
from kdiff.cli import write_csv_atomic
from kdiff.controllers import Conclusions
from kdiff.scenario import Scenario, random_scenarios

BASE_VARIANTS = (
    ("paper", "short"),
    ("paper", "long"),
    ("khepera", "short"),
    ("khepera", "long"),
)
# The largest body among the variants: scenarios are drawn clear of it, so
# every variant runs the very same tasks.
SCENE_RADIUS_MM = kconfig.KHEPERA_RADIUS_MM
# A timed-out run that ends this close to the target was circling it.
NEAR_TARGET_MM = 30.0
# Two squares closer than one Khepera II body (70 mm) form a cluster.
CLUSTER_GAP_MM = 2 * kconfig.KHEPERA_RADIUS_MM
# The lower bound's corner arcs: 16 segments keep it a valid (slightly looser,
# by well under 1 mm) lower bound at a third of the cost of the default 64.
LB_ARC_SEGMENTS = 16
# The paper gives no threshold for a "satisfactory" success rate; ours.
SATISFACTORY_SUCCESS = 0.99
FAILURE_CLASSES = ("collision", "timeout near the target", "timeout elsewhere")
COLUMNS = (
    "variant",
    "preset",
    "sensor",
    "conclusions",
    "sample",
    "seed",
    "n",
    "successes",
    "success_rate",
    "success_lo",
    "success_hi",
    "collisions",
    "collision_rate",
    "collision_lo",
    "collision_hi",
    "timeouts",
    "timeout_rate",
    "timeout_lo",
    "timeout_hi",
    "mean_speed_mm_s",
    "speed_lo",
    "speed_hi",
    "mean_time_to_target_s",
    "excess_n",
    "mean_excess_pct",
    "excess_lo",
    "excess_hi",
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
    with np.load(path) as data:
        saved = {k: np.asarray(data[k]) for k in data.files}
    out, notes = [], []
    for preset_name in kconfig.PRESETS:
        found = None
        for prefix in (f"{preset_name}/{spec}", f"{preset_name}/{spec}/seed0"):
            parts = {
                part: saved[f"{prefix}/{part}"]
                for part in ("avoid", "goal")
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
        kconfig.validate(cfg)
        out.append(Variant(f"{preset_name}/short/optimised", cfg, prefix))
    return out, notes


# Config is an argument, so a variant that differs only in conclusions (the
# optimised ones) reuses the compiled batch of its base preset.
_batched_metrics = jax.jit(jax.vmap(sim.metrics_only, in_axes=(None, 0)))
_batched_rollout = jax.jit(jax.vmap(sim.rollout, in_axes=(None, 0)))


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


def lower_bounds(scenarios: Scenario, radius_mm: float, tol_mm: float) -> np.ndarray:
    """:func:`kdiff.shortest_path.lower_bound_to_goal` per scenario (mm)."""
    start = np.asarray(scenarios.start[:, :2], np.float64)
    target = np.asarray(scenarios.target, np.float64)
    centers = np.asarray(scenarios.centers, np.float64)
    sides = np.asarray(scenarios.sides, np.float64)
    return np.array(
        [
            shortest_path.lower_bound_to_goal(
                start[i],
                target[i],
                centers[i],
                sides[i],
                radius_mm,
                tol_mm,
                LB_ARC_SEGMENTS,
            )
            for i in range(len(sides))
        ]
    )


def summarise(key: jax.Array, metrics: dict, lower_bound: np.ndarray | None) -> dict:
    """Rates, speed and path excess of one sample, each with a 95 % interval.

    ``lower_bound`` (mm) covers the first ``len(lower_bound)`` scenarios;
    ``None`` skips the excess. Successful runs only enter the speed and the
    excess: a timeout's speed measures how fast it circled, not navigation.
    """
    reached, collided = metrics["reached"], metrics["collided"]
    timeout = ~reached & ~collided
    row = {"n": int(reached.size)}
    for name, flags in (
        ("success", reached),
        ("collision", collided),
        ("timeout", timeout),
    ):
        iv = stats.rate_interval(flags)
        row[f"{name}_count"] = int(flags.sum())
        row[name] = iv
    speeds = metrics["mean_speed_mm_s"][reached]
    row["speed"] = stats.mean_interval(speeds) if speeds.size >= 2 else None
    times = metrics["time_to_target_s"][reached]
    row["time_to_target_s"] = float(times.mean()) if times.size else float("nan")
    row["excess"], row["median_excess"], row["min_excess"] = None, None, None
    if lower_bound is not None:
        m = len(lower_bound)
        ok = reached[:m] & np.isfinite(lower_bound)
        excess = 100.0 * (metrics["path_length_mm"][:m][ok] / lower_bound[ok] - 1.0)
        if excess.size >= 2:
            row["excess"] = stats.bootstrap_mean_interval(key, excess)
            row["median_excess"] = float(np.median(excess))
            row["min_excess"] = float(excess.min())
    return row


def agreement(main: dict, rep: dict, main_metrics: dict, rep_metrics: dict):
    """Two-sample 95 % intervals of main - replicate; agree if they contain 0."""
    checks = []
    for name in ("success", "collision", "timeout"):
        iv = stats.rate_difference_interval(
            main[f"{name}_count"], main["n"], rep[f"{name}_count"], rep["n"]
        )
        checks.append((f"{name} rate", iv))
    a = main_metrics["mean_speed_mm_s"][main_metrics["reached"]]
    b = rep_metrics["mean_speed_mm_s"][rep_metrics["reached"]]
    if a.size >= 2 and b.size >= 2:
        checks.append(("mean speed (mm/s)", stats.mean_difference_interval(a, b)))
    return checks


def min_obstacle_gap(scenarios: Scenario) -> np.ndarray:
    """Smallest gap between two real squares of each scenario, mm (inf if one)."""
    c = np.asarray(scenarios.centers, np.float64)
    s = np.asarray(scenarios.sides, np.float64)
    d = (
        np.abs(c[:, :, None] - c[:, None, :])
        - 0.5 * (s[:, :, None] + s[:, None, :])[..., None]
    )
    gap = np.hypot(*np.maximum(d, 0.0).transpose(3, 0, 1, 2))
    n = s.shape[1]
    real = (s[:, :, None] > 0) & (s[:, None, :] > 0) & ~np.eye(n, dtype=bool)
    return np.where(real, gap, np.inf).min(axis=(1, 2))


def classify(metrics: dict) -> np.ndarray:
    """Failure class per run: -1 success, else an index into FAILURE_CLASSES."""
    reached, collided = metrics["reached"], metrics["collided"]
    near = metrics["final_distance_mm"] < NEAR_TARGET_MM
    return np.select(
        [reached, collided, near], [-1, 0, 1], default=2
    )  # shape=(n,), int


def _fmt_iv(iv, scale=1.0, digits=2) -> str:
    if iv is None:
        return "n/a"
    return (
        f"{scale * iv.estimate:.{digits}f} "
        f"[{scale * iv.lo:.{digits}f}, {scale * iv.hi:.{digits}f}]"
    )


def csv_row(variant: Variant, sample: str, seed: int, row: dict) -> list:
    def num(v, digits=6):
        return "" if v is None else f"{v:.{digits}g}"

    speed, excess = row["speed"], row["excess"]
    cells = {
        "variant": variant.name,
        "preset": variant.config.preset,
        "sensor": variant.config.sensor,
        "conclusions": variant.conclusions,
        "sample": sample,
        "seed": seed,
        "n": row["n"],
        "excess_n": 0 if excess is None else excess.n,
        "mean_time_to_target_s": num(row["time_to_target_s"]),
        "median_excess_pct": num(row["median_excess"]),
    }
    for name in ("success", "collision", "timeout"):
        iv = row[name]
        cells[f"{name}es" if name == "success" else f"{name}s"] = row[f"{name}_count"]
        cells[f"{name}_rate"] = num(iv.estimate)
        cells[f"{name}_lo"] = num(iv.lo)
        cells[f"{name}_hi"] = num(iv.hi)
    for prefix, iv, name in (
        ("speed", speed, "mean_speed_mm_s"),
        ("excess", excess, "mean_excess_pct"),
    ):
        cells[name] = num(None if iv is None else iv.estimate)
        cells[f"{prefix}_lo"] = num(None if iv is None else iv.lo)
        cells[f"{prefix}_hi"] = num(None if iv is None else iv.hi)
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

    One vmapped rollout per variant involved (NumPy leaves, unbatched).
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


def diagnose(traj, scenario: Scenario, dt_s: float, window_s: float = 2.0) -> dict:
    """What a failed run was doing at its end (from its unbatched trajectory).

    Returns the mean commanded wheel speeds ``(vL, vR)`` over the last
    ``window_s`` of the run, the final controller inputs ``(d_g, d_a, d_d)``,
    and the bearing (deg, relative to the heading, positive to the left) of
    the nearest point of the nearest square: at a collision, where the body
    was touched.
    """
    rows = np.flatnonzero(traj.valid)
    last = rows[-1]
    tail = rows[-max(1, round(window_s / dt_s)) :]
    x, y, heading = traj.poses[last]
    best, bearing = np.inf, float("nan")
    for c, side in zip(
        np.asarray(scenario.centers), np.asarray(scenario.sides), strict=True
    ):
        if side <= 0:
            continue
        q = np.clip((x, y), c - side / 2, c + side / 2)
        d = float(np.hypot(q[0] - x, q[1] - y))
        if d < best:
            best = d
            angle = np.degrees(np.arctan2(q[1] - y, q[0] - x) - heading)
            bearing = float((angle + 180.0) % 360.0 - 180.0)
    return {
        "tail_speeds_mm_s": traj.wheel_speeds[tail].mean(axis=0),
        "readings_mm": traj.readings[last],
        "bearing_deg": bearing,
    }


def failure_figure(path: str, variants, scenarios: Scenario, picks, trajectories):
    """Plot the picked failures' trajectories (one panel each), atomically."""
    import matplotlib.patches as mpatches
    import matplotlib.pyplot as plt

    cols = min(3, max(1, len(picks)))
    rows = max(1, -(-len(picks) // cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.6 * cols, 3.6 * rows), squeeze=False
    )
    for ax, (v, i, c) in zip(axes.ravel(), picks, strict=False):
        sc = take(scenarios, i)
        traj = trajectories[(v, i)]
        plotting.plot_trajectory(ax, traj, sc, sensed_range_mm=50.0)
        last = traj.poses[np.flatnonzero(traj.valid)[-1]]
        radius = float(variants[v].config.robot.radius_mm)
        if radius > 0:
            ax.add_patch(
                mpatches.Circle(last[:2], radius, fill=False, color="tab:purple")
            )
        ax.set_title(f"{variants[v].name}: {FAILURE_CLASSES[c]}\n#{i}", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_size(7)
        ax.yaxis.label.set_size(7)
    for ax in axes.ravel()[len(picks) :]:
        ax.axis("off")
    if not picks:
        axes[0, 0].text(0.5, 0.5, "no failures", ha="center", va="center")
    fig.tight_layout()
    plotting.save_figure(fig, path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--replicate-n", type=int, default=2_000)
    parser.add_argument("--lb-subsample", type=int, default=1_000)
    parser.add_argument("--max-steps", type=int, default=400)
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
    for name in ("n", "replicate_n", "lb_subsample", "max_steps"):
        if getattr(args, name) < 2:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 2")
    args.lb_subsample = min(args.lb_subsample, args.n)
    os.makedirs(args.out, exist_ok=True)
    t_start = time.perf_counter()
    key = jax.random.key(args.seed)
    k_main, k_rep, k_boot = jax.random.split(key, 3)
    main_sc = random_scenarios(k_main, args.n, robot_radius_mm=SCENE_RADIUS_MM)
    rep_sc = random_scenarios(k_rep, args.replicate_n, robot_radius_mm=SCENE_RADIUS_MM)
    batch = concat(main_sc, rep_sc)
    print(
        f"[montecarlo] {args.n} + {args.replicate_n} scenarios drawn in "
        f"{time.perf_counter() - t_start:.1f} s",
        flush=True,
    )
    conclusions = args.conclusions or os.path.join(args.out, "table2_conclusions.npz")
    variants = base_variants(args.max_steps, args.variants)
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
            f"success {_fmt_iv(main_row['success'], 100, 2)} %, "
            f"collision {_fmt_iv(main_row['collision'], 100, 2)} %, "
            f"timeout {_fmt_iv(main_row['timeout'], 100, 2)} %, "
            f"speed {_fmt_iv(main_row['speed'], 1, 1)} mm/s, "
            f"excess {_fmt_iv(main_row['excess'], 1, 2)} %",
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
    failure_figure(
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
        report(
            args, variants, results, notes, main_sc, picks, diagnoses, timings, prov
        ),
    )
    print(
        f"[montecarlo] wrote {args.out}/montecarlo.csv, montecarlo.md, "
        f"montecarlo_failures.png in {timings['total']:.1f} s",
        flush=True,
    )
    return results


def _failure_table(variants, results, gaps, counts):
    lines = [
        "| variant | failures | collision | timeout near target | timeout away "
        f"| with a cluster (gap < {CLUSTER_GAP_MM:g} mm) | with 3 squares |",
        "|---|---|---|---|---|---|---|",
    ]
    cluster_all = np.isfinite(gaps) & (gaps < CLUSTER_GAP_MM)
    for v, r in zip(variants, results, strict=True):
        fail = r["classes"] >= 0
        k = int(fail.sum())
        per = [int(np.sum(r["classes"] == c)) for c in range(len(FAILURE_CLASSES))]

        def share(mask, fail=fail, k=k):
            return "-" if k == 0 else f"{100 * np.sum(mask & fail) / k:.0f} %"

        lines.append(
            f"| {v.name} | {k} | {per[0]} | {per[1]} | {per[2]} "
            f"| {share(cluster_all)} | {share(counts == 3)} |"
        )
    lines.append(
        f"| *all scenarios* | {len(gaps)} | | | | "
        f"{100 * cluster_all.mean():.0f} % | {100 * np.mean(counts == 3):.0f} % |"
    )
    return lines


def _examples_table(variants, results, scenarios, picks, diagnoses):
    lines = [
        "| variant | # | class | start (x, y, heading) | target | squares at "
        "| steps | final distance (mm) | vL, vR over the last 2 s (mm/s) "
        "| final d_g, d_a, d_d (mm) | nearest square at (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    start = np.asarray(scenarios.start)
    target = np.asarray(scenarios.target)
    centers, sides = np.asarray(scenarios.centers), np.asarray(scenarios.sides)
    for v, i, c in picks:
        m, d = results[v]["metrics"], diagnoses[(v, i)]
        squares = ", ".join(
            f"({x:.0f}, {y:.0f})"
            for (x, y), s in zip(centers[i], sides[i], strict=True)
            if s > 0
        )
        vl, vr = d["tail_speeds_mm_s"]
        readings = ", ".join(f"{r:.0f}" for r in d["readings_mm"])
        lines.append(
            f"| {variants[v].name} | {i} | {FAILURE_CLASSES[c]} "
            f"| ({start[i, 0]:.0f}, {start[i, 1]:.0f}, {start[i, 2]:.2f}) "
            f"| ({target[i, 0]:.0f}, {target[i, 1]:.0f}) | {squares} "
            f"| {int(m['steps'][i])} | {m['final_distance_mm'][i]:.1f} "
            f"| {vl:.1f}, {vr:.1f} | {readings} | {d['bearing_deg']:.0f} |"
        )
    return lines


def _pct(iv) -> str:
    return f"{100 * iv.estimate:.2f} % [{100 * iv.lo:.2f}, {100 * iv.hi:.2f}]"


def _meaning(variants, results, gaps) -> list[str]:
    """Plain-language reading of the table, every number taken from it."""
    by_name = {v.name: (v, r["main"]) for v, r in zip(variants, results, strict=True)}
    default = [(v, m) for v, m in by_name.values() if v.conclusions == "default"]
    default_results = [
        (v, r)
        for v, r in zip(variants, results, strict=True)
        if v.conclusions == "default"
    ]
    if not default:
        return []
    worst = min(default, key=lambda vm: vm[1]["success"].lo)
    fails = np.stack([r["classes"] >= 0 for v, r in default_results])
    any_fail = fails.any(axis=0)
    cluster = np.isfinite(gaps) & (gaps < CLUSTER_GAP_MM)
    thr = SATISFACTORY_SUCCESS
    groups = (
        ("holds (whole interval above it) for", lambda iv: iv.lo >= thr),
        ("fails (whole interval below it) for", lambda iv: iv.hi < thr),
        ("is undecided at this sample size for", lambda iv: iv.lo < thr <= iv.hi),
    )
    verdict = "; ".join(
        f"{label} {', '.join(names)}"
        for label, test in groups
        if (names := [v.name for v, m in default if test(m["success"])])
    )
    lines = ["**What it means.**", ""]
    lines.append(
        "- *Success rate.* With their default rule bases the controllers reach "
        "the target in "
        + ", ".join(f"{v.name} {_pct(m['success'])}" for v, m in default)
        + " of the tasks; the lowest lower bound is "
        f"{100 * worst[1]['success'].lo:.2f} % ({worst[0].name}). Taking "
        f'{100 * SATISFACTORY_SUCCESS:g} % as "satisfactory" (the paper '
        f"gives no threshold), the abstract's claim {verdict}."
        + (
            f" Of the tasks that fail for at least one of these variants, "
            f"{100 * cluster[any_fail].mean():.0f} % hold a cluster, against "
            f"{100 * cluster.mean():.0f} % of all tasks."
            if any_fail.any()
            else ""
        )
    )
    speeds = [(v, m) for v, m in default if m["speed"] is not None]
    if speeds:
        cfg = speeds[0][0].config
        # The goal controller's cruise speed: its largest forward conclusion.
        cruise = float(np.max(np.mean(np.asarray(cfg.controller.goal.conclusions), 1)))
        lo = min(m["speed"].estimate for _, m in speeds)
        hi = max(m["speed"].estimate for _, m in speeds)
        lines.append(
            f"- *Average speed.* Successful runs average {lo:.1f}-{hi:.1f} mm/s "
            f"(intervals in the table), {100 * lo / cruise:.0f}-"
            f"{100 * hi / cruise:.0f} % of the goal controller's cruise speed "
            f"of {cruise:.0f} mm/s: it slows down near the target, turns almost "
            "in place when it starts facing away, and slows in front of "
            'squares. The paper does not say what a "good" average speed is; '
            "this is the number behind the claim."
        )
    for preset_name in kconfig.PRESETS:
        pair = [by_name.get(f"{preset_name}/{s}") for s in kconfig.SENSORS]
        if None in pair or pair[0][1]["excess"] is None or pair[1][1]["excess"] is None:
            continue
        (_, short), (_, long) = pair
        lines.append(
            f"- *Long-range sensor, {preset_name}.* Success {_pct(short['success'])}"
            f" (short) vs {_pct(long['success'])} (long); path excess "
            f"{_fmt_iv(short['excess'])} vs {_fmt_iv(long['excess'])} %. "
            "The paper added the 300 mm sensor for smoother, more optimal "
            "paths; read the two rows side by side to see whether that shows "
            "up over many tasks (the tasks are the same for both)."
        )
    excess = [(v, m) for v, m in default if m["excess"] is not None]
    if excess:
        lines.append(
            "- *Path excess.* Over the shortest collision-free path for the same "
            "body: "
            + ", ".join(f"{v.name} {m['excess'].estimate:.1f} %" for v, m in excess)
            + ". For the Khepera body the bound hugs the squares with the 35 mm "
            "body touching them, while the rim sensors start avoiding at 50 mm, "
            "so its excess is larger than the particle's."
        )
    for v, m in by_name.values():
        if v.conclusions == "default":
            continue
        base = by_name.get(f"{v.config.preset}/{v.config.sensor}")
        if base is None:
            continue
        lines.append(
            f"- *Optimised conclusions, {v.config.preset}.* Success "
            f"{_pct(m['success'])} vs {_pct(base[1]['success'])} with the "
            f"default rule base; collisions {_pct(m['collision'])} vs "
            f"{_pct(base[1]['collision'])}."
        )
    return [*lines, ""]


def _load(prov) -> str:
    load = prov.get("load_average")
    return "n/a" if load is None else "/".join(f"{x:.1f}" for x in load)


def _agreement_section(args, variants, results) -> list[str]:
    checks = [
        (v, r, label, iv)
        for v, r in zip(variants, results, strict=True)
        for label, iv in r["checks"]
    ]
    agree = sum(iv.contains(0.0) for *_, iv in checks)

    def parts(r, label):
        key = label.split()[0] if "rate" in label else "speed"
        scale, unit = (1.0, "") if key == "speed" else (100.0, " %")
        return r["main"][key], r["replicate"][key], scale, unit

    def overlap(r, label):
        m, rep, *_ = parts(r, label)
        return m.lo <= rep.hi and rep.lo <= m.hi

    overlaps = sum(overlap(r, label) for _, r, label, _ in checks)
    lines = [
        "### Independent re-run",
        "",
        f"A replicate of {args.replicate_n} tasks from an independent key (split "
        f"from seed {args.seed}) ran in the same batches. Two criteria: the "
        "strict one, a 95 % interval for main - replicate (Newcombe's hybrid "
        "score interval for rates, Welch's normal interval for the speed) that "
        "contains 0, and the looser one, the two 95 % intervals overlap. "
        f"**{agree} of {len(checks)} strict checks agree; the intervals overlap "
        f"in {overlaps} of {len(checks)}.**",
        "",
        "| variant | quantity | main | replicate | difference [95 %] | strict "
        "| overlap |",
        "|---|---|---|---|---|---|---|",
    ]
    for v, r, label, iv in checks:
        m, rep, scale, unit = parts(r, label)
        lines.append(
            f"| {v.name} | {label} | {_fmt_iv(m, scale)}{unit} "
            f"| {_fmt_iv(rep, scale)}{unit} | {_fmt_iv(iv, scale)}{unit} "
            f"| {'yes' if iv.contains(0.0) else '**no**'} "
            f"| {'yes' if overlap(r, label) else '**no**'} |"
        )
    lines.append("")
    failed = [(v, r, label) for v, r, label, iv in checks if not iv.contains(0.0)]
    if failed:
        counts = "; ".join(
            f"{v.name} {label}: {r['main'][label.split()[0] + '_count']}/"
            f"{r['main']['n']} vs {r['replicate'][label.split()[0] + '_count']}/"
            f"{r['replicate']['n']}"
            if "rate" in label
            else f"{v.name} {label}"
            for v, r, label in failed
        )
        lines += [
            f"Strict disagreements ({counts}). How to read them: at 95 % one "
            "independent check in 20 fails by chance alone, but these checks "
            "are not independent. A variant's three rates sum to 1 (with no "
            "collisions, success and timeout are the same check twice), and "
            "all variants run the same tasks, so a replicate that happens to "
            "hold more hard tasks (clusters) shows up in several variants at "
            "once. Rare events are the fragile case: a rate made of a handful "
            "of failures has a wide relative uncertainty, and its Wilson "
            "interval is only approximately 95 % at such counts.",
            "",
        ]
    return lines


def report(
    args, variants, results, notes, scenarios, picks, diagnoses, timings, prov
) -> str:
    """The markdown fragment: setup, table, agreement check, failures."""
    dt = float(variants[0].config.robot.dt_s)
    budget_s = args.max_steps * dt
    lines = ["## Monte-Carlo: success rate and average speed", ""]
    if args.quick:
        lines += ["**QUICK toy-size run: the numbers below are not results.**", ""]
    lines += [
        'The abstract claims "a good average speed and a satisfactory '
        'target-reaching success rate" without numbers. Here both are '
        f"measured on {args.n} random tasks (`kdiff.scenario.random_scenarios`, "
        f"seed {args.seed}): start and target uniform in a 600 mm square arena "
        "and at least 200 mm apart, a uniform random start heading (the robot "
        "may start facing away), and 1-3 squares of 50 mm centred at 20-80 % of "
        "the straight line with a N(0, 25 mm) sideways offset, so most tasks "
        "put an obstacle on or near the direct route; squares may overlap. "
        f"Every variant runs the same tasks (drawn clear of the 35 mm body) as "
        f"one jitted, vmapped batch, with a budget of {args.max_steps} steps "
        f"({budget_s:g} s at T = {dt:g} s; a straight crossing of the arena at "
        "the 120 mm/s cruise speed takes about 7 s).",
        "",
        "Success: the target was reached (within the 2 mm tolerance) without "
        "touching a square; collision: the body touched a square (checked at "
        "the sampled poses); timeout: neither within the budget. Mean speed: "
        "path length / time to target over the successful runs (the goal "
        "controller slows down within about 100 mm of the target, so this is "
        "well below the cruise speed). Path excess: path length over the "
        "shortest collision-free path for the same body (`kdiff.shortest_path`, "
        "minus the goal tolerance), in %, over the successful runs among the "
        f"first {args.lb_subsample} tasks (a uniform subsample: the tasks are "
        "i.i.d.; one visibility-graph solve costs milliseconds, 10 000 per "
        "clearance would dominate the run). Brackets: 95 % intervals; "
        "Wilson score for rates, normal for the speed, percentile bootstrap "
        "(2000 resamples, explicit key) for the excess.",
        "",
        "| variant | conclusions | success % | collision % | timeout % "
        "| mean speed (mm/s) | path excess % (n) | median excess % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v, r in zip(variants, results, strict=True):
        m = r["main"]
        ex = m["excess"]
        med = "n/a" if m["median_excess"] is None else f"{m['median_excess']:.2f}"
        lines.append(
            f"| {v.name} | {v.conclusions} | {_fmt_iv(m['success'], 100)} "
            f"| {_fmt_iv(m['collision'], 100)} | {_fmt_iv(m['timeout'], 100)} "
            f"| {_fmt_iv(m['speed'], 1, 1)} "
            f"| {_fmt_iv(ex)} ({0 if ex is None else ex.n}) "
            f"| {med} |"
        )
    lines.append("")
    lines += _meaning(variants, results, min_obstacle_gap(scenarios))
    if notes:
        lines += [
            "Optimised variants skipped: " + "; ".join(notes) + ".",
            "",
        ]
    if any(v.conclusions != "default" for v in variants):
        lines += [
            "The optimised conclusions were fitted by experiments/table2.py to "
            "ONE task (Table 2's row 1, start facing the target); here they are "
            "tested on tasks they were not fitted to, so this row measures how "
            "well a single-scenario optimisation generalises.",
            "",
        ]
    negative = [
        (v.name, r["main"]["min_excess"])
        for v, r in zip(variants, results, strict=True)
        if r["main"]["min_excess"] is not None and r["main"]["min_excess"] < 0
    ]
    if negative:
        lines += [
            "Some paths come out shorter than the lower bound ("
            + ", ".join(f"{n}: min {e:.2f} %" for n, e in negative)
            + "): collisions are checked at the sampled poses only, so a "
            "chord between two samples may cut a corner of a square.",
            "",
        ]

    lines += _agreement_section(args, variants, results)
    gaps = min_obstacle_gap(scenarios)
    counts = np.sum(np.asarray(scenarios.sides) > 0, axis=1)
    lines += [
        "### Failures",
        "",
        "Failure classes: collision; timeout ending within "
        f"{NEAR_TARGET_MM:g} mm of the target (it arrived too late or is "
        "circling it); timeout elsewhere. A *cluster* is two squares less "
        "than one Khepera body "
        f"({CLUSTER_GAP_MM:g} mm) apart or overlapping; the last row gives how "
        "common clusters and three-square tasks are among all tasks.",
        "",
        *_failure_table(variants, results, gaps, counts),
        "",
    ]
    if picks:
        lines += [
            "One example of each failure mode (for every variant and class "
            "that occurred, its first case), plotted below (blue: goal "
            "controller; red: avoidance controller; dashed: 50 mm around each "
            "square; purple circle: the body at the end). The diagnostic "
            "columns: the mean commanded wheel speeds over the last 2 s, the "
            "controller inputs at the end, and the bearing of the nearest "
            "square from the heading (positive to the left; at a collision, "
            "where the body was touched).",
            "",
            *_examples_table(variants, results, scenarios, picks, diagnoses),
            "",
            "![failure cases](montecarlo_failures.png)",
            "",
            *FAILURE_NOTES,
            "",
        ]
    else:
        lines += ["No failures in any variant.", ""]
    lines += [
        "Timing: "
        + ", ".join(f"{k} {t:.1f} s" for k, t in timings.items())
        + f" (backend {prov['backend']}, {prov['cpu_count']} CPUs, load average "
        f"{_load(prov)} over 1/5/15 min at the end; above the CPU count, other "
        "jobs shared the machine and the times are inflated).",
        "",
        f"Provenance: git {prov['git']['revision']} (dirty={prov['git']['dirty']}), "
        f"jax {prov['jax']}, {prov['device']}, seed {args.seed}; "
        "montecarlo_provenance.json has every config.",
        "",
    ]
    return "\n".join(lines)


# What we saw when we inspected every failure of the four default variants
# in the full run (seed 0). Qualitative on purpose: the counts and the
# diagnostics in the tables are recomputed on every run.
FAILURE_NOTES = (
    "What the failures look like (we inspected every failure of the four "
    "default variants in the full run, seed 0; the tables above carry the "
    "numbers):",
    "",
    "- **Khepera body, collision in a narrow passage** (most collisions with "
    "the long sensor). The 70 mm body is steered between two squares whose gap "
    "is about its own width (the cluster column): both side inputs read near, "
    "the long front ray sees nothing, and the body touches a corner to its "
    "front-right or front-left (the bearing column), in a direction between "
    "the discrete rays of the IR beams (three rays 15 deg apart per beam). A "
    "corner that slips between two rays is never seen.",
    "- **Khepera body, head-on creep** (most of the short sensor's collisions). "
    "The "
    "front input falls to 0 mm while the robot still moves forward at a few "
    "mm/s, usually in the concave corner of two overlapping or nearly "
    "touching squares. With Gaussian sets the 'medium' front set keeps a "
    "membership of exp(-2) at 0 mm, so the Takagi-Sugeno blend never commands "
    "exactly zero forward speed, and the body creeps into the face.",
    "- **Particle robot, stalled in a pocket** (the paper preset's timeouts, "
    "mostly with the long sensor). The robot ends pressed into the pocket in "
    "front of two squares with all three inputs near; forward speed and turn "
    "nearly cancel and it crawls at a few mm/s, sometimes chattering as a "
    "side ray flickers between hit and miss, until the budget runs out. With "
    "the 300 mm sensor the front sets are scaled to 300 mm, so a face a few mm "
    "away is fully 'near' with almost no 'medium' (forward) share; we think "
    "this is why the long sensor stalls more often than the short one.",
    "- **Khepera body, circling** (timeouts elsewhere). A few runs end in a "
    "loop of a few centimetres next to a cluster, one wheel fast and the "
    "other near zero (the speed column): the goal controller turns it back "
    "towards the squares, the avoidance controller turns it away again, and "
    "the hard switch between them makes this a limit cycle.",
    "- **Late arrival** (timeouts near the target). Rare: a run that started "
    "facing away, went slowly round a cluster and was a few mm short of the "
    "target when the budget ran out; not a navigation failure as such.",
)


if __name__ == "__main__":
    main()
