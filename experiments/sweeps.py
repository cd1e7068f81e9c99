"""Hyper-parameter sweeps with kdiff.sweep -> results/sweeps.md and figures.

(a) sensing: success rate and path excess over the shortest collision-free
    path against the range of the Khepera's added front sensor (50-300 mm) and
    a scale factor on every avoidance membership width;
(b) online: the path length of the online gradient rule, eq. (9)-(10), against
    its step eps and the sample period T, and where it diverges;
(c) ga: the GA's quality (best cost / cost of the hand-designed conclusions)
    against its population size at a fixed budget of simulated robot-steps.

Each sweep writes ``results/sweeps/<name>/sweep.csv`` (one row per
configuration x scenario) and ``sweep.json`` (its provenance and full
specification), a figure ``results/sweeps_<name>.png``, and a paragraph of
``results/sweeps.md`` whose numbers are computed from the table.
Usage: ``python -m experiments.sweeps [--quick] [--out results]``.
"""

from __future__ import annotations

import concurrent.futures
import os
import time

import jax
import matplotlib.pyplot as plt
import numpy as np

import kdiff
from experiments import _common
from kdiff import sweep
from kdiff.io import provenance
from kdiff.sweep import plots as sweep_plots
from kdiff.viz import plotting
from kdiff.world.sampler import random_scenarios
from kdiff.world.scenario import Scenario

KHEPERA_RADIUS_MM = kdiff.config.KHEPERA_RADIUS_MM
# The khepera preset's "long" layout: 8 IR beams of 3 rays, then the added
# front ray, index 24 (kdiff.model.sensors.khepera_ir_layout).
LONG_FRONT_RAY = "sensors.ranges_mm[24]"
WIDTHS = "controller.avoid.widths"
EPS, DT = "online.eps", "robot.dt_s"
POP, MUT = "ga.population_size", "ga.mutation_std"
# (b): an (eps, T) point diverges when its median path, paired per scenario
# with eps = 0 at the same T, is this much longer, or when the success rate
# drops by this much.
DIVERGE_PATH_RATIO = 1.05
DIVERGE_SUCCESS_DROP = 0.10


def _sizes(quick: bool) -> dict:
    if quick:
        return {
            "a": dict(ranges=(50.0, 150.0, 300.0), widths=2, scenarios=4, steps=80),
            "b": dict(eps=(0.0, 0.1, 10.0), dts=(0.05, 0.2), scenarios=3, steps=80),
            "c": dict(
                pops=(8,),
                mutation_std=(4.0, 16.0),
                scenarios=2,
                steps=40,
                evaluations=32,
            ),
        }
    return {
        "a": dict(
            ranges=(50.0, 100.0, 150.0, 200.0, 250.0, 300.0),
            widths=5,
            scenarios=64,
            steps=400,
        ),
        "b": dict(
            eps=(0.0, *np.geomspace(1e-3, 10.0, 13).round(6)),
            dts=(0.02, 0.035, 0.05, 0.1, 0.2),
            scenarios=24,
            steps=600,
        ),
        "c": dict(
            pops=(4, 8, 16, 32, 64),
            mutation_std=(4.0, 16.0),
            scenarios=12,
            steps=300,
            evaluations=320,
        ),
    }


def _series(agg: dict, key: str, stat: str) -> dict[float, float]:
    """``{group value: statistic}`` of an aggregate, for the JSON summary."""
    return {float(k): float(v) for k, v in zip(agg[key], agg[stat], strict=True)}


def _save(fig, out: str, name: str) -> str:
    path = os.path.join(out, f"sweeps_{name}.png")
    plotting.save_figure(fig, path)
    return os.path.basename(path)


def _run(
    name: str, spec: sweep.SweepSpec, options: dict | None, out: str
) -> tuple[sweep.SweepResult, float]:
    """Run one sweep and write its CSV and provenance; (result, wall seconds)."""
    t0 = time.perf_counter()
    result = sweep.run_sweep(
        spec,
        progress=True,
        log=lambda line: print(f"  [{name}] {line}", flush=True),
        compiler_options=options,
    )
    sweep.write_outputs(
        spec, result.table, result.info, os.path.join(out, "sweeps", name)
    )
    return result, time.perf_counter() - t0


def make_scenarios(sizes: dict) -> dict[str, Scenario]:
    """Disjoint random scenario sets of the three sweeps, from one key.

    3-6 squares near the straight path, valid for the Khepera's body (and so
    for the particle robot). One call: the sampler compiles once.
    """
    counts = {k: sizes[k]["scenarios"] for k in ("a", "b", "c")}
    batch = random_scenarios(
        jax.random.key(10),
        sum(counts.values()),
        num_obstacles=(3, 6),
        lateral_std_mm=40.0,
        robot_radius_mm=KHEPERA_RADIUS_MM,
    )
    out, start = {}, 0
    for k, n in counts.items():
        out[k] = jax.tree_util.tree_map(lambda x, a=start, b=start + n: x[a:b], batch)
        start += n
    return out


def sensing_spec(size: dict, scenarios: Scenario) -> tuple[sweep.SweepSpec, None]:
    """(a) success and path excess vs front range and membership widths."""
    cfg = kdiff.preset("khepera", "long", max_steps=size["steps"])
    return sweep.SweepSpec(
        cfg,
        scenarios,
        (
            sweep.Axis(LONG_FRONT_RAY, values=size["ranges"], name="front_range_mm"),
            sweep.Axis(
                WIDTHS, low=0.25, high=4.0, num=size["widths"], log=True, mode="scale"
            ),
        ),
        shortest_path=True,
    ), None


def sensing_report(out: str, size: dict, res: sweep.SweepResult) -> tuple[str, dict]:
    """(a) figure and paragraph."""
    t = res.table
    ok = t["success"].astype(bool)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0))
    sweep_plots.heatmap(
        axes[0],
        t,
        WIDTHS,
        "front_range_mm",
        "success",
        vmin=0,
        vmax=1,
        colorbar_label="success rate",
    )
    axes[0].set_xlabel("avoidance width scale")
    sweep_plots.heatmap(
        axes[1],
        t,
        WIDTHS,
        "front_range_mm",
        "excess_shortest",
        stat="median",
        where=ok,
        cmap="magma",
        colorbar_label="median path excess (successful runs)",
    )
    axes[1].set_xlabel("avoidance width scale")
    sweep_plots.line_band(
        axes[2], t, "front_range_mm", "excess_shortest", hue=WIDTHS, where=ok
    )
    axes[2].set_ylabel("path / shortest path - 1 (mean, 95% CI)")
    axes[2].legend(fontsize=7)
    fig.suptitle(
        f"khepera preset, {size['scenarios']} random scenarios with 3-6 obstacles",
        fontsize=10,
    )
    fig.tight_layout()
    figure = _save(fig, out, "sensing")

    by_range = sweep.aggregate(t, ["front_range_mm"], "success")
    by_width = sweep.aggregate(t, [WIDTHS], "success")
    exc_range = sweep.aggregate(t, ["front_range_mm"], "excess_shortest", where=ok)
    at_base = np.isclose(t[WIDTHS], 1.0)
    exc_base = sweep.aggregate(
        t, ["front_range_mm"], "excess_shortest", where=ok & at_base
    )
    best = int(np.argmax(by_width["mean"]))
    worst = int(np.argmin(by_width["mean"]))
    width_spread = np.ptp(by_width["mean"])
    range_spread = np.ptp(by_range["mean"])

    def pct(x):
        return f"{100 * x:.0f}%"

    lo, hi = by_range["front_range_mm"][[0, -1]]
    text = (
        f"**(a) Sensing.** The Khepera preset (70 mm body, eight IR beams) with "
        f"the added front sensor, over {size['scenarios']} random scenarios of 3-6 "
        f"obstacles near the straight path ({len(t['point'])} rollouts of "
        f"{size['steps']} steps). Averaged over the widths, the success rate "
        f"(reached, no collision) is {pct(by_range['mean'][0])} with a "
        f"{lo:.0f} mm front range and {pct(by_range['mean'][-1])} with {hi:.0f} mm; "
        f"across the width scales it goes from {pct(by_width['mean'][worst])} "
        f"at a width scale of {by_width[WIDTHS][worst]:.3g} to "
        f"{pct(by_width['mean'][best])} at {by_width[WIDTHS][best]:.3g} (the "
        f"avoidance sets are Gaussians over [0, R]; the range rescales their "
        f"centres and widths with it), so the "
        + ("widths" if width_spread > range_spread else "front range")
        + " move the success rate more on this grid. The median path excess over "
        f"the shortest "
        f"collision-free path of successful runs goes from "
        f"{pct(exc_range['median'][0])} at {lo:.0f} mm to "
        f"{pct(exc_range['median'][-1])} at {hi:.0f} mm "
        f"({pct(exc_base['median'][0])} to {pct(exc_base['median'][-1])} at the "
        f"default widths). The shortest path is a lower bound (the body's "
        f"radius as clearance around each square); the excess is over successful "
        f"runs only, so where few succeed it describes the easier scenarios."
    )
    summary = {
        "success_by_range": _series(by_range, "front_range_mm", "mean"),
        "success_by_width": _series(by_width, WIDTHS, "mean"),
        "median_excess_by_range": _series(exc_range, "front_range_mm", "median"),
    }
    return (
        f"{text}\n\n![sensing sweep]({figure})\n\nData: `sweeps/sensing/sweep.csv`.",
        summary | {"info": res.info},
    )


def _paired_path_ratio(t: dict) -> np.ndarray:
    """Path length / that of eps = 0 for the same scenario and T (NaN if none)."""
    ref = {
        (dt, s): length
        for dt, s, e, length in zip(
            t[DT], t["scenario"], t[EPS], t["path_length_mm"], strict=True
        )
        if e == 0.0
    }
    return np.array(
        [
            length / ref.get((dt, s), np.nan)
            for dt, s, length in zip(
                t[DT], t["scenario"], t["path_length_mm"], strict=True
            )
        ]
    )


def divergence(t: dict) -> dict[float, float | None]:
    """Per sample period T, the smallest eps > 0 at which the rule diverges.

    Diverging: the median paired path ratio exceeds DIVERGE_PATH_RATIO or the
    success rate falls DIVERGE_SUCCESS_DROP below that of eps = 0. None: it
    never does on the grid.
    """
    ratio = sweep.aggregate(t | {"ratio": _paired_path_ratio(t)}, [DT, EPS], "ratio")
    success = sweep.aggregate(t, [DT, EPS], "success")
    out = {}
    for dt in np.unique(t[DT]):
        sel = ratio[DT] == dt
        eps, med, rate = ratio[EPS][sel], ratio["median"][sel], success["mean"][sel]
        base = rate[eps == 0.0][0]
        bad = (eps > 0) & (
            (med > DIVERGE_PATH_RATIO) | (rate < base - DIVERGE_SUCCESS_DROP)
        )
        out[float(dt)] = float(eps[bad][0]) if bad.any() else None
    return out


def online_spec(size: dict, scenarios: Scenario) -> tuple[sweep.SweepSpec, None]:
    """(b) online gradient rule: path length vs eps and T, divergence."""
    cfg = kdiff.preset("paper", max_steps=size["steps"])
    return sweep.SweepSpec(
        cfg,
        scenarios,
        (sweep.Axis(EPS, values=size["eps"]), sweep.Axis(DT, values=size["dts"])),
        evaluator="online",
    ), None


def online_report(out: str, size: dict, res: sweep.SweepResult) -> tuple[str, dict]:
    """(b) figure and paragraph."""
    t = res.table
    t["path_ratio"] = _paired_path_ratio(t)
    diverge = divergence(t)
    positive = t[EPS] > 0
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0))
    sweep_plots.line_band(
        axes[0],
        t,
        EPS,
        "path_length_mm",
        hue=DT,
        band="quantile",
        where=positive,
        logx=True,
    )
    axes[0].set_ylabel("path length (mm): median, 2.5-97.5%")
    axes[0].legend(fontsize=7)
    sweep_plots.heatmap(
        axes[1],
        t,
        EPS,
        DT,
        "path_ratio",
        stat="median",
        cmap="magma",
        vmin=0.9,
        vmax=2.0,
        annotate=False,
        colorbar_label="median path / path at eps = 0",
    )
    axes[1].tick_params(axis="x", labelrotation=60, labelsize=7)
    sweep_plots.line_band(
        axes[2], t, EPS, "success", hue=DT, band=None, where=positive, logx=True
    )
    axes[2].set_ylabel("success rate")
    axes[2].legend(fontsize=7)
    fig.suptitle(
        f"online rule eq. (9)-(10), paper preset, {size['scenarios']} scenarios, "
        f"{size['steps']} steps",
        fontsize=10,
    )
    fig.tight_layout()
    figure = _save(fig, out, "online")

    base = sweep.aggregate(t, [DT], "path_length_mm", where=t[EPS] == 0)
    parts = []
    for dt, eps in diverge.items():
        parts.append(
            (f"from eps = {eps:.3g}" if eps is not None else "not on the grid")
            + f" at T = {dt:g} s"
        )
    change = sweep.aggregate(t, [EPS], "online_max_change_mm_s", where=positive)
    change = {k: v[change["n"] > 0] for k, v in change.items()}
    top = t[EPS] == t[EPS].max()
    top_ratio = sweep.aggregate(t, [DT], "path_ratio", where=top)
    top_success = sweep.aggregate(t, [DT], "success", where=top)
    top_collided = sweep.aggregate(t, [DT], "collided", where=top)
    text = (
        f"**(b) Online gradient rule.** The paper preset with the conclusions "
        f"adapted at every step by eq. (9)-(10), over {size['scenarios']} random "
        f"scenarios of 3-6 obstacles and {len(np.unique(t[EPS]))} values of eps "
        f"(0 included) x {len(np.unique(t[DT]))} sample periods T, "
        f"{size['steps']} steps (median path at eps = 0: "
        + ", ".join(
            f"{v:.0f} mm at T = {dt:g} s"
            for dt, v in zip(base[DT], base["median"], strict=True)
        )
        + "). The median over runs of the largest change of a conclusion grows "
        f"from {change['median'][0]:.2g} mm/s at eps = {change[EPS][0]:.3g} to "
        f"{change['median'][-1]:.3g} mm/s at eps = {change[EPS][-1]:.3g}. The "
        f"rule diverges (median path, paired per scenario, "
        f"{100 * (DIVERGE_PATH_RATIO - 1):.0f}% longer than at eps = 0, or the "
        f"success rate {100 * DIVERGE_SUCCESS_DROP:.0f} points lower) "
        + "; ".join(parts)
        + f". At the largest eps ({t[EPS].max():.3g}) the median path is "
        + ", ".join(
            f"{r:.2f}x (success {100 * v:.0f}%, collisions {100 * c:.0f}%) at "
            f"T = {dt:g} s"
            for dt, r, v, c in zip(
                top_ratio[DT],
                top_ratio["median"],
                top_success["mean"],
                top_collided["mean"],
                strict=True,
            )
        )
        + " that at eps = 0 (a collision ends a run early, so the ratio can "
        "fall below 1). The step of eq. (9) is eps times a gradient that "
        "grows with T (eq. 12), so the threshold is read off per T."
    )
    return (
        f"{text}\n\n![online sweep]({figure})\n\nData: `sweeps/online/sweep.csv`.",
        {"diverges_from_eps": diverge, "info": res.info},
    )


def ga_spec(size: dict, scenarios: Scenario) -> tuple[sweep.SweepSpec, dict | None]:
    """(c) GA quality vs population size at a fixed robot-step budget."""
    cfg = kdiff.preset("paper", max_steps=size["steps"])
    budget = size["evaluations"] * size["steps"]
    spec = sweep.SweepSpec(
        cfg,
        scenarios,
        (
            sweep.Axis(POP, values=size["pops"]),
            sweep.Axis(MUT, values=size["mutation_std"]),
        ),
        evaluator="ga",
        ga=sweep.GASettings(budget_robot_steps=budget),
    )
    # On the CPU, LLVM's level 1 halves the GA's compile time (its random
    # number code, mostly) at the same run time; one compilation per P (a
    # static size), while the mutation std is traced and costs none.
    options = (
        {"xla_backend_optimization_level": 1}
        if jax.default_backend() == "cpu"
        else None
    )
    return spec, options


def ga_report(out: str, size: dict, res: sweep.SweepResult) -> tuple[str, dict]:
    """(c) figure and paragraph."""
    budget = size["evaluations"] * size["steps"]
    t = res.table
    t["relative_cost"] = t["ga_best_cost"] / t["ga_initial_cost"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.0))
    sweep_plots.line_band(axes[0], t, POP, "relative_cost", hue=MUT, logx=True)
    axes[0].set_ylabel("best cost / cost of the seed (mean, 95% CI)")
    axes[0].legend(fontsize=7)
    sweep_plots.line_band(axes[1], t, POP, "ga_generations", band=None, logx=True)
    axes[1].set_ylabel("generations within the budget")
    fig.suptitle(
        f"GA on the 54 avoidance conclusions, {budget} robot-steps per run, "
        f"{size['scenarios']} scenarios",
        fontsize=10,
    )
    fig.tight_layout()
    figure = _save(fig, out, "ga")

    rel = sweep.aggregate(t, [MUT, POP], "relative_cost")
    gens = sweep.aggregate(t, [POP], "ga_generations")
    best = int(np.argmin(rel["mean"]))
    per_std = []
    for std in np.unique(rel[MUT]):
        sel = rel[MUT] == std
        lo, hi = int(np.argmin(rel["mean"][sel])), int(np.argmax(rel["mean"][sel]))
        overlap = rel["ci_low"][sel][hi] <= rel["ci_high"][sel][lo]
        per_std.append(
            f"with a mutation std of {std:g} mm/s it ranges from "
            f"{rel['mean'][sel][lo]:.3f} at P = {rel[POP][sel][lo]:.0f} to "
            f"{rel['mean'][sel][hi]:.3f} at P = {rel[POP][sel][hi]:.0f} ("
            + ("the 95% intervals overlap" if overlap else "the intervals are apart")
            + ")"
        )
    text = (
        f"**(c) GA population size.** One GA run per (population size P, mutation "
        f"std, scenario) on the paper preset's 54 avoidance conclusions, "
        f"minimising the episode cost of its own scenario ({size['scenarios']} "
        f"random scenarios of 3-6 obstacles, {size['steps']} steps), every run "
        f"with a budget of at most {budget} simulated robot-steps "
        f"({size['evaluations']} rollouts: P, then P - 2 children per "
        f"generation, so "
        + ", ".join(
            f"{g:.0f} generations at P = {p:.0f}"
            for p, g in zip(gens[POP], gens["mean"], strict=True)
        )
        + "). The quality is the best cost over the cost of the hand-designed "
        "seed (1: no improvement; mean over scenarios): "
        + "; ".join(per_std)
        + f". The best setting at this budget is P = {rel[POP][best]:.0f} with a "
        f"mutation std of {rel[MUT][best]:g} mm/s ({rel['mean'][best]:.3f})."
    )
    return (
        f"{text}\n\n![GA sweep]({figure})\n\nData: `sweeps/ga/sweep.csv`.",
        {
            "relative_cost": {
                f"P={p:.0f},std={m:g}": float(v)
                for m, p, v in zip(rel[MUT], rel[POP], rel["mean"], strict=True)
            },
            "budget_robot_steps": budget,
            "info": res.info,
        },
    )


def main(argv=None) -> dict:
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy sizes (tests)")
    args = parser.parse_args(argv)
    _common.prepare_out(args.out)
    sizes = _sizes(args.quick)
    t0 = time.perf_counter()
    scenarios = make_scenarios(sizes)
    parts, summary, timings = [], {}, {"scenarios": time.perf_counter() - t0}
    stages = (
        ("sensing", "a", sensing_spec, sensing_report),
        ("online", "b", online_spec, online_report),
        ("ga", "c", ga_spec, ga_report),
    )
    # The three sweeps run concurrently (XLA compiles and runs without the
    # GIL, so the GA's long compilation overlaps the other two); figures and
    # text are made here, in the main thread (matplotlib is not thread-safe).
    with concurrent.futures.ThreadPoolExecutor(len(stages)) as pool:
        futures = [
            pool.submit(_run, name, *make_spec(sizes[key], scenarios[key]), args.out)
            for name, key, make_spec, _ in stages
        ]
        for (name, key, _, report), future in zip(stages, futures, strict=True):
            result, timings[name] = future.result()
            text, summary[name] = report(args.out, sizes[key], result)
            parts.append(text)
            print(f"[sweeps] {name} done in {timings[name]:.1f} s", flush=True)
    prov = provenance.provenance(quick=args.quick, sizes=sizes, timings_s=timings)
    header = (
        "## Hyper-parameter sweeps\n\n"
        "Three sweeps with `kdiff.sweep` (vmapped, jitted batches sharded over "
        f"every device; here {prov['device_count']} {prov['device']} device(s)), "
        "each a tidy CSV with one row per configuration x scenario and its "
        "provenance beside it (`sweeps/<name>/sweep.json`). Wall times (the "
        "three sweeps run concurrently): "
        + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
        + ("; **QUICK toy-size run**" if args.quick else "")
        + "."
    )
    footer = (
        f"Provenance: git {prov['git']['revision']}, jax {prov['jax']}, "
        f"{prov['device']}."
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "sweeps.md"),
        "\n\n".join([header, *parts, footer]) + "\n",
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "sweeps_provenance.json"), prov | {"summary": summary}
    )
    return summary


if __name__ == "__main__":
    _common.command_line(main, "sweeps")
