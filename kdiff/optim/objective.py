"""The episode objective shared by every optimiser (gradient rules and the GA).

All optimisers of the rule conclusions (or of the whole controller, a
:class:`kdiff.model.learnable.Learnable`) MINIMISE the same cost of one rollout:

    cost = path_length_mm
         + terminal_weight * relu(final_distance_mm - goal_tolerance_mm)
         + collision_weight * sum_k relu(clearance_margin_mm - clearance_k)^2
         + failure_penalty_mm * [not (reached and not collided)]

over the rows ``k`` the robot actually visited. The first term is what the
paper's Table 2 reports (the distance travelled); the second, zero for a run
that reaches the target, makes a run that stops short (timeout, collision)
worse than one that arrives; the third is a smooth
hinge on the clearance to the nearest obstacle, zero while the robot keeps
``clearance_margin_mm`` away and growing quadratically inside it. It is the
differentiable surrogate of the discrete outcome "collided": a collision
freezes the robot short of the target, which the terminal term also punishes.
The last term is a constant (zero gradient) paid by a run that does not
reach the target cleanly: without it a run that times out 0.02 mm outside the
goal tolerance after a shorter path would rank above every run that arrives,
and an optimiser keeping its best candidate by cost could return it.

The collision term is :func:`kdiff.sim.clearance_deficit` of the rows;
:func:`population_cost` has the kernel accumulate it during the rollout
instead (``clearance_margin_mm``), so no rows are recorded and the fast
kernel's gradient runs its hand-written adjoint (:mod:`kdiff.sim.kernel_adjoint`).

Smoothness: the path length and the final distance are piecewise smooth in the
conclusions (see :mod:`kdiff.sim`); the penalty is C1. Whether a run counts as
a success (reached and not collided) is decided from the rollout's metrics,
never from this cost.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from kdiff import sim
from kdiff.config import Config, with_parameters
from kdiff.model.controllers import Conclusions
from kdiff.model.learnable import Learnable, conclusions_of, has_memberships
from kdiff.pytree import pytree_dataclass
from kdiff.world.scenario import Scenario


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of the episode cost (see the module docstring).

    Attributes:
        terminal_weight: cost per mm of final distance to the target
            (dimensionless: mm of path per mm of distance left).
        collision_weight: cost per mm^2 of clearance deficit, summed over steps.
        clearance_margin_mm: clearance below which the penalty starts.
        failure_penalty_mm: constant added when the run does not reach the
            target without collision (ranks failures below successes).
    """

    terminal_weight: float = 10.0
    collision_weight: float = 10.0
    clearance_margin_mm: float = 1.0
    failure_penalty_mm: float = 1000.0


def episode_cost(
    trajectory: sim.Trajectory,
    metrics: sim.Metrics,
    weights: ObjectiveWeights,
    goal_tolerance_mm: jax.Array,
) -> jax.Array:
    """The scalar cost of one rollout, shape ()."""
    deficit = sim.clearance_deficit(trajectory, weights.clearance_margin_mm)
    return metrics_cost(metrics, deficit, weights, goal_tolerance_mm)


def metrics_cost(
    metrics: sim.Metrics,
    deficit_mm2: jax.Array,
    weights: ObjectiveWeights,
    goal_tolerance_mm: jax.Array,
) -> jax.Array:
    """:func:`episode_cost` from the metrics and the clearance deficit
    (:func:`kdiff.sim.clearance_deficit` at ``weights.clearance_margin_mm``),
    elementwise over any batch shape."""
    penalty = deficit_mm2
    shortfall = jax.nn.relu(metrics.final_distance_mm - goal_tolerance_mm)
    failed = ~(metrics.reached & ~metrics.collided)
    return (
        metrics.path_length_mm
        + weights.terminal_weight * shortfall
        + weights.collision_weight * penalty
        + jnp.where(failed, weights.failure_penalty_mm, 0.0)
    )


def conclusion_cost(
    conclusions: Conclusions | Learnable,
    config: Config,
    scenario: Scenario,
    weights: ObjectiveWeights = ObjectiveWeights(),
    gradient: sim.GradientOptions | None = None,
) -> jax.Array:
    """Cost of one rollout with the given conclusions (mean over a batch).

    One scenario runs :func:`kdiff.sim.rollout` (the reference); a batch runs
    :func:`population_cost` with a population of one (the batched entry point
    :func:`kdiff.sim.rollout_batch`, equal to the reference up to rounding).

    Args:
        conclusions: the candidate, :class:`Conclusions` or a whole
            controller (:class:`kdiff.model.learnable.Learnable`, written by
            :func:`kdiff.config.with_parameters`); a None field keeps the
            config's own.
        config: the configuration (gate, presets...).
        scenario: one scenario, or a batch (leading axis): then the mean cost,
            so one set of conclusions can be fitted to many scenarios.
        weights: the cost's weights.
        gradient: the rollout's backward-pass options
            (:class:`kdiff.sim.GradientOptions`: truncation windows, temporal
            decay); the cost's value never changes.
    """
    if scenario.start.ndim == 2:
        one_set = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], conclusions)
        return population_cost(one_set, config, scenario, weights, gradient)[0]
    cfg = with_parameters(config, conclusions)
    trajectory, metrics = sim.rollout(cfg, scenario, gradient)
    return episode_cost(trajectory, metrics, weights, cfg.sim.goal_tolerance_mm)


def population_cost(
    population: Conclusions | Learnable,
    config: Config,
    scenarios: Scenario,
    weights: ObjectiveWeights = ObjectiveWeights(),
    gradient: sim.GradientOptions | None = None,
) -> jax.Array:
    """Mean cost over a batch of scenarios of every set in a population, (P,).

    ``population``'s fields have a leading axis P (a None field keeps the
    config's own); ``scenarios`` a leading batch axis B, or none (one
    scenario). One call of :func:`kdiff.sim.rollout_batch`, so the GA's
    fitness and the gradient's loss share its code path; ``gradient`` as
    for :func:`conclusion_cost`.
    """
    if scenarios.start.ndim == 1:
        scenarios = jax.tree_util.tree_map(lambda a: a[None], scenarios)
    metrics, deficit = population_metrics(
        population, config, scenarios, weights.clearance_margin_mm, gradient
    )
    tolerance = config.sim.goal_tolerance_mm
    cost = metrics_cost(metrics, deficit, weights, tolerance)  # shape=(P, B)
    return jnp.mean(cost, axis=1)


def population_rollouts(
    population: Conclusions | Learnable,
    config: Config,
    scenarios: Scenario,
    gradient: sim.GradientOptions | None = None,
) -> tuple[sim.Trajectory, sim.Metrics]:
    """Every set of ``population`` on every scenario (B,): outputs (P, B).

    The one dispatch on the parameter type: a :class:`Learnable` with
    memberships runs :func:`kdiff.sim.rollout_learnable`; conclusions (or a
    Learnable without memberships, the same rollouts bit for bit)
    :func:`kdiff.sim.rollout_batch`.
    """
    if has_memberships(population):
        return sim.rollout_learnable(config, scenarios, population, gradient=gradient)
    population = conclusions_of(population)
    if population.adapted:
        return sim.rollout_batch(config, scenarios, population, gradient=gradient)
    return jax.tree_util.tree_map(
        lambda a: a[None], sim.rollout_batch(config, scenarios, gradient=gradient)
    )


def population_metrics(
    population: Conclusions | Learnable,
    config: Config,
    scenarios: Scenario,
    clearance_margin_mm,
    gradient: sim.GradientOptions | None = None,
) -> tuple[sim.Metrics, jax.Array]:
    """:func:`population_rollouts` without the rows: ``(metrics, deficit)``,
    (P, B), the clearance deficit (:func:`kdiff.sim.clearance_deficit` at
    ``clearance_margin_mm``) accumulated during the rollout, so the fast
    kernel's reverse pass is its adjoint (where ``gradient`` is plain)."""
    margin = clearance_margin_mm
    if has_memberships(population):
        _, metrics, deficit = sim.rollout_learnable(
            config,
            scenarios,
            population,
            record=False,
            gradient=gradient,
            clearance_margin_mm=margin,
        )
        return metrics, deficit
    population = conclusions_of(population)
    if population.adapted:
        return sim.metrics_batch(
            config, scenarios, population, gradient=gradient, clearance_margin_mm=margin
        )
    out = sim.metrics_batch(
        config, scenarios, gradient=gradient, clearance_margin_mm=margin
    )
    return jax.tree_util.tree_map(lambda a: a[None], out)


def paired_cost(
    population: Conclusions | Learnable,
    config: Config,
    scenarios: Scenario,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> jax.Array:
    """The cost of set ``i`` on scenario ``i``, (N,): one
    :func:`kdiff.sim.rollout_pairs` (the flat batch of independent runs)."""
    if has_memberships(population):
        trajectory, metrics = sim.rollout_learnable_pairs(config, scenarios, population)
    else:
        pop = conclusions_of(population)
        trajectory, metrics = sim.rollout_pairs(config, scenarios, pop)
    tolerance = config.sim.goal_tolerance_mm
    return jax.vmap(episode_cost, in_axes=(0, 0, None, None))(
        trajectory, metrics, weights, tolerance
    )


def robot_steps_per_evaluation(config: Config, scenario: Scenario) -> int:
    """Robot-steps one :func:`conclusion_cost` simulates (batch x max_steps)."""
    batch = scenario.start.shape[0] if scenario.start.ndim == 2 else 1
    return batch * config.sim.max_steps
