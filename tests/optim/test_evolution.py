"""The evolution strategies of kdiff.optim.evolution (evosax), and pycma as the
outside check of evosax's CMA-ES."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import crash_after_saves, toy_problem
from jax.flatten_util import ravel_pytree

from kdiff import optim
from kdiff.model.controllers import Conclusions
from kdiff.optim import evolution
from kdiff.optim.genetic import population_fitness
from kdiff.optim.objective import ObjectiveWeights, conclusion_cost

CFG, SC = toy_problem()
X0 = Conclusions.of(CFG.controller)
PER_ROLLOUT = CFG.sim.max_steps


def _run(algorithm, steps=3, key=0, **kwargs):
    kwargs.setdefault("population_size", 6)
    opt = evolution.evolution_strategy(CFG, SC, X0, algorithm, **kwargs)
    return opt, optim.run(opt, jax.random.key(key), X0, steps)


@pytest.mark.parametrize("algorithm", evolution.ALGORITHMS)
def test_every_strategy_improves_on_x0_and_counts_its_rollouts(algorithm):
    _, res = _run(algorithm)
    start = float(conclusion_cost(X0, CFG, SC))
    assert res.best_cost <= start
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    again = float(conclusion_cost(res.best, CFG, SC))
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-5)
    gradients = {"guided_es": 1, "cma_refine": 1}.get(algorithm, 0)
    per_step = (6 + gradients) * PER_ROLLOUT
    np.testing.assert_array_equal(
        res.history["robot_steps"], PER_ROLLOUT + per_step * np.arange(1, 4)
    )
    np.testing.assert_array_equal(
        res.history["gradient_robot_steps"],
        gradients * PER_ROLLOUT * np.arange(1, 4),
    )
    assert not res.history["uncounted_robot_steps"].any()


def test_the_first_evaluation_is_x0_so_a_strategy_never_ends_above_it():
    # A huge step size: every sample is far worse than x0.
    _, res = _run("cma_es", steps=2, sigma_mm_s=5000.0)
    start = float(conclusion_cost(X0, CFG, SC))
    np.testing.assert_allclose(res.best_cost, start, rtol=1e-6)
    np.testing.assert_array_equal(ravel_pytree(res.best)[0], ravel_pytree(X0)[0])


def test_a_resumed_run_is_bit_identical(tmp_path, monkeypatch):
    opt = evolution.cma_es(CFG, SC, X0, population_size=6)
    whole = optim.run(opt, jax.random.key(3), X0, 4)
    path = tmp_path / "cma.ckpt"
    with crash_after_saves(monkeypatch, saves=1):
        optim.run(
            opt, jax.random.key(3), X0, 4, checkpoint_path=path, checkpoint_every=2
        )
    resumed = optim.run(opt, jax.random.key(3), X0, 4, checkpoint_path=path)
    assert resumed.best_cost == whole.best_cost
    for field, column in whole.history.items():
        np.testing.assert_array_equal(resumed.history[field], column, err_msg=field)
    np.testing.assert_array_equal(
        ravel_pytree(resumed.best)[0], ravel_pytree(whole.best)[0]
    )
    other = evolution.cma_es(CFG, SC, X0, population_size=6, sigma_mm_s=4.0)
    with pytest.raises(ValueError, match="settings differs"):
        optim.run(other, jax.random.key(3), X0, 4, checkpoint_path=path)


def test_one_compilation_serves_every_scenario_of_the_same_shapes():
    import kdiff

    s1 = kdiff.make_scenario((0.0, 0.0), (60.0, 90.0), [(30.0, 40.0)])
    s2 = kdiff.make_scenario((0.0, 0.0), (-50.0, 80.0), [(-20.0, 40.0)])
    step = evolution.cma_es(CFG, s1, X0, population_size=6).step
    optim.run(
        evolution.cma_es(CFG, s1, X0, population_size=6), jax.random.key(0), X0, 1
    )
    kernel = step.func
    assert evolution.cma_es(CFG, s2, X0, population_size=6).step.func is kernel
    sizes = population_fitness._cache_size()
    optim.run(
        evolution.cma_es(CFG, s2, X0, population_size=6), jax.random.key(1), X0, 1
    )
    assert population_fitness._cache_size() == sizes


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"algorithm": "cmaes"}, "algorithm must be one of"),
        ({"population_size": 1}, "population_size must be an int >= 2, got 1"),
        ({"population_size": True}, "population_size must be an int"),
        ({"algorithm": "open_es", "population_size": 7}, "must be even for open_es"),
        ({"sigma_mm_s": 0.0}, "sigma_mm_s must be a positive number, got 0.0"),
        ({"sigma_mm_s": float("nan")}, "sigma_mm_s must be a positive number"),
        ({"learning_rate": -1.0}, "learning_rate must be a positive number"),
        ({"alpha": 1.5}, r"alpha must be in \(0, 1\], got 1.5"),
        ({"subspace_dims": 0}, "subspace_dims must be an int >= 1"),
        ({"subspace_dims": 1000}, r"subspace_dims must be in \[1, 72\]"),
        ({"gradient_gate": "soft"}, "gradient_gate must be one of"),
        ({"refine_steps": 0}, "refine_steps must be an int >= 1"),
        ({"shape_alpha": 1.0}, r"shape_alpha must be in \[0, 1\), got 1.0"),
        ({"shape_alpha": -0.1}, r"shape_alpha must be in \[0, 1\), got -0.1"),
        (
            {"algorithm": "sep_cma_es", "shape_alpha": 0.5},
            "shape_alpha shapes a full covariance",
        ),
    ],
)
def test_bad_settings_are_refused_by_name(kwargs, message):
    kwargs = dict(kwargs)
    algorithm = kwargs.pop("algorithm", "cma_es")
    with pytest.raises(ValueError, match=message):
        evolution.evolution_strategy(CFG, SC, X0, algorithm, **kwargs)


def test_a_shaped_covariance_keeps_the_trace_and_puts_alpha_along_the_direction():
    d = 72
    direction = jnp.zeros(d).at[3].set(-2.0).at[5].set(2.0)
    c = np.asarray(evolution.shaped_covariance(direction, 0.5), np.float64)
    u = np.asarray(direction) / np.linalg.norm(direction)
    assert np.trace(c) == pytest.approx(d, rel=1e-6)
    np.testing.assert_allclose(c @ u, (0.5 + 0.5 * d) * u, rtol=1e-5, atol=1e-5)
    across = np.zeros(d)
    across[0] = 1.0
    np.testing.assert_allclose(c @ across, 0.5 * across, atol=1e-6)
    np.testing.assert_array_equal(
        evolution.shaped_covariance(jnp.zeros(d), 0.5), np.eye(d)
    )
    np.testing.assert_array_equal(
        evolution.shaped_covariance(jnp.full(d, jnp.nan), 0.5), np.eye(d)
    )


def test_init_shapes_cma_es_covariance_only_when_given_a_direction():
    opt = evolution.evolution_strategy(
        CFG, SC, X0, "cma_es", population_size=4, shape_alpha=0.25
    )
    flat, _ = ravel_pytree(X0)
    direction = jnp.ones_like(flat)
    key = jax.random.key(0)
    shaped = opt.init(key, X0, direction).es.C
    np.testing.assert_allclose(
        shaped, evolution.shaped_covariance(direction, 0.25), rtol=1e-6
    )
    np.testing.assert_array_equal(opt.init(key, X0).es.C, np.eye(flat.size))


# --- pycma, Hansen's reference implementation, as the outside check ---------


def _pycma_best(fitness, x0, sigma, popsize, generations, seed):
    """pycma's best after ``1 + popsize * generations`` evaluations (x0 first,
    as ours), on a fitness of a (P, D) array."""
    cma = pytest.importorskip("cma")
    es = cma.CMAEvolutionStrategy(
        np.asarray(x0, float),
        sigma,
        {"popsize": popsize, "seed": seed, "verbose": -9, "CMA_diagonal": False},
    )
    best = float(fitness(np.asarray(x0)[None])[0])
    for _ in range(generations):
        xs = es.ask()
        f = np.asarray(fitness(np.stack(xs)), float)
        es.tell(xs, f.tolist())
        best = min(best, float(f.min()))
    return best


def _ranksums_p(a, b) -> float:
    stats = pytest.importorskip("scipy.stats")
    return float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)


def test_evosax_cma_es_agrees_with_pycma_on_a_quadratic_in_distribution():
    # An ill-conditioned quadratic in 12 dimensions, 1 + 16 x 60 evaluations:
    # both must adapt the covariance to get far, and their final values must
    # come from one distribution (Mann-Whitney) and agree in median.
    dims, popsize, generations, seeds = 12, 16, 60, 12
    scales = 10.0 ** np.linspace(0, 2, dims)

    def sphere(xs):
        return np.sum((scales * np.asarray(xs)) ** 2, axis=-1)

    x0 = np.full(dims, 1.0)
    ours = []
    settings = evolution.ESSettings("cma_es", popsize, dims, 0.5)
    strategy = evolution.evosax_strategy(settings)
    params = evolution.evosax_params(settings)

    @jax.jit
    def generation(state, key):
        k1, k2 = jax.random.split(key)
        pop, state = strategy.ask(k1, state, params)
        f = jnp.sum((jnp.asarray(scales) * pop) ** 2, axis=-1)
        state, _ = strategy.tell(k2, pop, f, state, params)
        return state, jnp.min(f)

    for seed in range(seeds):
        state = strategy.init(
            jax.random.key(seed), jnp.asarray(x0, jnp.float32), params
        )
        best = float(sphere(x0[None])[0])
        for g in range(generations):
            state, f = generation(state, jax.random.fold_in(jax.random.key(seed), g))
            best = min(best, float(f))
        ours.append(best)
    theirs = [
        _pycma_best(sphere, x0, 0.5, popsize, generations, seed + 1)
        for seed in range(seeds)
    ]
    start = float(sphere(x0[None])[0])
    assert np.median(ours) < 1e-2 * start and np.median(theirs) < 1e-2 * start
    assert _ranksums_p(np.log(ours), np.log(theirs)) > 0.01
    assert abs(np.log10(np.median(ours) / np.median(theirs))) < 1.0


@pytest.mark.slow
def test_our_cma_es_agrees_with_pycma_on_kdiff_s_own_cost():
    # The same fitness (kdiff's batched rollout of the episode cost), x0,
    # step size, population and budget; 8 seeds each.
    flat, unravel = ravel_pytree(X0)
    weights = ObjectiveWeights()

    def fitness(xs):
        return np.asarray(
            population_fitness(CFG, SC, weights, X0, jnp.asarray(xs, jnp.float32))
        )

    popsize, generations, sigma, seeds = 8, 6, 8.0, 8
    opt = evolution.cma_es(CFG, SC, X0, population_size=popsize, sigma_mm_s=sigma)
    ours = [
        optim.run(opt, jax.random.key(s), X0, generations).best_cost
        for s in range(seeds)
    ]
    theirs = [
        _pycma_best(fitness, flat, sigma, popsize, generations, s + 1)
        for s in range(seeds)
    ]
    start = float(fitness(np.asarray(flat)[None])[0])
    assert max(ours) <= start and max(theirs) <= start
    assert _ranksums_p(ours, theirs) > 0.01
    gain_ours, gain_theirs = start - np.median(ours), start - np.median(theirs)
    assert 0.5 < gain_ours / gain_theirs < 2.0
