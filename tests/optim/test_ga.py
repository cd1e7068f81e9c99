"""Tests of the real-coded genetic algorithm (kdiff.optim.ga.core)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdiff.optim.ga import core as ga

NUM_PARAMS = 8
CENTRE = np.linspace(-1.0, 1.0, NUM_PARAMS, dtype=np.float32)
BAD_START = np.full(NUM_PARAMS, -5.0, np.float32)
PARAMS = ga.GAParams(
    mutation_std=0.3, lower=-10.0, upper=10.0, population_size=16, num_elites=2
)


def _sphere(x):
    return jnp.sum((x - CENTRE) ** 2)


def sphere_reference(population):
    return np.sum((np.asarray(population) - CENTRE) ** 2, axis=-1)


# Module-level functions: jit caches on the function object, so each compiles once.
sphere = jax.vmap(_sphere)


def _rastrigin(x):
    # Shifted so that x0 = 4.5 sits exactly on the local minimum at 4 (f = 64).
    z = x - 0.5
    return 10 * z.shape[-1] + jnp.sum(z**2 - 10 * jnp.cos(2 * jnp.pi * z))


rastrigin = jax.vmap(_rastrigin)


def _nan_right_of_half(x):
    # Rewards large x[0] but is undefined (NaN) beyond 0.5: the GA must stay left.
    return jnp.where(x[0] > 0.5, jnp.nan, -x[0] + 0.0 * jnp.sum(x))


nan_right_of_half = jax.vmap(_nan_right_of_half)


GENERATIONS = 8  # one scan length for the sphere tests: compiled once


@pytest.fixture
def keys():
    init_key, run_key = jax.random.split(jax.random.key(0))
    return init_key, run_key


@pytest.fixture
def state(keys):
    return ga.init(keys[0], BAD_START, PARAMS, sphere)


def assert_trees_equal(a, b):
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# --- operators ---------------------------------------------------------------

DIM = 5
floats = st.floats(-100.0, 100.0, width=32)
vectors = st.lists(floats, min_size=DIM, max_size=DIM)
unit_vectors = st.lists(st.floats(0.0, 1.0, width=32), min_size=DIM, max_size=DIM)
widths = st.lists(st.floats(0.0, 50.0, width=32), min_size=DIM, max_size=DIM)


def _flush_subnormals(x):
    # XLA on CPU flushes subnormal floats to zero, so such bounds are not exact.
    return np.where(np.abs(x) < np.finfo(np.float32).tiny, 0, x).astype(np.float32)


def _bounds_and_point(lower, width, u):
    lower = _flush_subnormals(np.asarray(lower, np.float32))
    upper = _flush_subnormals(lower + np.asarray(width, np.float32))
    x = np.clip(lower + np.asarray(u, np.float32) * (upper - lower), lower, upper)
    return lower, upper, x


mutate = jax.jit(ga.gaussian_mutation)
crossover = jax.jit(ga.blend_crossover)
tournament_select = jax.jit(ga.tournament_select, static_argnums=(2, 3))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    lower=vectors,
    width=widths,
    u=unit_vectors,
    std=st.lists(st.floats(0.0, 200.0, width=32), min_size=DIM, max_size=DIM),
    rate=st.floats(0.0, 1.0),
)
def test_gaussian_mutation_keeps_genes_within_bounds(seed, lower, width, u, std, rate):
    lower, upper, x = _bounds_and_point(lower, width, u)
    y = np.asarray(mutate(jax.random.key(seed), x, np.float32(std), rate, lower, upper))
    assert y.dtype == np.float32
    assert np.all(y >= lower) and np.all(y <= upper)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    lower=vectors,
    width=widths,
    u_a=unit_vectors,
    u_b=unit_vectors,
    alpha=st.floats(0.0, 2.0),
    rate=st.floats(0.0, 1.0),
)
def test_blend_crossover_child_stays_within_bounds(
    seed, lower, width, u_a, u_b, alpha, rate
):
    lower, upper, a = _bounds_and_point(lower, width, u_a)
    _, _, b = _bounds_and_point(lower, width, u_b)
    child = np.asarray(crossover(jax.random.key(seed), a, b, alpha, rate, lower, upper))
    assert np.all(child >= lower) and np.all(child <= upper)


def test_blend_crossover_children_fill_the_parents_interval_widened_by_alpha():
    a, b = np.zeros((400, DIM), np.float32), np.ones((400, DIM), np.float32)
    inf = np.float32(np.inf)
    children = np.asarray(crossover(jax.random.key(1), a, b, 0.5, 1.0, -inf, inf))
    assert children.shape == (400, DIM)
    assert children.min() >= -0.5 and children.max() <= 1.5
    assert children.min() < -0.45 and children.max() > 1.45
    assert abs(children.mean() - 0.5) < 0.02


def test_blend_crossover_with_zero_rate_copies_the_first_parent():
    a, b = np.arange(DIM, dtype=np.float32), -np.arange(DIM, dtype=np.float32)
    child = crossover(jax.random.key(0), a, b, 0.5, 0.0, -100.0, 100.0)
    np.testing.assert_array_equal(child, a)
    same = crossover(jax.random.key(0), a, a, 0.5, 1.0, -100.0, 100.0)
    np.testing.assert_array_equal(same, a)


def test_gaussian_mutation_changes_about_rate_of_the_genes():
    x = np.zeros((400, DIM), np.float32)
    std = np.ones(DIM, np.float32)
    y = mutate(jax.random.key(0), x, std, 0.2, -np.inf, np.inf)
    y = np.asarray(y)
    assert abs(np.mean(y != 0) - 0.2) < 0.02
    assert abs(np.std(y[y != 0]) - 1.0) < 0.1
    unchanged = mutate(jax.random.key(0), x, std, 0.0, -np.inf, np.inf)
    np.testing.assert_array_equal(unchanged, x)


def test_gaussian_mutation_at_rate_one_adds_the_noise_stream_to_every_gene():
    # The mask is not drawn at rate 1; the noise must be the same draw as when
    # it is (the second key of the split), so GA results do not change.
    x = jnp.linspace(-1.0, 1.0, 3 * DIM, dtype=jnp.float32).reshape(3, DIM)
    key = jax.random.key(5)
    _, key_noise = jax.random.split(key)
    want = x + jax.random.normal(key_noise, x.shape, x.dtype) * 0.5
    got = ga.gaussian_mutation(key, x, 0.5, 1.0)
    np.testing.assert_array_equal(got, want)
    traced = jax.jit(ga.gaussian_mutation)(key, x, 0.5, 1.0)
    np.testing.assert_array_equal(traced, want)


def test_tournament_selection_prefers_better_individuals():
    size, tournament, num = 10, 3, 20_000
    fitness = np.random.default_rng(3).permutation(size).astype(np.float32)
    winners = tournament_select(jax.random.key(4), fitness, num, tournament)
    assert winners.shape == (num,) and winners.dtype == np.int32
    ranks = fitness[np.asarray(winners)].astype(int)
    # The minimum rank of 3 uniform draws with replacement: P(rank >= r) = ((P-r)/P)^3.
    survival = ((size - np.arange(size + 1)) / size) ** tournament
    expected = survival[:-1] - survival[1:]
    observed = np.bincount(ranks, minlength=size) / num
    np.testing.assert_allclose(observed, expected, atol=0.015)
    assert np.all(np.diff(observed) < 0)


def test_tournament_of_size_one_is_uniform_selection():
    fitness = np.arange(10, dtype=np.float32)
    winners = tournament_select(jax.random.key(0), fitness, 20_000, 1)
    observed = np.bincount(np.asarray(winners), minlength=10) / 20_000
    np.testing.assert_allclose(observed, 0.1, atol=0.015)


def test_tournament_never_picks_nan_when_a_finite_contestant_is_present():
    nan = np.nan
    fitness = np.array([nan, 3.0, nan, 1.0, nan, nan, 2.0, nan], np.float32)
    winners = tournament_select(jax.random.key(0), fitness, 1000, 64)
    assert set(np.asarray(winners).tolist()) == {3}


def test_select_elites_returns_the_best_first_and_treats_nan_as_worst():
    fitness = np.array([5.0, np.nan, -1.0, 3.0, -np.inf], np.float32)
    np.testing.assert_array_equal(ga.select_elites(fitness, 3), [4, 2, 3])
    assert ga.select_elites(fitness, 0).shape == (0,)


# --- init and generation -------------------------------------------------------


def test_init_puts_x0_in_row_zero_and_evaluates_the_population(state):
    np.testing.assert_array_equal(state.population[0], BAD_START)
    assert state.population.shape == (16, NUM_PARAMS)
    np.testing.assert_allclose(
        state.fitness, sphere_reference(state.population), rtol=1e-6
    )
    assert float(state.best_fitness) == float(state.fitness.min())
    assert int(state.generation) == 0 and int(state.evaluations) == 16


def test_init_clips_the_population_to_per_gene_bounds():
    lower = -np.arange(1, NUM_PARAMS + 1, dtype=np.float32)
    params = dataclasses.replace(PARAMS, lower=lower, upper=0.0)
    state = ga.init(jax.random.key(0), np.zeros(NUM_PARAMS), params, sphere, 100.0)
    population = np.asarray(state.population)
    assert np.all(population >= lower) and np.all(population <= 0.0)
    assert np.any(population == lower) and np.any(population == 0.0)


def test_a_second_anchor_seeds_the_second_half_with_the_same_noise():
    key = jax.random.key(3)
    anchor = np.full(NUM_PARAMS, 2.0, np.float32)
    one = np.asarray(ga.initial_population(key, BAD_START, PARAMS))
    two = np.asarray(
        ga.initial_population(key, BAD_START, PARAMS, second_anchor=anchor)
    )
    half = PARAMS.population_size // 2
    np.testing.assert_array_equal(two[:half], one[:half])
    np.testing.assert_array_equal(two[half], anchor)
    np.testing.assert_allclose(
        two[half + 1 :] - anchor, one[half + 1 :] - BAD_START, rtol=0, atol=1e-5
    )


def test_a_second_anchor_of_another_shape_is_rejected():
    with pytest.raises(ValueError, match=r"second_anchor must have shape \(8,\)"):
        ga.initial_population(
            jax.random.key(0), BAD_START, PARAMS, second_anchor=np.zeros(3)
        )


def test_elites_are_carried_unchanged_and_best_fitness_never_increases(keys, state):
    best = [float(state.best_fitness)]
    for _ in range(15):
        new, _ = ga.run(keys[1], state, PARAMS, sphere, 1)
        elites = np.argsort(np.asarray(state.fitness))[: PARAMS.num_elites]
        np.testing.assert_array_equal(
            np.asarray(new.population)[:2], np.asarray(state.population)[elites]
        )
        np.testing.assert_array_equal(
            np.asarray(new.fitness)[:2], np.asarray(state.fitness)[elites]
        )
        assert np.min(new.fitness) <= np.min(state.fitness)
        state = new
        best.append(float(state.best_fitness))
    assert np.all(np.diff(best) <= 0) and best[-1] < best[0]
    np.testing.assert_allclose(
        state.fitness, sphere_reference(state.population), rtol=1e-6
    )


def test_ga_solves_the_shifted_sphere_in_8d_from_a_bad_start(keys, state):
    final, history = ga.run(keys[1], state, PARAMS, sphere, 200)
    assert float(state.best_fitness) > 150.0
    assert float(final.best_fitness) < 1e-2
    np.testing.assert_allclose(final.best_params, CENTRE, atol=0.1)
    assert float(history.median_fitness[-1]) < 0.1


def test_ga_escapes_the_local_minima_of_rastrigin_in_4d():
    params = ga.GAParams(mutation_std=0.5, mutation_rate=0.25, lower=-5.12, upper=5.12)
    init_key, run_key = jax.random.split(jax.random.key(0))
    state = ga.init(init_key, np.full(4, 4.5, np.float32), params, rastrigin)
    final, _ = ga.run(run_key, state, params, rastrigin, 150)
    # Start on the local minimum f = 64; every other local minimum has f >= 1.
    assert float(state.best_fitness) == pytest.approx(64.0)
    assert float(final.best_fitness) < 1.0


def test_nan_fitness_is_never_selected_as_best(keys):
    params = dataclasses.replace(PARAMS, mutation_std=0.5)
    state = ga.init(keys[0], np.zeros(NUM_PARAMS), params, nan_right_of_half)
    final, history = ga.run(keys[1], state, params, nan_right_of_half, 8)
    fitness = np.asarray(final.fitness)
    assert not np.any(np.isnan(fitness))
    assert np.any(np.isinf(fitness))  # NaN children are stored as inf
    assert float(final.best_params[0]) <= 0.5
    assert -0.5 <= float(final.best_fitness) < -0.3
    assert np.all(np.isfinite(history.best_fitness))


def test_all_nan_fitness_gives_an_infinite_best_and_no_crash(keys):
    # The bounds keep every individual where the fitness is NaN.
    params = dataclasses.replace(PARAMS, mutation_std=0.5, lower=0.6)
    x0 = np.ones(NUM_PARAMS, np.float32)
    state = ga.init(keys[0], x0, params, nan_right_of_half)
    final, history = ga.run(keys[1], state, params, nan_right_of_half, 8)
    assert float(final.best_fitness) == np.inf
    assert np.all(np.asarray(final.fitness) == np.inf)
    assert np.all(np.asarray(history.median_fitness) == np.inf)
    np.testing.assert_array_equal(final.best_params, x0)


def test_fitness_fn_returning_the_wrong_shape_is_rejected(keys):
    with pytest.raises(ValueError, match="fitness_fn must map"):
        ga.init(keys[0], np.zeros(3), PARAMS, lambda p: jnp.sum(p))


def test_evaluation_counter_counts_every_individual_evaluated(keys, state):
    evaluated = []

    def counting_sphere(population):
        jax.debug.callback(lambda n: evaluated.append(int(n)), population.shape[0])
        return sphere(population)

    assert int(state.evaluations) == PARAMS.population_size == 16
    final, history = ga.run(keys[1], state, PARAMS, counting_sphere, 5)
    jax.effects_barrier()
    assert evaluated == [16 - 2] * 5  # elites are not re-evaluated
    assert int(final.evaluations) == 16 + sum(evaluated)
    np.testing.assert_array_equal(history.evaluations, 16 + 14 * np.arange(1, 6))


# --- drivers -----------------------------------------------------------------
# The checkpointed Python loop is kdiff.optim.run (tests/optim, test_evolve).


def test_run_in_two_chunks_equals_one_run(keys, state):
    whole = ga.run(keys[1], state, PARAMS, sphere, 2 * GENERATIONS)
    first, history_1 = ga.run(keys[1], state, PARAMS, sphere, GENERATIONS)
    second, history_2 = ga.run(keys[1], first, PARAMS, sphere, GENERATIONS)
    joined = jax.tree.map(lambda a, b: np.concatenate([a, b]), history_1, history_2)
    assert_trees_equal(whole, (second, joined))


def test_run_vmapped_over_seeds_and_hyperparameters_matches_separate_runs(state):
    seeds = np.arange(3)
    stds = np.array([0.3, 0.3, 0.0], np.float32)  # traced hyper-parameters

    def one_run(seed, std):
        params = dataclasses.replace(PARAMS, mutation_std=std)
        return ga.run(jax.random.key(seed), state, params, sphere, GENERATIONS)

    batched = jax.jit(jax.vmap(one_run))(seeds, stds)
    batched_state, batched_history = jax.tree.map(np.asarray, batched)
    assert batched_state.population.shape == (3, 16, NUM_PARAMS)
    assert batched_history.best_fitness.shape == (3, GENERATIONS)
    for i in range(3):
        final, history = one_run(int(seeds[i]), float(stds[i]))
        np.testing.assert_allclose(
            batched_state.best_params[i], final.best_params, rtol=1e-5
        )
        np.testing.assert_allclose(
            batched_history.median_fitness[i], history.median_fitness, rtol=1e-5
        )
    assert len(set(batched_state.best_fitness.tolist())) == 3


# --- validation ----------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("population_size", 1),
        ("population_size", 8.0),
        ("population_size", True),
        ("num_elites", np.bool_(True)),
        ("tournament_size", True),
        ("num_elites", 64),
        ("num_elites", -1),
        ("tournament_size", 0),
        ("mutation_std", -0.1),
        ("mutation_std", np.array([0.1, -1.0])),
        ("mutation_std", float("nan")),
        ("mutation_std", float("inf")),
        ("mutation_rate", 1.5),
        ("crossover_rate", -0.1),
        ("crossover_rate", float("nan")),
        ("blend_alpha", -1.0),
        ("lower", float("nan")),
    ],
)
def test_invalid_params_raise_an_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"GAParams.{field}"):
        ga.GAParams(**{field: value})


def test_lower_above_upper_is_rejected_with_both_values():
    with pytest.raises(ValueError, match="GAParams.lower must be <= upper"):
        ga.GAParams(lower=[0.0, 2.0], upper=1.0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("mutation_std", np.array([0.1, 0.2, 0.3])),
        ("upper", np.ones((2, NUM_PARAMS))),
        ("mutation_rate", np.full(NUM_PARAMS, 0.1)),
    ],
)
def test_params_of_the_wrong_shape_are_rejected_by_init(field, value):
    params = ga.GAParams(**{field: value})  # batched params may be built
    with pytest.raises(ValueError, match=f"GAParams.{field} must be"):
        ga.init(jax.random.key(0), np.zeros(NUM_PARAMS), params, sphere)


def test_generation_rejects_a_state_of_another_population_size(state):
    params = dataclasses.replace(PARAMS, population_size=8)
    with pytest.raises(ValueError, match="population_size"):
        ga.generation(jax.random.key(0), state, params, sphere)
