"""``make reproduce``: regenerate everything under results/ and its README.

Runs every experiment in order (each a thin script with ``main(argv)``), with
``--quick`` passed through for a toy-size run, then assembles
results/README.md from the markdown fragment each experiment wrote, with a
provenance header and the wall time and git revision of each stage. An
experiment that fails stops the run with a non-zero exit (nothing is
silently skipped). ``--only stage,...`` re-runs some stages; the others keep
the timings and revisions of the run that wrote them
(``reproduce_provenance.json``'s ``stage_revisions``).

The stages share one persistent compilation cache (:func:`compilation_cache`:
JAX's, in a fresh temporary directory removed when the run ends, so no run
sees another's): a program a later stage compiles again (the GA on Table 2's
rows in the baselines stage, a rollout kernel after the caches are cleared
between stages) is read back instead of compiled. Timed results exclude
compilation either way; only the stages' total times change.
Usage: ``python -m experiments.reproduce [--quick] [--only ...] [--out results]``.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import shutil
import tempfile
import time

import jax
import numpy as np

from experiments import _common
from kdiff.io import provenance

# (module, fragment written under --out, one-line description)
STAGES = (
    ("experiments.example", "example.md", "example trajectory"),
    ("experiments.bench_rollout", None, "rollout throughput benchmark"),
    (
        "experiments.gradient_check",
        "gradient_check.md",
        "autodiff vs the paper's gradients",
    ),
    ("experiments.table1", "table1.md", "Table 1 (long-range sensor)"),
    ("experiments.figures", "figures.md", "Fig. 7-11, 13 analogues, smoothness"),
    ("experiments.animation", "animation.md", "the virtual environment"),
    ("experiments.table2", "table2.md", "Table 2 (optimisation)"),
    ("experiments.estimator_probe", "estimator_probe.md", "gradient quality"),
    (
        "experiments.baselines",
        "baselines.md",
        "against the strongest baselines (CMA-ES, three budgets)",
    ),
    (
        "experiments.gradient_horizon",
        "gradient_horizon.md",
        "long-horizon gradients, stabilised",
    ),
    (
        "experiments.budget_floor",
        "budget_floor.md",
        "how close the paper rows get (the GA, 100x budget)",
    ),
    (
        "experiments.endgame",
        "endgame.md",
        "the endgame: local methods from Table 2's endpoints",
    ),
    ("experiments.bench_optim", None, "optimiser throughput benchmark"),
    (
        "experiments.dimension",
        "dimension.md",
        "gradient against derivative-free as the controller grows",
    ),
    ("experiments.sim_vs_robot", "sim_vs_robot.md", "simulation vs (emulated) robot"),
    ("experiments.montecarlo", "montecarlo.md", "success rates (Monte-Carlo)"),
    (
        "experiments.distribution",
        "distribution.md",
        "conclusions fitted to a task distribution",
    ),
    ("experiments.sweeps", "sweeps.md", "hyperparameter sweeps"),
    ("experiments.bench_sweep", None, "sweep scaling benchmark"),
    (
        "experiments.reliability",
        "reliability.md",
        "reliability (fuzz and fault suites)",
    ),
    ("experiments.notebooks", None, "notebooks executed and stored with outputs"),
)

INTRO = """# kdiff results

Everything in this folder is written by `make reproduce` from the code in this
repository (`python -m experiments.reproduce`); nothing is typed in by hand.
Each section below comes from one script in `experiments/`; its data files sit
beside this README with a `*_provenance.json` next to them. Our numbers are
never tuned towards the paper's: where they differ, the section says why.
"""


def _load_json(path):
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        return json.load(fh)


def _rate(r) -> str:
    """Best rate, with the median and worst of the repeats when recorded."""
    best = f"{r['robot_steps_per_s']:.3g}"
    if "rate_median" in r:
        best += f" (median {r['rate_median']:.3g}, worst {r['rate_worst']:.3g})"
    return best + (" busy" if r.get("busy") else "")


def _rollout_rows(roll) -> list[str]:
    """The rollout benchmark's rows, the limit, the ratios and the GA overhead."""
    lines = [f"| paper | {r['batch']} | exact | 1 | {_rate(r)} |" for r in roll["rows"]]
    for r in roll.get("khepera_rows", []) + roll.get("approx_math_rows", []):
        kind = "approx_math" if r.get("approx_math") else "exact"
        lines.append(f"| {r['preset']} | {r['batch']} | {kind} | 1 | {_rate(r)} |")
    for r in roll.get("one_core_rows", []):
        kind = "approx_math" if r.get("approx_math") else "exact"
        lines.append(
            f"| {r['preset']} | {r['batch']} | {kind} | 1, its process pinned to "
            f"one core | {_rate(r)} |"
        )
    for r in roll.get("sharded_rows", []):
        kind = "approx_math" if r.get("approx_math") else "exact"
        lines.append(
            f"| paper | {r['batch']} | {kind} | {r['devices']} (one per core) "
            f"| {_rate(r)} |"
        )
    lines.append("")
    limit = roll.get("limit")
    if limit:
        lines.append(
            f"Limit: {limit['exp_per_s_per_device']:.3g} exp/s per device over "
            f"{limit['transcendentals_per_robot_step']} transcendentals a "
            f"robot-step = {limit['robot_steps_per_s_per_device']:.3g} "
            f"robot-steps/s per device; achieved "
            f"{limit['achieved_share_of_device_limit']:.1%} of it."
        )

    def spread(key):  # the interleaved rounds' range, where recorded
        g = roll.get(key, {})
        if "ratio_min" not in g:
            return ""
        return f" (rounds {g['ratio_min']:.2f}-{g['ratio_max']:.2f})"

    ratio = f"value_and_grad / forward at batch {roll['grad_batch']}, median "
    ratio += "of interleaved rounds: "
    ratio += f"**{roll['grad_cost_ratio']:.2f}**{spread('grad')}"
    if "grad_cost_ratio_approx_math" in roll:
        ratio += f"; {roll['grad_cost_ratio_approx_math']:.2f} with approx_math"
        ratio += spread("grad_approx_math")
    if "grad_cost_ratio_khepera" in roll:
        ratio += f"; khepera preset {roll['grad_cost_ratio_khepera']:.2f}"
        ratio += spread("grad_khepera")
    lines.append(ratio + " (target <= 3).")
    for r in roll.get("page_rows", []):
        lines.append(
            f"With GLIBC_TUNABLES={r['glibc_tunables']!r} (its own process): "
            f"value_and_grad / forward {r['ratio']:.2f}, "
            f"{r['minor_page_faults']} page faults a value_and_grad call."
        )
    if "fusions_per_step" in roll:
        fused = ", ".join(f"{k} {v}" for k, v in roll["fusions_per_step"].items())
        lines.append(f"Fusions per step: {fused}.")
    if "ga_overhead" in roll:
        g = roll["ga_overhead"]
        lines.append(
            f"GA overhead outside its rollouts (population {g['population']}): "
            f"{g['overhead_share']:.1%} of a generation"
            + (
                f" (median of {g['rounds']} rounds, {g['overhead_share_min']:.1%} "
                f"to {g['overhead_share_max']:.1%})"
                if "rounds" in g
                else ""
            )
            + (
                " measured as the same generation with a fitness that simulates"
                " nothing over the real one; as generation minus its fitness"
                f" call, {g['difference_share']:.1%} (rounds"
                f" {g['difference_share_min']:.1%} to"
                f" {g['difference_share_max']:.1%})"
                if "difference_share" in g
                else ""
            )
            + " (target <= 5%)."
            + (
                " The generation runs as three jitted stages (kdiff.optim.genetic):"
                f" {g['speedup_over_one_program']:.2f}x faster than as one"
                f" program (rounds {g['speedup_over_one_program_min']:.2f}-"
                f"{g['speedup_over_one_program_max']:.2f})."
                if "speedup_over_one_program" in g
                else ""
            )
        )
    lines += [
        "Targets at batch 4096: 1e7 robot-steps/s on one device, "
        "2e7 over both cores, 4e6 for the khepera preset; Kheperax ran "
        f"{roll.get('kheperax_robot_steps_per_s', 7.7e5):.2g} here.",
        "",
    ]
    return lines


def bench_section(out: str) -> str:
    """Markdown of the benchmark JSON files found under ``out``."""
    lines = ["## Benchmarks", ""]
    lines.append(
        "Wall-clock numbers from this run's machine (they vary with load; no "
        "test asserts on them). The targets are quoted beside them."
    )
    lines.append("")
    roll = _load_json(os.path.join(out, "bench_rollout.json"))
    if roll:
        lines += [
            f"Rollouts (`bench_rollout.json`, paper preset, one obstacle, "
            f"{roll['max_steps']} steps, {roll['dtype']}, "
            f"{roll['provenance']['device']}):",
            "",
            "| preset | batch | kernel | devices | robot-steps/s, best of the "
            "repeats |",
            "|---|---|---|---|---|",
        ]
        lines += _rollout_rows(roll)
    opt = _load_json(os.path.join(out, "bench_optim.json"))
    if opt:
        lines += [
            f"Optimisers (`bench_optim.json`, population {opt['population']}, "
            f"{opt['max_steps']} steps per rollout):",
            "",
            "| method | per second | robot-steps/s, best of the repeats (median) |",
            "|---|---|---|",
        ]
        for name, row in opt["rows"].items():
            if row is None:
                lines.append(f"| {name} | not installed | |")
                continue
            unit = "generations" if "generations_per_s" in row else "optimiser steps"
            rate = row.get("generations_per_s", row.get("steps_per_s"))
            median = row.get("rate_median")
            spread = "" if median is None else f" ({median:.3g})"
            busy = " BUSY" if row.get("busy") else ""
            lines.append(
                f"| {name} | {rate:.3g} {unit} | "
                f"{row['robot_steps_per_s']:.3g}{spread}{busy} |"
            )
        lines.append("")
        ratios = ", ".join(
            f"{name} {row['fraction_of_ga']:.2f}x "
            f"({row['fraction_of_ga_min']:.2f}-{row['fraction_of_ga_max']:.2f})"
            for name, row in opt["rows"].items()
            if row is not None and "fraction_of_ga_min" in row
        )
        if ratios:
            lines += [
                "Each batched row is timed in rounds alternating with the GA "
                "generation. Robot-steps/s over the GA's in the same round, "
                "median (min-max) over the rounds (target: at "
                f"least 0.5x): {ratios}.",
                "",
            ]
    sweep = _load_json(os.path.join(out, "bench_sweep.json"))
    if sweep:
        lines += ["Sweeps (`bench_sweep.json`):", "", "```"]
        lines.append(json.dumps(sweep.get("rows", sweep), indent=1)[:3000])
        lines += ["```", ""]
    return "\n".join(lines) if len(lines) > 4 else ""


def bench_rate(roll: dict, preset: str, batch: float) -> float | None:
    """The rollout benchmark's robot-steps/s at ``batch`` robots a call:
    interpolated in log batch between its paper-preset rows (the end rows
    beyond them); another preset's scaled by its rate over the paper's at
    the batch it was measured at. None without rows."""
    rows = sorted((r["batch"], r["robot_steps_per_s"]) for r in roll.get("rows", []))
    if not rows or batch <= 0:
        return None
    sizes = np.log([b for b, _ in rows])
    rates = np.log([r for _, r in rows])
    rate = float(np.exp(np.interp(np.log(batch), sizes, rates)))
    if preset != "paper":
        own = [r for r in roll.get("khepera_rows", []) if r["preset"] == preset]
        if not own:
            return None
        at = float(np.exp(np.interp(np.log(own[0]["batch"]), sizes, rates)))
        rate *= own[0]["robot_steps_per_s"] / at
    return rate


def _merged(work: list[dict]) -> list[dict]:
    """Records of one preset, part and method summed (a stage that runs
    each row on its own records one per row); robots a step: the mean
    weighted by robot-steps."""
    merged: dict = {}
    for w in work:
        key = (w["preset"], w["part"], w["method"])
        if key not in merged:
            merged[key] = dict(w)
            continue
        m = merged[key]
        weight = m["robot_steps"] + w["robot_steps"]
        m["robots_per_step"] = (
            m["robots_per_step"] * m["robot_steps"]
            + w["robots_per_step"] * w["robot_steps"]
        ) / max(weight, 1e-9)
        for field in (
            "runs",
            "robot_steps",
            "gradient_robot_steps",
            "seconds",
            "num_steps",
        ):
            m[field] += w[field]
        m["compile_s"] += w["compile_s"]
    return list(merged.values())


def _grad_ratio(roll: dict, preset: str) -> float | None:
    """The benchmark's value_and_grad / forward time at batch 4096 for
    ``preset`` (paper or khepera), or None."""
    key = "grad_cost_ratio" if preset == "paper" else f"grad_cost_ratio_{preset}"
    value = roll.get(key)
    return float(value) if isinstance(value, int | float) else None


def why_below_half(w: dict, bench: float | None, ratio: float | None) -> str:
    """Why a batch ran below half the benchmark's rate ("" when it did not).

    Its time is split into what the benchmark predicts for its rollouts,
    each value-and-gradient rollout charged ``ratio`` forward ones (the
    benchmark's ratio at batch 4096, a floor for smaller gradient batches),
    and the rest, beyond the benchmark's rollouts (the optimiser's update,
    the host loop, a step's small rollout calls, and a small gradient
    batch's dearer backward pass: the share of robot-steps under
    value_and_grad is given). When the charged rollouts reach half the time
    the gradients are the reason, else the rest.
    """
    if bench is None or w["seconds"] <= 0 or w["robot_steps"] <= 0:
        return ""
    if w["robot_steps"] / w["seconds"] >= 0.5 * bench:
        return ""
    graded = w["gradient_robot_steps"]
    charged = (w["robot_steps"] + graded * ((ratio or 1.0) - 1.0)) / bench
    if graded > 0 and ratio is not None and charged >= 0.5 * w["seconds"]:
        return (
            f"gradients: {graded / w['robot_steps']:.0%} of its robot-steps "
            f"under value_and_grad at {ratio:.1f} forward each "
            f"({charged / w['seconds']:.0%} of its time)"
        )
    per_step = (w["seconds"] - charged) / max(w.get("num_steps", 1), 1) * 1e3
    under = (
        f"; {graded / w['robot_steps']:.0%} of its robot-steps under value_and_grad"
        if graded > 0
        else ""
    )
    return (
        f"beyond the benchmark's rollouts: {1 - charged / w['seconds']:.0%} of "
        f"its time, {per_step:.1f} ms a step{under}"
    )


def time_section(out: str) -> str:
    """ "Where the time goes": per optimisation stage, the batches its
    provenance records (``work``) against the rollout benchmark."""
    roll = _load_json(os.path.join(out, "bench_rollout.json")) or {}
    lines = []
    for module, _, label in STAGES:
        stem = module.split(".")[-1]
        record = _load_json(os.path.join(out, f"{stem}_provenance.json"))
        work = record.get("work") if isinstance(record, dict) else None
        if not work:
            continue
        lines += [
            f"### {label} (`{stem}_provenance.json`)",
            "",
            "| preset | part | method | runs | robots a step | robot-steps "
            "(under gradient) | seconds | robot-steps/s | benchmark at that "
            "batch | share | compile s | below half: why |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        total_steps = total_s = total_c = 0.0
        for w in _merged(work):
            rate = w["robot_steps"] / w["seconds"] if w["seconds"] > 0 else np.nan
            bench = bench_rate(roll, w["preset"], w["robots_per_step"])
            share = "" if bench is None else f"{rate / bench:.1%}"
            lines.append(
                f"| {w['preset']} | {w['part']} | {w['method']} | {w['runs']} "
                f"| {w['robots_per_step']:.0f} | {w['robot_steps']:.3g} "
                f"({w['gradient_robot_steps']:.2g}) | {w['seconds']:.1f} "
                f"| {rate:.3g} | {'' if bench is None else f'{bench:.3g}'} "
                f"| {share} | {w['compile_s']:.1f} "
                f"| {why_below_half(w, bench, _grad_ratio(roll, w['preset']))} |"
            )
            total_steps += w["robot_steps"]
            total_s += w["seconds"]
            total_c += w["compile_s"]
        stage = (record.get("timings_s") or {}).get("total")
        lines += [
            "",
            f"In all {total_steps:.3g} robot-steps in {total_s:.0f} s of timed "
            f"batches ({total_steps / max(total_s, 1e-9):.3g} robot-steps/s) "
            f"and {total_c:.0f} s of compilation"
            + (
                f", of the stage's {stage:.0f} s (the rest: unbatched work, "
                "re-simulation, reports)"
                if isinstance(stage, int | float)
                else ""
            )
            + ".",
            "",
        ]
    if not lines:
        return ""
    head = [
        "## Where the time goes",
        "",
        "Each optimisation stage's batches as its provenance records them: "
        "the runs batched together (rows x seeds, or tasks), the mean robots "
        "simulated a step over all of them (the rollout batch size, a step "
        "of several rollout calls runs smaller ones), the robot-steps "
        "simulated (counted and uncounted; in brackets those under "
        "value_and_grad, which cost several forward ones), the timed "
        "seconds (compilation excluded: the two-step warm-up batch less two "
        "steps' share), the achieved rate, and the rollout benchmark's rate "
        "at that batch size (`bench_rollout.json`, forward rollouts, "
        "interpolated in log batch; another preset scaled by its 4096-robot "
        "row). Below half that rate, the last column says why: the batch's "
        "time is split into what the benchmark predicts for its rollouts, "
        "each value-and-gradient rollout charged the benchmark's "
        "value_and_grad / forward ratio at batch 4096 (a floor: the "
        "stages' gradient batches are smaller), and the rest, beyond the "
        "benchmark's rollouts (the optimiser's update, the host loop between "
        "steps, a step's small rollout calls, and the dearer backward pass of "
        "a small gradient batch: the share of robot-steps under "
        "value_and_grad says how much of it that can be); the gradients are "
        "named when their charged rollouts take half the time or more. "
        "Wall-clock numbers from a loaded machine vary.",
        "",
    ]
    return "\n".join(head + lines)


def _written_total(out: str, module: str) -> float | None:
    """The total seconds a stage's own provenance records (``timings_s``'s
    ``total``), if it wrote one."""
    stem = module.split(".")[-1]
    record = _load_json(os.path.join(out, f"{stem}_provenance.json"))
    total = (record or {}).get("timings_s", {}) if isinstance(record, dict) else {}
    value = total.get("total") if isinstance(total, dict) else None
    return float(value) if isinstance(value, int | float) else None


def _written_revision(out: str, module: str) -> str | None:
    """The git revision a stage's own provenance records, if it wrote one:
    ``<stem>_provenance.json`` or the ``provenance`` of ``<stem>.json``."""
    stem = module.split(".")[-1]
    record = _load_json(os.path.join(out, f"{stem}_provenance.json"))
    if not isinstance(record, dict):
        data = _load_json(os.path.join(out, f"{stem}.json"))
        record = data.get("provenance") if isinstance(data, dict) else None
    git = record.get("git") if isinstance(record, dict) else None
    return git.get("revision") if isinstance(git, dict) else None


_CACHE_VARIABLE = "JAX_COMPILATION_CACHE_DIR"


@contextlib.contextmanager
def compilation_cache():
    """JAX's persistent compilation cache in a fresh temporary directory for
    the stages run inside (every compilation stored, however quick), removed
    afterwards. A ``JAX_COMPILATION_CACHE_DIR`` already set (a test run's, a
    user's) is used as it is and kept. The variable and the thresholds are
    set in the environment too, so the benchmarks' child processes share it.
    """
    if os.environ.get(_CACHE_VARIABLE):
        yield os.environ[_CACHE_VARIABLE]
        return
    path = tempfile.mkdtemp(prefix="kdiff-reproduce-jax-cache-")
    settings = {
        _CACHE_VARIABLE: path,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
    }
    saved = {name: os.environ.get(name) for name in settings}
    os.environ.update(settings)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    try:
        yield path
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        shutil.rmtree(path, ignore_errors=True)


def main(argv=None) -> int:
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size")
    parser.add_argument("--only", default=None, help="comma-separated stage modules")
    parser.add_argument(
        "--assemble",
        action="store_true",
        help="run no stage: rebuild README.md from the fragments already written",
    )
    args = parser.parse_args(argv)
    if args.assemble and args.only:
        raise _common.UsageError("--assemble runs no stage: drop --only")
    stages = () if args.assemble else STAGES
    if args.only:  # checked before anything is written
        wanted = set(args.only.split(","))
        known = {s[0] for s in STAGES} | {s[0].split(".")[-1] for s in STAGES}
        unknown = sorted(wanted - known)
        if unknown:
            raise _common.UsageError(f"--only: unknown stage(s) {', '.join(unknown)}")
        stages = [s for s in STAGES if s[0] in wanted or s[0].split(".")[-1] in wanted]
    _common.prepare_out(args.out)
    extra = ["--quick"] if args.quick else []
    timings = []
    with compilation_cache() if stages else contextlib.nullcontext():
        for i, (module, _, label) in enumerate(stages, 1):
            print(f"==> [{i}/{len(stages)}] {label} ({module})", flush=True)
            t0 = time.perf_counter()
            importlib.import_module(module).main(["--out", args.out, *extra])
            # Every live XLA:CPU executable holds memory mappings; one process
            # running every stage ran past vm.max_map_count (LLVM: "Cannot
            # allocate memory") without this. What a later stage compiles
            # again is read back from the persistent cache.
            jax.clear_caches()
            timings.append((label, time.perf_counter() - t0))
            print(f"    done in {timings[-1][1]:.1f} s", flush=True)
    prov = provenance.provenance(quick=args.quick)
    previous = _load_json(os.path.join(args.out, "reproduce_provenance.json"))
    rerun = ""
    revision = prov["git"]["revision"]
    revisions = {label: revision for label, _ in timings}
    if args.assemble:
        # Each stage as the run that wrote it left it: the revision and total
        # time its own provenance records, else the last reproduce run's.
        kept = dict((previous or {}).get("timings_s", {}))
        old = (previous or {}).get("stage_revisions") or {}
        timings, revisions = [], {}
        for module, _, label in STAGES:
            own = _written_total(args.out, module)
            revisions[label] = _written_revision(args.out, module) or old.get(label)
            t = own if own is not None else kept.get(label)
            if own is None and revisions[label] != old.get(label):
                t = None  # re-run alone since; its time was not recorded: "?"
            if t is not None or label in kept:
                timings.append((label, t))
        rerun = (
            " README reassembled by `--assemble` from the stages' fragments; "
            "each stage keeps the revision and time of the run that wrote it."
        )
    elif args.only and previous and previous.get("quick") == args.quick:
        # A partial run keeps the other stages' timings and revisions from
        # the last run (a record without revisions: each stage's own file).
        kept = dict(previous.get("timings_s", {}))
        kept.update(dict(timings))
        timings = [(label, kept[label]) for _, _, label in STAGES if label in kept]
        old = previous.get("stage_revisions") or {}
        for module, _, label in STAGES:
            if label in kept and label not in old:
                # Unknown (None, shown "?") when the stage keeps no record:
                # the last run may itself have been partial.
                old[label] = _written_revision(args.out, module)
        revisions = {**old, **revisions}
        rerun = (
            f" Stages re-run by `--only {args.only}` at this revision; the others "
            "keep the revision of the run that wrote them (the table)."
        )
    parts = [INTRO]
    parts.append(
        f"Run: git `{prov['git']['revision']}` (uncommitted changes: "
        f"{prov['git']['dirty']}), jax {prov['jax']} / jaxlib {prov['jaxlib']}, "
        f"backend {prov['backend']} ({prov['device']}, {prov['device_count']} "
        f"device(s)), {prov['cpu_count']} CPUs, {prov['utc']}"
        + (" — **QUICK toy-size run**" if args.quick else "")
        + "."
        + rerun
        + "\n"
    )
    parts.append("| stage | wall time (s) | git revision |\n|---|---|---|")
    parts.append(
        "\n".join(
            f"| {label} | {'?' if t is None else f'{t:.1f}'} | "
            f"`{(revisions.get(label) or '?')[:7]}` |"
            for label, t in timings
        )
        + "\n"
    )
    for _, fragment, _ in STAGES:
        path = os.path.join(args.out, fragment) if fragment else None
        if path and os.path.exists(path):
            with open(path) as fh:
                parts.append(fh.read().strip() + "\n")
    parts.append(time_section(args.out))
    parts.append(bench_section(args.out))
    provenance.write_text_atomic(os.path.join(args.out, "README.md"), "\n".join(parts))
    provenance.write_json_atomic(
        os.path.join(args.out, "reproduce_provenance.json"),
        {**prov, "timings_s": dict(timings), "stage_revisions": revisions},
    )
    print(f"wrote {args.out}/README.md", flush=True)
    return 0


if __name__ == "__main__":
    _common.command_line(main, "reproduce")
