"""Full-horizon gradient optimisation of the rule conclusions (optax).

Where the paper adapts the conclusions step by step with the one-step cost of
eq. (8) (:mod:`kdiff.online`), this module differentiates the whole episode:
the gradient of :func:`kdiff.objective.conclusion_cost` (path length, terminal
distance, clearance penalty) is taken through every step of the closed-loop
rollout by reverse-mode autodiff and fed to any optax transformation (Adam by
default).

By default the gradient is that of the evaluated rollout itself, with the
configuration's own gate (the paper's hard switch): piecewise smooth, it
follows the branch taken (:mod:`kdiff.sim`). It can instead be taken through a
*surrogate* rollout with the smooth gate (``gradient_gate="smooth"``), whose
cost is differentiable across the controller switch, while candidates are
still *evaluated* with the configuration's own gate. Either way the optimiser
keeps the best evaluated conclusions, so what it returns is judged by the same
rollout as every other method. Measured on Table 2 rows 1, 3 and 5 (200
iterations, Adam with a cosine decay from 5 to 0.5 mm/s per step, against the
smooth surrogate at 2 mm/s for 100): the own-gate gradient reached 506.4,
361.5, 222.3 mm (paper preset) and 533.4, 431.5, 296.2 mm (khepera), the
surrogate 504.0, 362.2, 222.6 mm and 638.3, 534.8, 305.6 mm: with the 35 mm
body the smooth gate's paths differ too much from the hard switch's for its
gradient to help, so the own gate is the default.

Budget: each iteration simulates one rollout for the gradient (its backward
pass is counted in wall time, not in robot-steps) plus one for the evaluation
when the surrogate differs from the evaluated configuration; both are counted
in ``robot_steps``. :func:`optimize` runs a Python loop over a jitted step so
it can report progress and checkpoint; a checkpointed run resumed with the
same arguments reproduces the uninterrupted one exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from kdiff import checkpoint
from kdiff.config import Config
from kdiff.controllers import Conclusions
from kdiff.objective import (
    ObjectiveWeights,
    conclusion_cost,
    default_conclusions,
    robot_steps_per_evaluation,
)
from kdiff.scenario import Scenario

_DEFAULT_OPTIMIZER = optax.adam(2.0)


class TrajoptState(NamedTuple):
    """Loop state of :func:`optimize` (checkpointed as a whole)."""

    params: dict  # current conclusions
    opt_state: optax.OptState
    best_params: dict
    best_cost: jax.Array  # shape=(), evaluated with the config's gate
    iteration: jax.Array  # shape=(), int32
    robot_steps: jax.Array  # shape=(), int64-safe float: simulated steps so far


class TrajoptResult(NamedTuple):
    best_params: dict
    best_cost: float
    history: dict  # per-iteration arrays: cost, best_cost, robot_steps
    robot_steps: int


def _surrogate(config: Config, gradient_gate: str | None) -> Config:
    if gradient_gate is None or gradient_gate == config.controller.gate:
        return config
    ctrl = dataclasses.replace(config.controller, gate=gradient_gate)
    return dataclasses.replace(config, controller=ctrl)


@functools.partial(jax.jit, static_argnames=("optimizer", "separate_eval"))
def _step(state, config, surrogate, scenario, weights, optimizer, separate_eval):
    def cost_of(params, cfg):
        return conclusion_cost(Conclusions(**params), cfg, scenario, weights)

    value, grads = jax.value_and_grad(cost_of)(state.params, surrogate)
    # Evaluate the current params with the real gate before updating.
    cost = cost_of(state.params, config) if separate_eval else value
    better = cost < state.best_cost
    best_params = jax.tree_util.tree_map(
        lambda new, old: jnp.where(better, new, old), state.params, state.best_params
    )
    grads = jax.tree_util.tree_map(jnp.nan_to_num, grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    new = TrajoptState(
        params=optax.apply_updates(state.params, updates),
        opt_state=opt_state,
        best_params=best_params,
        best_cost=jnp.minimum(cost, state.best_cost),
        iteration=state.iteration + 1,
        robot_steps=state.robot_steps,
    )
    return new, cost


def make_step(
    config: Config,
    scenario: Scenario,
    optimizer: optax.GradientTransformation,
    weights: ObjectiveWeights = ObjectiveWeights(),
    gradient_gate: str | None = None,
):
    """A ``state -> (state, cost)`` update of the full-horizon method.

    The jitted kernel takes the config and scenario as traced arguments, so
    scenarios of the same shape share one compilation (pass the same
    ``optimizer`` object to share it across calls too).
    """
    surrogate = _surrogate(config, gradient_gate)
    separate_eval = surrogate is not config
    rollouts = 2 if separate_eval else 1
    steps_per_iter = rollouts * robot_steps_per_evaluation(config, scenario)

    def step(state: TrajoptState):
        state, cost = _step(
            state, config, surrogate, scenario, weights, optimizer, separate_eval
        )
        return state._replace(robot_steps=state.robot_steps + steps_per_iter), cost

    return step


def init_state(params: dict, optimizer: optax.GradientTransformation) -> TrajoptState:
    return TrajoptState(
        params=params,
        opt_state=optimizer.init(params),
        best_params=params,
        best_cost=jnp.asarray(
            jnp.inf, dtype=jax.tree_util.tree_leaves(params)[0].dtype
        ),
        iteration=jnp.asarray(0, jnp.int32),
        robot_steps=jnp.asarray(0.0, jnp.float32),
    )


def optimize(
    config: Config,
    scenario: Scenario,
    *,
    num_iterations: int = 100,
    optimizer: optax.GradientTransformation | None = None,
    adapt=("avoid", "goal"),
    weights: ObjectiveWeights = ObjectiveWeights(),
    gradient_gate: str | None = None,
    init_params: dict | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 25,
    progress: bool = False,
) -> TrajoptResult:
    """Optimise the conclusions of ``adapt`` for one scenario.

    Args:
        config: evaluated configuration (its gate judges the candidates).
        scenario: one scenario, or a batch (the mean cost is minimised).
        num_iterations: gradient steps.
        optimizer: an optax transformation (default ``optax.adam(2.0)``, i.e.
            about 2 mm/s per step on the conclusions).
        adapt: which rule bases to optimise.
        weights: episode cost weights.
        gradient_gate: gate of a surrogate rollout to take the gradient
            through (``"smooth"``), or None (default) for the config's own.
        init_params: starting conclusions (default: the config's).
        checkpoint_path: if given, the state is saved there atomically every
            ``checkpoint_every`` iterations, and a run finding it resumes.
        progress: print one line per checkpoint interval.

    Returns:
        The best evaluated conclusions, their cost, the per-iteration history
        and the robot-steps simulated.
    """
    if num_iterations < 1:
        raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
    optimizer = optimizer or _DEFAULT_OPTIMIZER
    params = init_params or default_conclusions(config, adapt)
    step = make_step(config, scenario, optimizer, weights, gradient_gate)
    state = init_state(params, optimizer)
    costs: list[float] = []
    if checkpoint_path is not None and os.path.exists(checkpoint_path):
        like = (state, np.zeros(num_iterations))
        (state, saved), _ = checkpoint.load(checkpoint_path, like)
        costs = list(np.asarray(saved)[: int(state.iteration)])
    while int(state.iteration) < num_iterations:
        state, cost = step(state)
        costs.append(float(cost))
        it = int(state.iteration)
        if checkpoint_path is not None and (
            it % checkpoint_every == 0 or it == num_iterations
        ):
            padded = np.full(num_iterations, np.nan)
            padded[: len(costs)] = costs
            checkpoint.save(
                checkpoint_path,
                (state, padded),
                {"iteration": it, "num_iterations": num_iterations},
            )
        if progress and it % checkpoint_every == 0:
            print(f"  full-horizon it {it:4d}: cost {costs[-1]:.3f}", flush=True)
    per_iter = float(state.robot_steps) / max(int(state.iteration), 1)
    history = {
        "cost": np.asarray(costs),
        "best_cost": np.minimum.accumulate(np.asarray(costs)),
        "robot_steps": per_iter * np.arange(1, len(costs) + 1),
    }
    return TrajoptResult(
        best_params=jax.tree_util.tree_map(np.asarray, state.best_params),
        best_cost=float(state.best_cost),
        history=history,
        robot_steps=int(state.robot_steps),
    )
