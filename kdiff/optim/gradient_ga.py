"""The GA with a line search along its best individual's gradient.

Every rollout the GA spends on scoring an individual could return the exact
gradient of that individual's cost for the price of a backward pass, and the
repo's budget rule counts a rollout's forward steps once whether or not its
gradient is taken (:mod:`kdiff.optim.full_horizon`). The line search needs only one of
those gradients, the best individual's, so this optimiser takes only that one:

1. the population is scored by the GA's own fitness
   (:func:`kdiff.optim.genetic.conclusion_fitness`, forward only); whenever a
   new individual becomes the best, its rollout is re-run once under
   ``jax.grad`` through ``gradient_gate`` (``"straight_through"`` by default,
   :mod:`kdiff.model.controllers`) on the reference path
   (:func:`kdiff.optim.objective.conclusion_cost`), giving ``g_b = dJ/dx``;
2. each generation, ``num_line_search`` of the GA's ``P - E`` child slots
   are ``x_b - eta_j sqrt(D) g_b / |g_b|`` for ``eta_j`` log-spaced over
   ``step_range_mm_s`` (the RMS change per conclusion, mm/s), clipped to the
   GA's bounds; ``|g_b| = 0`` gives ``x_b`` again (``both_signs``: half
   the slots step the other way);
3. the other slots are the GA's own children
   (:func:`kdiff.optim.ga.core.offspring`), and the next population is the
   GA's (:func:`kdiff.optim.ga.core.replace`).

A step that makes the cost worse is never taken (it is one more child that
loses its tournaments), so the exact gradient's bias at the switch and the
ray hit/miss (Suh et al. 2022) costs at most those slots. Results on Table 2
and the variants tried: docs/performance_modules.md.

Budget: exactly the GA's, ``P`` rollouts for the first population and
``P - E`` per generation, each ``max_steps`` robot-steps per scenario; the
best's gradient re-run recomputes a rollout already counted, so the forward
robot-steps leave it out; the history records it (``gradient_robot_steps``
and ``uncounted_robot_steps``: one rollout per new best), and the robot-step
equivalents charge it in full.

Like :func:`kdiff.optim.genetic.genetic`, the step is a
:class:`jax.tree_util.Partial` of a cached kernel with the problem traced,
run as three jitted stages (``jit_step=False``; why: :mod:`kdiff.optim.genetic`),
and its NamedTuple state is checkpointed and resumed bit for bit by
:func:`kdiff.optim.run`.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from kdiff.config import Config, with_gradient_gate
from kdiff.model import controllers
from kdiff.model.controllers import Conclusions
from kdiff.optim.base import Optimizer, StepInfo, describe
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import (
    default_ga_params,
    population_fitness,
)
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.world.scenario import Scenario


class GradientGAState(NamedTuple):
    """The GA's state (flat conclusions), the gradient at its best, the seed."""

    ga: ga.GAState
    grad: jax.Array  # shape=(D,): dJ/dx at the population's best, 0 if non-finite
    x0: Conclusions  # the seed: its structure says which rule bases the genes are
    robot_steps: jax.Array  # shape=(), float
    gradient_robot_steps: jax.Array  # shape=(), float: the gradient re-runs'


class LineSearchSettings(NamedTuple):
    """The static settings of :func:`gradient_ga` (hashable, the kernel's key)."""

    num_line_search: int
    step_range_mm_s: tuple[float, float]
    gradient_gate: str
    direction: str
    both_signs: bool
    gradient_sharpness: float | None = None


def gradient_ga(
    config: Config,
    scenario: Scenario,
    x0: Conclusions,
    *,
    ga_params: ga.GAParams | None = None,
    num_line_search: int = 2,
    step_range_mm_s: tuple[float, float] = (2.0, 16.0),
    gradient_gate: str = "straight_through",
    direction: str = "gradient",
    both_signs: bool = False,
    gradient_sharpness: float | None = None,
    second_anchor: Conclusions | None = None,
    init_std_mm_s: float | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    name: str = "gradient_ga",
) -> Optimizer:
    """GA generations with ``num_line_search`` children along the best's gradient.

    Args:
        config, scenario, weights: the problem (the config's gate judges).
        x0: the conclusions whose structure is searched (the GA's genes are
            its flattened leaves); ``init`` must be given one of this shape.
        ga_params: GA settings (default :func:`kdiff.optim.genetic.default_ga_params`).
        num_line_search: child slots per generation spent on the line search,
            an int in ``[1, P - E - 1]`` (at least one GA child remains).
        step_range_mm_s: ``(smallest, largest)`` step, the RMS change per
            conclusion in mm/s, ``0 < smallest <= largest``; the steps are
            log-spaced between them (one step: the smallest).
        gradient_gate: the gate the best's gradient is taken through, one
            of :data:`kdiff.model.controllers.GATES`. Only the search direction
            comes from it (the individuals are scored by the evaluated
            config), so its forward may differ: ``"smooth"`` takes the
            gradient of the smooth-gate rollout, a smoothed surrogate of the
            hard switch's cost.
        gradient_sharpness: the gate sharpness of that rollout
            (:func:`kdiff.model.controllers.with_gate_sharpness`), a positive
            float, or None for the config's own.
        direction: ``"gradient"``, or ``"random"``: the control that tells
            what the gradient adds, the same line search from the best along
            a fresh ``N(0, I)`` direction each generation (everything else,
            the budget and the GA's children included, unchanged).
        both_signs: search the direction's line both ways: half the slots
            step against it and half along it, at the same log-spaced
            lengths (``num_line_search`` even). The exact gradient of the
            hard-switched rollout can point away from the slope of the
            smoothed cost (results/estimator_probe.md: negative cosines on
            the khepera preset); its line still holds the useful direction.
        second_anchor: conclusions of ``x0``'s structure, or None. Given,
            half the first population is drawn around them instead of
            around ``init``'s seed (:func:`kdiff.optim.ga.core.initial_population`):
            :func:`kdiff.optim.warm_start.warm_start` seeds the GA at a
            gradient's best, and this keeps the defaults' basin in the
            search where the gradient's plateau lies in a worse one.
        init_std_mm_s: the spread of the first population around its
            anchor(s) (:func:`kdiff.optim.ga.core.initial_population`'s ``init_std``),
            a positive float in mm/s, or None for the GA's mutation std.
            A warm start's gradient ends on a plateau, where the mutation
            std's neighbourhood is nearly flat; a wider first population
            searches further from it.

    Raises:
        ValueError: a bad setting, named with its value, or a
            ``second_anchor`` of another structure than ``x0``.
    """
    params = ga_params or default_ga_params()
    num_params = ravel_pytree(x0)[0].shape[0]
    params.check(num_params=num_params)
    settings = _check(
        params,
        num_line_search,
        step_range_mm_s,
        gradient_gate,
        direction,
        both_signs,
        gradient_sharpness,
    )
    if init_std_mm_s is None:
        init_std = jnp.asarray(params.mutation_std, jnp.result_type(float))
    else:
        init_std = jnp.asarray(_positive("init_std_mm_s", init_std_mm_s))
    anchor = None
    if second_anchor is not None:
        flat, _ = ravel_pytree(second_anchor)
        if jax.tree_util.tree_structure(second_anchor) != jax.tree_util.tree_structure(
            x0
        ) or flat.shape != (num_params,):
            raise ValueError(
                "second_anchor must have x0's structure and shapes "
                f"({num_params} conclusions), got shapes "
                f"{jax.tree_util.tree_map(jnp.shape, second_anchor)}"
            )
        anchor = flat
    per_rollout = robot_steps_per_evaluation(config, scenario)
    children = params.population_size - params.num_elites
    dtype = jnp.result_type(float)
    spent0 = jnp.asarray(float(params.population_size * per_rollout), dtype)
    per_step = jnp.asarray(float(children * per_rollout), dtype)

    # A Partial like the step, so kdiff.optim.warm_start can trace it inside
    # a kernel shared by every problem of the same shapes.
    init = jax.tree_util.Partial(
        _init(settings), config, scenario, weights, params, spent0, anchor, init_std
    )
    step = jax.tree_util.Partial(
        _step_kernel(settings), config, scenario, weights, params, per_step
    )
    return Optimizer(
        init=init,
        step=step,
        jit_step=False,
        best=lambda s: (ravel_pytree(s.x0)[1](s.ga.best_params), s.ga.best_fitness),
        name=name,
        settings={
            "ga": describe(params),
            "num_line_search": num_line_search,
            "step_range_mm_s": list(settings.step_range_mm_s),
            "gradient_gate": gradient_gate,
            "direction": direction,
            "both_signs": bool(both_signs),
            "gradient_sharpness": settings.gradient_sharpness,
            "second_anchor": anchor is not None,
            "init_std_mm_s": init_std_mm_s,
        },
    )


DIRECTIONS = ("gradient", "random")


def _check(
    params,
    num_line_search,
    step_range_mm_s,
    gradient_gate,
    direction,
    both_signs=False,
    gradient_sharpness=None,
):
    """Validated :class:`LineSearchSettings` (ValueError naming the field)."""
    most = params.population_size - params.num_elites - 1
    if not (
        isinstance(num_line_search, int)
        and not isinstance(num_line_search, bool)
        and 1 <= num_line_search <= most
    ):
        raise ValueError(
            f"num_line_search must be an int in [1, {most}] (population_size - "
            f"num_elites - 1), got {num_line_search!r}"
        )
    try:
        lo, hi = (float(v) for v in step_range_mm_s)
    except (TypeError, ValueError):
        raise ValueError(
            "step_range_mm_s must be a pair (smallest, largest), got "
            f"{step_range_mm_s!r}"
        ) from None
    if not (0 < lo <= hi and math.isfinite(hi)):
        raise ValueError(
            "step_range_mm_s must be finite with 0 < smallest <= largest, got "
            f"{step_range_mm_s!r}"
        )
    if gradient_gate not in controllers.GATES:
        raise ValueError(
            f"gradient_gate must be one of {controllers.GATES}, got {gradient_gate!r}"
        )
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if not isinstance(both_signs, bool):
        raise ValueError(f"both_signs must be a bool, got {both_signs!r}")
    if both_signs and num_line_search % 2:
        raise ValueError(
            f"num_line_search must be even with both_signs, got {num_line_search}"
        )
    if gradient_sharpness is not None:
        gradient_sharpness = _positive("gradient_sharpness", gradient_sharpness)
    return LineSearchSettings(
        num_line_search,
        (lo, hi),
        gradient_gate,
        direction,
        both_signs,
        gradient_sharpness,
    )


def _positive(name: str, value) -> float:
    """``value`` as a finite float > 0, or a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a float or None, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def step_lengths(settings: LineSearchSettings) -> jax.Array:
    """The line search's signed steps (RMS mm/s per conclusion), log-spaced;
    with ``both_signs`` the second half are the first half negated (a step
    along the direction instead of against it)."""
    lo, hi = settings.step_range_mm_s
    if settings.both_signs:
        half = jnp.geomspace(lo, hi, settings.num_line_search // 2)
        return jnp.concatenate([half, -half])
    return jnp.geomspace(lo, hi, settings.num_line_search)


def line_search_points(x, g, steps, lower, upper) -> jax.Array:
    """``x - eta sqrt(D) g / |g|`` for each ``eta`` in ``steps``, clipped: (L, D).

    The step is the RMS change per component; ``g = 0`` (or non-finite norm)
    gives ``x`` for every step.
    """
    norm = jnp.linalg.norm(g)
    ok = jnp.isfinite(norm) & (norm > 0)
    direction = jnp.where(ok, g / jnp.where(ok, norm, 1.0), 0.0) * math.sqrt(x.shape[0])
    return jnp.clip(x - steps[:, None] * direction, lower, upper)


def _gradient_at(config, scenario, weights, settings, x0, genes):
    """``(dJ/dx at genes, non-finite?)`` through ``settings.gradient_gate``.

    One rollout under ``jax.grad`` through
    :func:`kdiff.optim.objective.conclusion_cost`:
    for one scenario the reference path (2-5x faster than the fast kernel's
    backward at batch 1), for a batch the fast kernel with a population of
    one. A non-finite gradient is returned as 0 (the line search then stays
    put) and flagged.
    """
    _, unravel = ravel_pytree(x0)
    grad_cfg = with_gradient_gate(
        config, settings.gradient_gate, settings.gradient_sharpness
    )
    grad = jax.grad(lambda f: conclusion_cost(unravel(f), grad_cfg, scenario, weights))(
        genes
    )
    finite = jnp.all(jnp.isfinite(grad))
    return jnp.where(finite, grad, 0.0), ~finite


@functools.cache
def _init(settings: LineSearchSettings):
    """The jitted init of :func:`gradient_ga` for these settings, cached."""

    @jax.jit
    def init(
        config, scenario, weights, params, spent0, anchor, init_std, key, x0
    ) -> GradientGAState:
        population = ga.initial_population(
            key, ravel_pytree(x0)[0], params, init_std, second_anchor=anchor
        )
        costs = population_fitness(config, scenario, weights, x0, population)
        state = ga.start(population, costs)
        grad = jnp.zeros_like(population[0])
        graded = jnp.zeros_like(spent0)
        if settings.direction == "gradient":
            best = population[jnp.argmin(state.fitness)]
            grad, _ = _gradient_at(config, scenario, weights, settings, x0, best)
            graded = spent0 / params.population_size
        return GradientGAState(state, grad, x0, spent0, graded)

    return init


@functools.cache
def _step_kernel(settings: LineSearchSettings):
    """The step of :func:`gradient_ga` for these static settings, cached.

    Three jitted stages called from Python, as :func:`kdiff.optim.genetic.genetic`
    runs its generation (why: :mod:`kdiff.optim.genetic`): the candidates (the GA's
    children and the line search's points), their fitness
    (:func:`kdiff.optim.genetic.population_fitness`), then the replacement and the
    new best's gradient.
    """
    steps = step_lengths(settings)

    @jax.jit
    def candidates(params, key, state: GradientGAState):
        g = state.ga
        num_children = params.population_size - params.num_elites
        children = ga.offspring(key, g, params, num_children - settings.num_line_search)
        b = jnp.argmin(g.fitness)
        along = state.grad
        if settings.direction == "random":
            along = jax.random.normal(jax.random.fold_in(key, 1), along.shape)
        searched = line_search_points(
            g.population[b],
            along,
            steps.astype(g.population.dtype),
            params.lower,
            params.upper,
        )
        return jnp.concatenate([children, searched])

    @jax.jit
    def finish(config, scenario, weights, params, per_step, state, candidates, costs):
        new_ga = ga.replace(state.ga, params, candidates, costs)
        grad, bad = state.grad, jnp.array(False)
        graded = state.gradient_robot_steps
        if settings.direction == "gradient":
            # The elites lead the new population, best first: index 0 means
            # no child beat the old best, whose gradient is still state.grad.
            nb = jnp.argmin(new_ga.fitness)
            kept = (nb == 0) if params.num_elites > 0 else jnp.array(False)
            grad, bad = jax.lax.cond(
                kept,
                lambda: (state.grad, jnp.array(False)),
                lambda: _gradient_at(
                    config, scenario, weights, settings, state.x0, new_ga.population[nb]
                ),
            )
            per_rollout = per_step / (params.population_size - params.num_elites)
            graded = graded + jnp.where(kept, 0.0, per_rollout)
        new = GradientGAState(
            new_ga, grad, state.x0, state.robot_steps + per_step, graded
        )
        info = StepInfo(
            jnp.min(new_ga.fitness[params.num_elites :]),
            new_ga.best_fitness,
            new.robot_steps,
            bad,
            # Each re-run is a value-and-gradient rollout of an individual
            # already counted: neither its forward nor its backward is in
            # robot_steps.
            gradient_robot_steps=graded,
            uncounted_robot_steps=graded,
        )
        return new, info

    def step(config, scenario, weights, params, per_step, key, state: GradientGAState):
        ga.check_population(state.ga, params)
        points = candidates(params, key, state)
        costs = population_fitness(config, scenario, weights, state.x0, points)
        return finish(config, scenario, weights, params, per_step, state, points, costs)

    return step
