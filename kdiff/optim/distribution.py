"""Fitting the rule conclusions to a distribution of tasks, not to one task.

Table 2 of the paper optimises the conclusions on ONE scenario; on tasks they
were not fitted to, such conclusions can fail (results/montecarlo.md). Here
the objective is instead the expected episode cost over the task distribution
of the Monte-Carlo study (:func:`random_tasks`),

    J(theta) = E_{s ~ tasks}[cost(theta, s)]      (cost: kdiff.optim.objective),

estimated at every iteration by the mean over a fresh batch of ``B``
scenarios, drawn from the step key, by index, out of a pool of tasks from
:func:`random_tasks` (the sampler rejects candidates on the host, so it
cannot run inside a jitted step; a pool of many thousand i.i.d. tasks stands
for the distribution). Every rollout goes through
:func:`kdiff.sim.rollout_batch` with a :class:`Conclusions` population (the
batch-minor kernel), outputs (P, B).

Two optimisers, both :class:`kdiff.optim.Optimizer` (init / step / best, run
by :func:`kdiff.optim.run` with checkpoints and progress), each in its own
file; this module holds what they share (tasks, validation, selection):

- :func:`kdiff.optim.distribution_ga.distribution_ga`: the GA of
  :mod:`kdiff.optim.ga.core` (:func:`kdiff.optim.genetic.default_ga_params`),
  fitness = mean cost on the iteration's batch; the elites are re-scored on
  the same batch (counted).
- :func:`kdiff.optim.distribution_adam.distribution_adam`: Adam on an
  estimate of the gradient of the Gaussian-smoothed ``J`` from ``N``
  antithetic perturbations, each averaged over the batch
  (:mod:`kdiff.optim.estimators`, Suh et al. 2022): zeroth-order by default
  (no gradient through the rollout), or the first- or alpha-order estimate
  through the straight-through gate.

Which iterate: ``best`` is the candidate with the lowest cost on a FIXED
validation batch among those failing (collide or time out) on no more
validation tasks than the seed (``bound_failures``); those rollouts count in
the robot-steps. Which run: :func:`select` chooses among finished runs on a
second, larger selection set (:func:`selection_scores`): the lowest mean cost
among runs failing on at most ``max_failure_rate`` of its tasks, else the
fewest failures. Measured results: docs/performance_modules.md.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from kdiff.config import KHEPERA_RADIUS_MM, Config
from kdiff.model.controllers import Conclusions
from kdiff.optim import driver
from kdiff.optim.objective import ObjectiveWeights, episode_cost, population_rollouts
from kdiff.world.sampler import random_scenarios
from kdiff.world.scenario import Scenario

# The task distribution of the Monte-Carlo study: scenarios drawn clear of the
# largest body (Khepera's), so every preset runs the very same tasks; 400 steps
# (20 s at T = 0.05 s) per task.
SCENE_RADIUS_MM = KHEPERA_RADIUS_MM
MAX_STEPS = 400


def random_tasks(key: jax.Array, num: int) -> Scenario:
    """``num`` tasks of the Monte-Carlo distribution (leading axis ``num``).

    :func:`kdiff.world.random_scenarios` with its defaults, clear of the
    35 mm Khepera body (:data:`SCENE_RADIUS_MM`).
    """
    return random_scenarios(key, num, robot_radius_mm=SCENE_RADIUS_MM)


def take(scenarios: Scenario, idx) -> Scenario:
    """The scenarios at ``idx`` (an index array or a slice)."""
    return jax.tree_util.tree_map(lambda x: x[idx], scenarios)


def population_outcomes(
    config: Config,
    scenarios: Scenario,
    population: Conclusions,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> tuple[jax.Array, jax.Array]:
    """Episode costs (P, B) of P conclusion sets on B scenarios, and failures.

    One :func:`kdiff.sim.rollout_batch` call; the cost of each rollout is
    :func:`kdiff.optim.objective.episode_cost`, a failure (bool, (P, B)) a rollout
    that does not reach the target without collision (a collision or a
    timeout: what the held-out success rate counts).
    """
    trajectory, metrics = population_rollouts(population, config, scenarios)
    cost = jax.vmap(
        jax.vmap(episode_cost, in_axes=(0, 0, None, None)),
        in_axes=(0, 0, None, None),
    )
    failed = ~(metrics.reached & ~metrics.collided)
    return cost(trajectory, metrics, weights, config.sim.goal_tolerance_mm), failed


@jax.jit
def _scores(config, scenarios, candidate, weights):
    pop = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], candidate)
    costs, failed = population_outcomes(config, scenarios, pop, weights)
    return jnp.mean(costs), jnp.sum(failed).astype(jnp.int32)


def selection_scores(
    config: Config,
    scenarios: Scenario,
    candidates,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> tuple[np.ndarray, np.ndarray]:
    """Mean episode cost and failure count of each candidate on ``scenarios``.

    ``candidates``: a sequence of :class:`Conclusions` (e.g. the best of
    several finished runs). Each runs alone on the whole batch (one jitted
    :func:`population_outcomes` call per candidate, so a large selection set
    never holds more than one candidate's trajectories). Returns NumPy
    arrays, cost (C,) float and failures (C,) int: the inputs of
    :func:`select`.
    """
    if not len(candidates):
        raise ValueError("candidates must hold at least one Conclusions")
    _check_batch("scenarios", scenarios)
    out = [jax.device_get(_scores(config, scenarios, c, weights)) for c in candidates]
    costs = np.array([float(c) for c, _ in out])
    failures = np.array([int(f) for _, f in out])
    return costs, failures


def select(costs, failures, num_tasks: int, max_failure_rate: float = 0.001) -> int:
    """Index of the candidate to keep, from :func:`selection_scores`.

    The lowest mean cost among the candidates whose failures are at most
    ``max_failure_rate * num_tasks`` (a success target, e.g. issue 11's
    99.9 %: 0.001); when none qualifies, the fewest failures, ties broken by
    cost. A NaN cost never wins. ``max_failure_rate`` is in ``[0, 1]``.
    """
    costs = np.asarray(costs, float)
    failures = np.asarray(failures)
    if costs.ndim != 1 or costs.shape != failures.shape or not costs.size:
        raise ValueError(
            "costs and failures must be 1-D of one length >= 1, got shapes "
            f"{costs.shape} and {failures.shape}"
        )
    driver.check_count("num_tasks", num_tasks)
    if not (0.0 <= max_failure_rate <= 1.0):
        raise ValueError(
            f"max_failure_rate must be in [0, 1], got {max_failure_rate!r}"
        )
    costs = np.where(np.isnan(costs), np.inf, costs)
    allowed = failures <= max_failure_rate * num_tasks
    if allowed.any():
        return int(np.argmin(np.where(allowed, costs, np.inf)))
    fewest = failures == failures.min()
    return int(np.argmin(np.where(fewest, costs, np.inf)))


def draw(key: jax.Array, pool: Scenario, batch_size: int) -> Scenario:
    n = pool.start.shape[0]
    return take(pool, jax.random.randint(key, (batch_size,), 0, n))


class DistributionState(NamedTuple):
    """State of a distribution optimiser.

    Attributes:
        inner: the method's own state (GA state, or params and Adam state).
        best: the candidate with the lowest validation cost so far among those
            allowed (see :func:`distribution_ga`'s ``bound_failures``).
        best_cost: that validation cost (mean over the validation batch).
        robot_steps: robot-steps simulated so far (training + validation).
        best_failures: validation failures of ``best``.
        allowed_failures: validation failures a candidate may have to be
            kept: the seed's (the first candidate scored), or the batch size
            when unbounded.
    """

    inner: Any
    best: Conclusions
    best_cost: jax.Array  # shape=()
    robot_steps: jax.Array  # shape=(), float32
    best_failures: jax.Array  # shape=(), int32
    allowed_failures: jax.Array  # shape=(), int32


def start_state(inner, x0: Conclusions, spent) -> DistributionState:
    """A state with no candidate scored yet (``best`` holds ``x0``)."""
    inf = jnp.asarray(jnp.inf, ravel_pytree(x0)[0].dtype)
    zero = jnp.zeros((), jnp.int32)
    return DistributionState(inner, x0, inf, jnp.asarray(spent, "f4"), zero, zero)


def _check_batch(name: str, sc: Scenario) -> None:
    """A ValueError naming ``name`` unless ``sc`` is a batch (start (B, 3))."""
    if sc.start.ndim != 2 or sc.start.shape[0] < 1:
        raise ValueError(
            f"{name} must be a batch of scenarios (start (B, 3)), got start "
            f"shape {tuple(sc.start.shape)}"
        )


def check_batches(batch_size: int, pool: Scenario, validation: Scenario) -> None:
    driver.check_count("batch_size", batch_size)
    _check_batch("pool", pool)
    _check_batch("validation", validation)


def validated(state, candidate, config, validation, weights, spent, bounded):
    """Scores ``candidate`` on the validation batch and keeps the better.

    The first candidate scored (``best_cost`` still inf: the seed) is always
    kept and, when ``bounded``, its failure count becomes the bound: a later
    candidate is kept only if it beats the best cost AND fails on no more
    validation tasks. Returns the new state (inner unchanged) and the
    candidate's validation cost.
    """
    pop = jax.tree_util.tree_map(lambda x: x[None], candidate)
    costs, failed = population_outcomes(config, validation, pop, weights)
    cost, fails = jnp.mean(costs), jnp.sum(failed).astype(jnp.int32)
    first = ~jnp.isfinite(state.best_cost)
    n = jnp.asarray(validation.start.shape[0], jnp.int32)
    allowed = jnp.where(first, fails if bounded else n, state.allowed_failures)
    better = (cost < state.best_cost) & (fails <= allowed)
    best = jax.tree_util.tree_map(
        lambda b, c: jnp.where(better, c, b), state.best, candidate
    )
    new = state._replace(
        best=best,
        best_cost=jnp.where(better, cost, state.best_cost),
        robot_steps=spent + validation.start.shape[0] * config.sim.max_steps,
        best_failures=jnp.where(better, fails, state.best_failures),
        allowed_failures=allowed,
    )
    return new, cost


def best_of(state: DistributionState) -> tuple[Conclusions, jax.Array]:
    return state.best, state.best_cost


__all__ = [
    "MAX_STEPS",
    "SCENE_RADIUS_MM",
    "DistributionState",
    "best_of",
    "check_batches",
    "draw",
    "population_outcomes",
    "random_tasks",
    "select",
    "selection_scores",
    "start_state",
    "take",
    "validated",
]
