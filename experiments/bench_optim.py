"""Optimiser throughput benchmark -> results/bench_optim.json.

On one Table 2 scenario (paper preset, target (300, 400), obstacle (100,
100)), with the episode cost of :mod:`kdiff.optim.objective`:

- our GA (:mod:`kdiff.optim.ga.core`): generations per second at population 1024 (one
  generation = one vmapped rollout of the population, plus selection,
  crossover and mutation), as :func:`kdiff.optim.run` runs it (three jitted
  stages, :mod:`kdiff.optim.genetic`), and beside it the same generation jitted as
  one program (``kdiff_ga_one_program``, as it ran until 2026-12-24), timed
  in alternating rounds (``speedup_over_one_program``);
- evosax's SimpleGA on the same fitness and population (if installed);
- the full-horizon gradient (:mod:`kdiff.optim.full_horizon`): optimiser steps per
  second (value_and_grad through the rollout + Adam update + evaluation);
- the batched gradient methods (:func:`kdiff.optim.k_adam.k_adam`:
  K Adam runs on the smoothed first-order estimate, N perturbed rollouts
  each, straight-through gate) with the batch through the fast kernel
  (:func:`kdiff.sim.rollout_batch`) and through ``vmap(rollout)``: robot-steps
  per second beside the GA's (the target: at least half the GA's),
  at K x N = 16 and 64 and at 16 x 64 (about the GA's population of 1024:
  a batch that small leaves the per-step overhead in the ratio);
- the zeroth-order K Adam (the ES estimate from N antithetic rollouts, no
  backward pass) on the fast kernel, and the memetic GA
  (:func:`kdiff.optim.memetic.memetic`: the GA at the same population, its
  two best refined by 5 smoothed-gradient steps of 6 rollouts each), and
  the gradient GA (:func:`kdiff.optim.gradient_ga.gradient_ga`: the GA at
  the same population, 2 line-search slots along the best individual's
  gradient, one single-robot value-and-grad whenever the best changes: the
  row times a step that finds a new best and so takes it, the slower case,
  ``gradient_taken``, with the other case beside it), with the same
  robot-steps per second beside the GA's.

Rates are at the best timed call after a compile/warm-up call; each row
also keeps the seconds at min/median/max and whether other processes loaded
the machine (``busy``, :class:`kdiff.studies.bench.Timing`), and reports
robot-steps per second so the methods compare by the simulation they do.
Each batched row is timed in ``--repeats`` (5) rounds that alternate with
the GA generation (:func:`kdiff.studies.bench.alternating`, 3 calls of each a
round): its ``fraction_of_ga`` is the median over the rounds of its rate
over the GA's in the same round, with the rounds' min and max
(``fraction_of_ga_min``/``_max``) and the GA's best rate in those rounds
beside it. Before (to 2026-12-17) the rows were timed one after another and
compared with a GA timed at the start and at the end, which differed by up
to 1.76x in one run: a row's ratio then depended on when it ran.
Usage: ``python -m experiments.bench_optim [--quick]``.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import optax

import kdiff
from experiments import _common
from kdiff.io import provenance
from kdiff.model.controllers import Conclusions
from kdiff.optim.driver import jitted_step
from kdiff.optim.full_horizon import full_horizon
from kdiff.optim.genetic import conclusion_fitness, default_ga_params, genetic
from kdiff.optim.gradient_ga import gradient_ga
from kdiff.optim.k_adam import k_adam
from kdiff.optim.memetic import memetic
from kdiff.studies import bench

# (K, N) of the batched gradient rows.
# (K starts, N samples): small batches as the Table 2 runs use them, and one
# of K (N + 1) = 1040 rollouts, the GA's population's size, so the ratio to
# the GA compares equal batches.
BATCHED = ((1, 16), (4, 16), (16, 64))


def _ga_generation_call(cfg, sc, seed, params, one_program=False):
    """One GA generation from its first population, as a zero-argument call:
    :func:`kdiff.optim.genetic.genetic`'s step as :func:`kdiff.optim.run` calls it
    (three jitted stages), or with ``one_program`` jitted whole (its stages
    fused into one program, as it ran until 2026-12-24)."""
    method = genetic(cfg, sc, params)
    step = jax.jit(method.step) if one_program else None
    return _step_call(method, seed, step=step)


def _evosax_generation_seconds(fitness_fn, x0, population, std, repeats):
    from evosax.algorithms import SimpleGA

    strategy = SimpleGA(
        population_size=population,
        solution=x0,
        std_schedule=optax.constant_schedule(std),
    )
    es_params = strategy.default_params
    key = jax.random.key(0)
    pop = x0 + std * jax.random.normal(key, (population, x0.shape[0]), x0.dtype)
    state = strategy.init(key, pop, fitness_fn(pop), es_params)

    @jax.jit
    def step(k, state):
        k_ask, k_tell = jax.random.split(k)
        pop, state = strategy.ask(k_ask, state, es_params)
        state, _ = strategy.tell(k_tell, pop, fitness_fn(pop), state, es_params)
        return state

    return bench.time_repeats(step, jax.random.key(1), state, repeats=repeats)


def _step_call(method, seed, step_key=1, step=None):
    """One step of ``method`` from its first state, as a zero-argument call
    (``step``: the callable to time, by default the step as
    :func:`kdiff.optim.run` calls it, :func:`kdiff.optim.driver.jitted_step`)."""
    state = method.init(jax.random.key(0), seed)
    step = jitted_step(method) if step is None else step
    key = jax.random.key(step_key)
    return lambda: step(key, state)[1].cost


def _paired(calls: dict, work: dict, ga_call, ga_work: float, rounds: int) -> dict:
    """Each call's rate and its ratio to the GA's, timed in alternating rounds.

    ``calls`` (zero-argument) and the GA generation ``ga_call`` are timed in
    ``rounds`` rounds (:func:`kdiff.studies.bench.alternating`), so every ratio is
    taken between timings of the same round. Per call: the rate at its best
    call (``work`` robot-steps per call), the pooled timing's summary, and
    ``fraction_of_ga``, the median over rounds of (its rate / the GA's), with
    the rounds' min and max.
    """
    timed = bench.alternating({**calls, "_ga": ga_call}, rounds)
    ga_in_rounds = ga_work / bench.pooled(timed["_ga"]).min
    out = {}
    for name in calls:
        fraction = bench.round_ratio(timed["_ga"], timed[name], work[name] / ga_work)
        timing = bench.pooled(timed[name])
        out[name] = {
            "robot_steps_per_s": work[name] / timing.min,
            **timing.summary(work[name]),
            "fraction_of_ga": fraction.median,
            "fraction_of_ga_min": fraction.min,
            "fraction_of_ga_max": fraction.max,
            "rounds": rounds,
            "ga_robot_steps_per_s_in_rounds": ga_in_rounds,
        }
    return out


def _paired_row(name, method, seed, work, ga_call, ga_work, args) -> dict:
    """One optimiser's row: its step (``work`` robot-steps) against the GA's
    generation in ``args.repeats`` alternating rounds (:func:`_paired`)."""
    calls = {name: _step_call(method, seed)}
    row = _paired(calls, {name: work}, ga_call, ga_work, args.repeats)[name]
    print(f"{name:32s}: {row['fraction_of_ga']:6.2f} x the GA", flush=True)
    return {"steps_per_s": row["robot_steps_per_s"] / work, **row}


def _gradient_step_keys(method, seed, tries=16) -> dict:
    """``{True: key, False: key}``: a step key whose step from the first
    population finds a new best (and so takes the best's gradient), and one
    whose step does not; a case no key of ``1..tries`` shows is left out."""
    state = method.init(jax.random.key(0), seed)
    step = jitted_step(method)
    found = {}
    for k in range(1, tries + 1):
        new, _ = step(jax.random.key(k), state)
        # The old best leads the new population: index 0 means no new best.
        found.setdefault(bool(jnp.argmin(new.ga.fitness) != 0), k)
        if len(found) == 2:
            break
    return found


def _other_batched_rows(cfg, sc, seed, params, args, ga_call, ga_work) -> dict:
    """Zeroth-order K Adam, the memetic GA and the gradient GA, robot-steps/s,
    each timed in rounds alternating with the GA generation (:func:`_paired`)."""
    rows = {}
    n = 16 if args.quick else args.population
    es = k_adam(
        cfg,
        sc,
        num_steps=10,
        num_starts=1,
        estimator="zeroth_order",
        num_samples=n,
        evaluate_center=True,
        fast=True,
    )
    rollouts = {f"k_adam_zeroth_order_k1_n{n}_fast": (es, n + 1)}
    refine = {"num_refined": 2, "refine_steps": 1 if args.quick else 5}
    mem = memetic(
        cfg,
        sc,
        seed,
        ga_params=params,
        num_samples=2 if args.quick else 6,
        gradient_gate="straight_through",
        **refine,
    )
    per_refined = refine["refine_steps"] * (2 if args.quick else 6) + 1
    children = params.population_size - params.num_elites
    rollouts[f"memetic_p{params.population_size}_r2"] = (
        mem,
        children + refine["num_refined"] * per_refined,
    )
    for name, (method, count) in rollouts.items():
        work = count * args.max_steps
        rows[name] = _paired_row(name, method, seed, work, ga_call, ga_work, args)
    # The gradient GA's steps differ: one that finds a new best also takes the
    # best's gradient. The row is the step that does (the slower case); the
    # other case is beside it, timed in the same rounds.
    gga = gradient_ga(cfg, sc, seed, ga_params=params, num_line_search=2)
    name = f"gradient_ga_p{params.population_size}_l2"
    cases = _gradient_step_keys(gga, seed)
    work = children * args.max_steps
    calls = {taken: _step_call(gga, seed, k) for taken, k in cases.items()}
    timed = _paired(calls, dict.fromkeys(calls, work), ga_call, ga_work, args.repeats)
    taken = True in timed
    row = timed[taken]
    rows[name] = {
        "steps_per_s": row["robot_steps_per_s"] / work,
        **row,
        "gradient_taken": taken,
    }
    if True in timed and False in timed:
        rows[name]["robot_steps_per_s_without_gradient"] = timed[False][
            "robot_steps_per_s"
        ]
        rows[name]["fraction_of_ga_without_gradient"] = timed[False]["fraction_of_ga"]
    print(f"{name:32s}: {row['fraction_of_ga']:6.2f} x the GA", flush=True)
    return rows


def main(argv=None) -> dict:
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--population", type=int, default=1024)
    parser.add_argument("--max-steps", type=int, default=260)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="toy sizes (tests)")
    args = parser.parse_args(argv)
    if args.quick:
        args.population, args.max_steps, args.repeats = 16, 20, 1
    _common.at_least(args, 1, "max_steps", "repeats")
    # The GA keeps its elites and breeds at least one child.
    _common.at_least(args, default_ga_params().num_elites + 1, "population")
    _common.prepare_out(args.out)  # an unusable --out fails before the timing
    cfg = kdiff.preset("paper", max_steps=args.max_steps)
    sc = kdiff.make_scenario((0.0, 0.0), (300.0, 400.0), [(100.0, 100.0)])
    seed = Conclusions.of(cfg.controller)
    fitness_fn, x0, _ = conclusion_fitness(cfg, sc, seed)
    params = default_ga_params(population_size=args.population)
    rows = {}
    evaluated = args.population - params.num_elites
    ga_work = evaluated * args.max_steps
    ga_call = _ga_generation_call(cfg, sc, seed, params)
    # The generation as optim.run runs it (three jitted stages) and as one
    # program, in alternating rounds: the staging's speed-up in this run.
    timed = bench.alternating(
        {
            "kdiff_ga": ga_call,
            "kdiff_ga_one_program": _ga_generation_call(
                cfg, sc, seed, params, one_program=True
            ),
        },
        args.repeats,
    )
    for name, timing in timed.items():
        timing = bench.pooled(timing)
        t = timing.min
        rows[name] = {
            "generations_per_s": 1.0 / t,
            "robot_steps_per_s": ga_work / t,
            **timing.summary(ga_work),
        }
        print(f"{name:20s}: {1 / t:8.3f} generations/s", flush=True)
    staged = bench.round_ratio(timed["kdiff_ga_one_program"], timed["kdiff_ga"])
    rows["kdiff_ga"].update(
        speedup_over_one_program=staged.median,
        speedup_over_one_program_min=staged.min,
        speedup_over_one_program_max=staged.max,
    )
    print(
        f"staged GA generation: {staged.median:.2f}x the one-program generation "
        f"(rounds {staged.min:.2f}-{staged.max:.2f})",
        flush=True,
    )
    try:
        timing = _evosax_generation_seconds(
            fitness_fn, x0, args.population, params.mutation_std, args.repeats
        )
        t = timing.min
        rows["evosax_simple_ga"] = {
            "generations_per_s": 1.0 / t,
            "robot_steps_per_s": args.population * args.max_steps / t,
            **timing.summary(args.population * args.max_steps),
        }
        print(f"evosax GA  : {1 / t:8.3f} generations/s", flush=True)
    except ImportError:
        rows["evosax_simple_ga"] = None
        print("evosax GA  : not installed (pip install evosax)", flush=True)
    opt = optax.adam(2.0)
    for gate in ("smooth", None):
        method = full_horizon(cfg, sc, optimizer=opt, gradient_gate=gate)
        timing = bench.time_repeats(_step_call(method, seed), repeats=args.repeats)
        t = timing.min
        rollouts = 2 if gate == "smooth" else 1
        name = f"full_horizon_{gate or 'own_gate'}"
        rows[name] = {
            "steps_per_s": 1.0 / t,
            "robot_steps_per_s": rollouts * args.max_steps / t,
            **timing.summary(rollouts * args.max_steps),
        }
        print(f"{name:24s}: {1 / t:8.2f} optimiser steps/s", flush=True)
    print("Batched rows, each against the GA in alternating rounds:", flush=True)
    for k, n in ((1, 4),) if args.quick else BATCHED:
        for fast in (True, False):
            method = k_adam(
                cfg,
                sc,
                num_steps=10,
                num_starts=k,
                num_samples=n,
                gradient_gate="straight_through",
                evaluate_center=True,
                fast=fast,
            )
            name = f"k_adam_k{k}_n{n}_{'fast' if fast else 'vmap'}"
            work = k * (n + 1) * args.max_steps
            rows[name] = _paired_row(name, method, seed, work, ga_call, ga_work, args)
    rows.update(_other_batched_rows(cfg, sc, seed, params, args, ga_call, ga_work))
    result = {
        "population": args.population,
        "max_steps": args.max_steps,
        "preset": "paper",
        "dtype": str(jnp.zeros(()).dtype),
        "rows": rows,
        "provenance": provenance.provenance(),
    }
    provenance.write_json_atomic(os.path.join(args.out, "bench_optim.json"), result)
    return result


if __name__ == "__main__":
    _common.command_line(main, "bench_optim")
