"""Rollout throughput benchmark -> results/bench_rollout.json (GPU: _gpu.json).

Robot-steps per second of :func:`kdiff.sim.metrics_batch` (float32, 27-rule
avoidance + 9-rule goal controller): the paper preset (one obstacle) at
several batch sizes, on the fast batch-minor kernel (:mod:`kdiff.sim.kernel`)
and, at the gradient batch, on the reference ``jit(vmap(sim.rollout))``; the
khepera preset (8 IR beams of 3 rays, 3 squares); the same with the
kernel's opt-in polynomial sin/cos/atan2 (``approx_math``, :mod:`kdiff.sim.fastmath`:
rows marked so, never the default); ``value_and_grad`` through the rollout
relative to the forward pass (paper preset, and khepera's 3 squares; the
median over interleaved rounds of each round's best-over-best, with the
rounds' range, :func:`kdiff.studies.bench.alternating`); the
machine limit (measured float32
exp throughput / transcendentals per robot-step); and the GA's overhead, the
share of one generation (:mod:`kdiff.optim.ga.core` on :mod:`kdiff.optim.genetic`'s
fitness)
spent outside its rollouts. Each number is ``--repeats`` timings after a
warm-up, reported as best/median/worst with the load average and a ``busy``
flag. Usage: ``python -m experiments.bench_rollout [--quick]``.

XLA runs each fused loop of a CPU program on one thread, but a single-device
rollout is not held to one core: XLA:CPU runs some independent work of a step
on its other threads. ``one_core_rows`` therefore measures the paper and
khepera rows at the gradient batch in a subprocess pinned to one core
(``os.sched_setaffinity``), and ``sharded_rows`` the same rollout with the
batch split over one fake CPU device per core
(``--xla_force_host_platform_device_count``, in a subprocess since the flag
must be set before JAX starts), the way :mod:`kdiff.sweep` runs.
``page_rows`` measures ``value_and_grad`` / forward (paper preset) in two
more processes, without and with glibc's huge pages for malloc
(``GLIBC_TUNABLES``, which the Makefile exports), and the page faults of one
call: XLA:CPU maps the scan's residuals afresh on every call. On a GPU
backend the same script runs larger batches (up to 1,048,576), skips the CPU
sharding and writes ``bench_rollout_gpu.json``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

import jax

import kdiff
from experiments import _common
from kdiff.io import provenance
from kdiff.model.controllers import Conclusions
from kdiff.optim.driver import jitted_step
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import (
    conclusion_fitness,
    default_ga_params,
    genetic,
    population_fitness,
)
from kdiff.optim.objective import ObjectiveWeights
from kdiff.sim import kernel as batched
from kdiff.studies import bench
from kdiff.world.sampler import random_scenarios

CPU_BATCHES = "1,256,4096,16384,65536"
GPU_BATCHES = "256,4096,65536,262144,1048576"
KHEPERA_OBSTACLES = 3
# The Makefile's GLIBC_TUNABLES (see there): malloc's large blocks on huge pages.
HUGE_PAGES = "glibc.malloc.hugetlb=1"


def _scenarios(preset: str, batch: int):
    if preset == "khepera":
        return random_scenarios(
            jax.random.key(batch),
            batch,
            num_obstacles=(KHEPERA_OBSTACLES, KHEPERA_OBSTACLES),
            robot_radius_mm=kdiff.config.KHEPERA_RADIUS_MM,
        )
    return random_scenarios(jax.random.key(batch), batch, num_obstacles=(1, 1))


def _row(preset, batch, max_steps, repeats, fast=None, approx_math=False) -> dict:
    cfg = kdiff.preset(preset, max_steps=max_steps)
    sc = _scenarios(preset, batch)
    fn = bench.batched_metrics(cfg, fast, approx_math)
    timing = bench.time_repeats(fn, sc, repeats=repeats)
    row = {"preset": preset, "batch": batch, "approx_math": approx_math}
    row["kernel"] = "fast" if fast is not False and batched.supports(cfg) else "ref"
    row.update(timing.summary(batch * max_steps))
    row["robot_steps_per_s"] = row["rate_best"]
    row["seconds"] = timing.min
    print(
        f"{preset:8s} batch {batch:7d} {row['kernel']:4s}"
        f"{' approx' if approx_math else ''}: "
        f"{row['rate_best']:10.4g} robot-steps/s (median {row['rate_median']:.4g}, "
        f"worst {row['rate_worst']:.4g}){' BUSY' if timing.busy else ''}",
        flush=True,
    )
    return row


def _sharded_rate(batch: int, max_steps: int, repeats: int, approx_math=False) -> dict:
    """Robot-steps/s with the batch sharded over all local devices."""
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    cfg = kdiff.preset("paper", max_steps=max_steps)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    scenarios = jax.device_put(_scenarios("paper", batch), sharding)
    fn = bench.batched_metrics(cfg, approx_math=approx_math)
    timing = bench.time_repeats(fn, scenarios, repeats=repeats)
    return {**timing.summary(batch * max_steps), "approx_math": approx_math}


def _subprocess_json(code: str, env: dict):
    """Run ``code`` in a fresh Python (``env`` read at its start); its last
    stdout line, parsed as JSON."""
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _one_core_rows(batch: int, max_steps: int, repeats: int) -> list[dict]:
    """The paper and khepera rows at ``batch`` in a process held to one core,
    exact and with ``approx_math``.

    A single-device process is not a single-core one: XLA:CPU runs some of a
    step's independent work on its other threads (measured here: 37 s of CPU
    time in 22 s of wall time, and 1.29e7 -> 7.9e6 robot-steps/s when pinned
    with ``taskset -c 0``). The one-core target (1e7 robot-steps/s, paper
    preset) is judged on these rows. ``os.sched_setaffinity`` holds the
    subprocess to the first core this one may use, before JAX starts its
    threads; [] where the platform has no affinity call.
    """
    if not hasattr(os, "sched_setaffinity"):
        return []
    core = min(os.sched_getaffinity(0))
    code = (
        f"import os; os.sched_setaffinity(0, {{{core}}}); import json; "
        "from experiments.bench_rollout import _row; "
        f"print(json.dumps([_row(p, {batch}, {max_steps}, {repeats}, "
        "approx_math=a) for a in (False, True) for p in ('paper', 'khepera')]))"
    )
    rows = _subprocess_json(code, dict(os.environ))
    for row in rows:
        row.update(cores=1, core=core)
        print(
            f"{row['preset']:8s} batch {batch:7d} on one core (core {core})"
            f"{' approx' if row['approx_math'] else ''}: "
            f"{row['rate_best']:10.4g} robot-steps/s "
            f"(median {row['rate_median']:.4g}){' BUSY' if row['busy'] else ''}",
            flush=True,
        )
    return rows


def _sharded_rows(batch: int, max_steps: int, repeats: int) -> list[dict]:
    devices = os.cpu_count() or 1
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    code = (
        "import json; from experiments.bench_rollout import _sharded_rate; "
        f"print(json.dumps([_sharded_rate({batch}, {max_steps}, {repeats}, a) "
        "for a in (False, True)]))"
    )
    rows = _subprocess_json(code, env)
    for row in rows:
        row.update(batch=batch, devices=devices, robot_steps_per_s=row["rate_best"])
        print(
            f"paper    batch {batch:7d} over {devices} CPU devices"
            f"{' approx' if row['approx_math'] else ''}: "
            f"{row['rate_best']:10.4g} robot-steps/s "
            f"(median {row['rate_median']:.4g}){' BUSY' if row['busy'] else ''}",
            flush=True,
        )
    return rows


def _grad_ratio(
    batch: int, max_steps: int, repeats: int, fast, approx_math=False, preset="paper"
):
    cfg = kdiff.preset(preset, max_steps=max_steps)
    sc = _scenarios(preset, batch)
    conclusions = cfg.controller.avoid.conclusions

    def episode(c, s):
        return bench.episode_loss(c, cfg, s, fast, approx_math)

    loss = jax.jit(episode)
    vg = jax.jit(jax.value_and_grad(episode))
    # Interleaved rounds (bench.alternating): a forward timed a minute before
    # its value_and_grad once made the ratio 3.1 where rounds gave 3.8-4.0.
    timed = bench.alternating(
        {
            "forward": lambda: loss(conclusions, sc),
            "value_and_grad": lambda: vg(conclusions, sc),
        },
        rounds=repeats,
        repeats=2,
    )
    ratio = bench.round_ratio(timed["value_and_grad"], timed["forward"])
    print(
        f"{preset:8s} value_and_grad / forward at batch {batch} "
        f"({'fast' if fast is not False else 'ref'}"
        f"{' approx' if approx_math else ''}): {ratio.median:.2f} "
        f"(rounds {ratio.min:.2f}-{ratio.max:.2f})",
        flush=True,
    )
    out = {
        "ratio": ratio.median,
        "ratio_min": ratio.min,
        "ratio_max": ratio.max,
        "rounds": repeats,
        "forward": bench.pooled(timed["forward"]).summary(batch * max_steps),
        "value_and_grad": bench.pooled(timed["value_and_grad"]).summary(
            batch * max_steps
        ),
    }
    faults = _page_faults(vg, conclusions, sc)  # the call after the repeats
    if faults is not None:
        out["minor_page_faults"], out["system_seconds"] = faults
    return out


def _page_faults(fn, *args) -> tuple[int, float] | None:
    """Minor page faults and system seconds of one call of ``fn(*args)``
    (``resource.getrusage``; None where the platform has no such count)."""
    try:
        import resource
    except ImportError:  # not Unix
        return None
    before = resource.getrusage(resource.RUSAGE_SELF)
    jax.block_until_ready(fn(*args))
    after = resource.getrusage(resource.RUSAGE_SELF)
    return after.ru_minflt - before.ru_minflt, after.ru_stime - before.ru_stime


def _page_rows(batch: int, max_steps: int, repeats: int) -> list[dict]:
    """value_and_grad / forward with and without glibc's huge-page tunable.

    Each setting runs in its own process (glibc reads ``GLIBC_TUNABLES`` at
    start): ``""`` (4 KiB pages) and :data:`HUGE_PAGES`, the Makefile's.
    """
    rows = []
    for tunables in ("", HUGE_PAGES):
        env = dict(os.environ, GLIBC_TUNABLES=tunables)
        code = (
            "import json; from experiments.bench_rollout import _grad_ratio; "
            f"print(json.dumps(_grad_ratio({batch}, {max_steps}, {repeats}, None)))"
        )
        row = _subprocess_json(code, env)
        row.update(glibc_tunables=tunables, batch=batch)
        print(
            f"paper    GLIBC_TUNABLES={tunables!r}: value_and_grad "
            f"{row['value_and_grad']['seconds_min']:.3f} s, forward "
            f"{row['forward']['seconds_min']:.3f} s, ratio {row['ratio']:.2f}, "
            f"{row.get('minor_page_faults')} page faults a call",
            flush=True,
        )
        rows.append(row)
    return rows


def _no_rollout_fitness(population):
    """A stand-in fitness that simulates nothing: one sum per individual."""
    return jax.numpy.sum(population, axis=-1)


def _staged_generation(params, fitness_fn):
    """:func:`kdiff.optim.ga.core.generation` as three jitted programs called in turn
    (children, fitness, replacement), the way :mod:`kdiff.optim.genetic` runs it."""
    n = params.population_size - params.num_elites
    children_of = jax.jit(lambda k, s: ga.offspring(k, s, params, n))
    fitness = jax.jit(lambda c: ga.evaluate(fitness_fn, c))
    replace = jax.jit(lambda s, c, f: ga.replace(s, params, c, f))

    def generation(key, state):
        children = children_of(key, state)
        return replace(state, children, fitness(children))

    return generation


def _ga_overhead(population: int, max_steps: int, repeats: int) -> dict:
    """Share of one GA generation spent outside its fitness rollouts.

    The generation as :func:`kdiff.optim.run` runs the GA
    (:func:`kdiff.optim.genetic.genetic`'s step: three jitted stages), its fitness
    stage alone (:func:`kdiff.optim.genetic.population_fitness`). Two estimates,
    from the same ``repeats`` interleaved rounds (the best of 5 calls each,
    :func:`kdiff.studies.bench.alternating`), each reported as the median round's
    share with the rounds' min and max:

    - ``overhead_share`` (direct, the one the 5 % overhead target is judged on):
      the same generation with a fitness that simulates nothing
      (:func:`_no_rollout_fitness`: selection, crossover, mutation, elites and
      bookkeeping, the same shapes) over the real generation;
    - ``difference_share``: (generation - its fitness call alone) over the
      generation, clamped at 0: a difference of two noisy timings (one
      development run's rounds went from -13% to +14%).

    ``one_program_generation`` is the same generation jitted as one program,
    as the GA ran until 2026-12-24; its fitness rollout lost the second core
    (:mod:`kdiff.optim.genetic`, Speed), so its difference share was 19-26%.
    """
    cfg = kdiff.preset("paper", max_steps=max_steps)
    sc = kdiff.make_scenario((0.0, 0.0), (300.0, 400.0), [(100.0, 100.0)])
    seed = Conclusions.of(cfg.controller)
    fitness_fn, _, _ = conclusion_fitness(cfg, sc, seed)
    params = default_ga_params(population_size=population)
    ga_optimizer = genetic(cfg, sc, params)
    state = ga_optimizer.init(jax.random.key(0), seed)
    step = jitted_step(ga_optimizer)
    bare = _staged_generation(params, _no_rollout_fitness)
    whole = jax.jit(lambda k, s: ga.generation(k, s, params, fitness_fn))
    evaluated = state.ga.population[: population - params.num_elites]
    weights = ObjectiveWeights()
    key = jax.random.key(1)
    rounds = bench.alternating(
        {
            "generation": lambda: step(key, state),
            "fitness": lambda: population_fitness(cfg, sc, weights, seed, evaluated),
            "no_rollout": lambda: bare(key, state.ga),
            "one_program": lambda: whole(key, state.ga),
        },
        repeats,
        repeats=5,
    )
    gens, fits = rounds["generation"], rounds["fitness"]
    direct = bench.round_ratio(rounds["no_rollout"], gens)
    diffs = sorted(
        max(g.min - f.min, 0.0) / g.min for g, f in zip(gens, fits, strict=True)
    )
    difference = bench.RoundRatio(statistics.median(diffs), diffs[0], diffs[-1])
    staged = bench.round_ratio(rounds["one_program"], gens)
    print(
        f"GA overhead outside rollouts (population {population}): "
        f"{direct.median:.1%} (rounds {direct.min:.1%} to {direct.max:.1%}); "
        f"as generation - fitness: {difference.median:.1%} "
        f"(rounds {difference.min:.1%} to {difference.max:.1%}); the staged "
        f"generation {staged.median:.2f}x faster than one program"
    )
    return {
        "population": population,
        "overhead_share": direct.median,
        "overhead_share_min": direct.min,
        "overhead_share_max": direct.max,
        "difference_share": difference.median,
        "difference_share_min": difference.min,
        "difference_share_max": difference.max,
        "speedup_over_one_program": staged.median,
        "speedup_over_one_program_min": staged.min,
        "speedup_over_one_program_max": staged.max,
        "rounds": repeats,
        "generation": bench.pooled(gens).summary(),
        "fitness": bench.pooled(fits).summary(),
        "no_rollout_generation": bench.pooled(rounds["no_rollout"]).summary(),
        "one_program_generation": bench.pooled(rounds["one_program"]).summary(),
    }


def _limit(max_steps: int) -> dict:
    cfg = kdiff.preset("paper", max_steps=max_steps)
    per_step = bench.transcendentals_per_step(cfg, _scenarios("paper", 2))
    exp_per_s = bench.exp_rate()
    return {
        "exp_per_s_per_device": exp_per_s,
        "transcendentals_per_robot_step": per_step,
        "robot_steps_per_s_per_device": exp_per_s / per_step,
        "robot_steps_per_s_all_cores": exp_per_s / per_step * (os.cpu_count() or 1),
    }


def _fusions(max_steps: int) -> dict:
    out = {}
    for preset in ("paper", "khepera"):
        cfg = kdiff.preset(preset, max_steps=max_steps)
        sc = _scenarios(preset, 8)
        for name, fast, approx in (
            ("fast", True, False),
            ("ref", False, False),
            ("fast_approx", True, True),
        ):
            fn = bench.batched_metrics(cfg, fast, approx)
            out[f"{preset}_{name}"] = bench.fusions_per_step(fn, sc)
    return out


def main(argv=None) -> dict:
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--batches", default=None)
    parser.add_argument("--grad-batch", type=int, default=4096)
    parser.add_argument("--khepera-batch", type=int, default=4096)
    parser.add_argument("--ga-population", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="toy sizes (tests)")
    args = parser.parse_args(argv)
    gpu = jax.default_backend() != "cpu"
    if args.batches is None:
        args.batches = GPU_BATCHES if gpu else CPU_BATCHES
    if args.quick:
        args.max_steps, args.batches, args.repeats = 20, "1,8", 1
        args.grad_batch = args.khepera_batch = args.ga_population = 8
    _common.at_least(
        args, 1, "max_steps", "grad_batch", "khepera_batch", "ga_population", "repeats"
    )
    steps, reps = args.max_steps, args.repeats
    batches = _common.int_list("--batches", args.batches)
    _common.prepare_out(args.out)  # an unusable --out fails before the timing
    rows = [_row("paper", b, steps, reps) for b in batches]
    reference_rows = [_row("paper", args.grad_batch, steps, reps, fast=False)]
    khepera_rows = [_row("khepera", args.khepera_batch, steps, reps)]
    approx_rows = [
        _row("paper", args.grad_batch, steps, reps, approx_math=True),
        _row("khepera", args.khepera_batch, steps, reps, approx_math=True),
    ]
    grad = _grad_ratio(args.grad_batch, steps, reps, None)
    grad_approx = _grad_ratio(args.grad_batch, steps, reps, None, approx_math=True)
    grad_khepera = _grad_ratio(args.khepera_batch, steps, reps, None, preset="khepera")
    sharded = [] if gpu else _sharded_rows(args.grad_batch, steps, reps)
    one_core = [] if gpu else _one_core_rows(args.grad_batch, steps, reps)
    pages = (
        [] if gpu or os.name != "posix" else _page_rows(args.grad_batch, steps, reps)
    )
    fast_at_grad = next((r for r in rows if r["batch"] == args.grad_batch), None)
    limit = _limit(steps)
    best = max(r["rate_best"] for r in rows)
    limit["achieved_share_of_device_limit"] = (
        best / limit["robot_steps_per_s_per_device"]
    )
    result = {
        "rows": rows,
        "reference_rows": reference_rows,
        "fast_over_reference": (
            fast_at_grad["rate_best"] / reference_rows[0]["rate_best"]
            if fast_at_grad
            else None
        ),
        "khepera_rows": khepera_rows,
        "khepera_obstacles": KHEPERA_OBSTACLES,
        "approx_math_rows": approx_rows,
        "sharded_rows": sharded,
        "one_core_rows": one_core,
        "page_rows": pages,
        "grad_cost_ratio": grad["ratio"],
        "grad": grad,
        "grad_cost_ratio_approx_math": grad_approx["ratio"],
        "grad_approx_math": grad_approx,
        "grad_batch": args.grad_batch,
        "grad_cost_ratio_khepera": grad_khepera["ratio"],
        "grad_khepera": grad_khepera,
        "forward_seconds": grad["forward"]["seconds_min"],
        "value_and_grad_seconds": grad["value_and_grad"]["seconds_min"],
        "limit": limit,
        "fusions_per_step": _fusions(steps),
        "ga_overhead": _ga_overhead(args.ga_population, min(steps, 260), reps),
        "kheperax_robot_steps_per_s": 7.7e5,  # Kheperax, measured here at 4096
        "max_steps": steps,
        "repeats": reps,
        "dtype": "float32",
        "preset": "paper",
        "obstacles": 1,
        "provenance": provenance.provenance(),
    }
    name = "bench_rollout_gpu.json" if gpu else "bench_rollout.json"
    provenance.write_json_atomic(os.path.join(args.out, name), result)
    return result


if __name__ == "__main__":
    _common.command_line(main, "bench_rollout")
