"""The one batched entry point: a batch of scenarios, optionally a population.

:func:`rollout_batch` and :func:`metrics_batch` check the batch, then run the
fast batch-minor kernel (:mod:`kdiff.sim.kernel`) where
:func:`kdiff.sim.kernel.supports` says it implements the configuration, and
``jit(vmap(rollout))`` of the reference (:mod:`kdiff.sim.reference`)
otherwise, so an option the kernel does not know is never silently ignored.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from kdiff.config import Config, with_conclusions
from kdiff.model.controllers import Conclusions
from kdiff.sim import backprop, kernel
from kdiff.sim.backprop import GradientOptions
from kdiff.sim.reference import clearance_deficit, rollout
from kdiff.sim.types import Metrics, Trajectory
from kdiff.world.scenario import Scenario, check_batch


def _as_population(config: Config, conclusions) -> Conclusions | None:
    """Check a population of conclusions: fields (P, 27, 2) / (P, 9, 2) or None."""
    if conclusions is None:
        return None
    if not isinstance(conclusions, Conclusions):
        raise ValueError(
            "conclusions must be a kdiff.model.controllers.Conclusions with a leading "
            f"population axis, got {type(conclusions).__name__}"
        )
    tables = {"avoid": config.controller.avoid, "goal": config.controller.goal}
    pops = set()
    for name in conclusions.adapted:
        value = getattr(conclusions, name)
        if not hasattr(value, "dtype"):
            value = jnp.asarray(value)  # a nested list: a float array, else refused
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(
                f"conclusions.{name} must be a floating-point array, got {value.dtype}"
            )
        want = tuple(tables[name].conclusions.shape)
        if value.ndim != 3 or tuple(value.shape[1:]) != want:
            raise ValueError(
                f"conclusions.{name} must have shape (population, {want[0]}, "
                f"{want[1]}), got {tuple(value.shape)}"
            )
        pops.add(value.shape[0])
    if not pops:
        raise ValueError("conclusions: set at least one of avoid, goal")
    if len(pops) > 1:
        raise ValueError(f"conclusions have different population sizes: {pops}")
    return conclusions


def _reference_batch(
    config, scenarios, conclusions, record, gradient=None, margin=None
):
    def one(cfg, sc):
        traj, metrics = rollout(cfg, sc, gradient)
        out = (traj if record else None), metrics
        return out if margin is None else (*out, clearance_deficit(traj, margin))

    over_scenarios = jax.vmap(one, in_axes=(None, 0))
    if conclusions is None:
        return over_scenarios(config, scenarios)

    def per_set(c: Conclusions):
        return over_scenarios(with_conclusions(config, c), scenarios)

    return jax.vmap(per_set)(conclusions)


def _fast_batch(
    config,
    scenarios,
    conclusions,
    record,
    unroll,
    approx_math=False,
    gradient=None,
    backward=None,
    margin=None,
):
    if conclusions is None:
        return kernel.rollout(
            config,
            scenarios,
            record=record,
            unroll=unroll,
            approx_math=approx_math,
            gradient=gradient,
            backward=backward,
            clearance_margin_mm=margin,
        )
    pop = jax.tree_util.tree_leaves(conclusions)[0].shape[0]
    batch = scenarios.start.shape[0]
    if pop == 1:  # one set for the whole batch: the kernel's shared tables
        tiled = scenarios
        tables = jax.tree_util.tree_map(lambda v: v[0], conclusions)
    else:  # every set on every scenario: one table per robot
        tiled = jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a, (pop,) + a.shape).reshape(
                (-1,) + a.shape[1:]
            ),
            scenarios,
        )
        tables = jax.tree_util.tree_map(
            lambda v: jnp.repeat(v, batch, axis=0), conclusions
        )
    out = kernel.rollout(
        config,
        tiled,
        tables.avoid,
        goal=tables.goal,
        record=record,
        unroll=unroll,
        approx_math=approx_math,
        gradient=gradient,
        backward=backward,
        clearance_margin_mm=margin,
    )
    return jax.tree_util.tree_map(lambda a: a.reshape((pop, batch) + a.shape[1:]), out)


@functools.partial(
    jax.jit, static_argnames=("record", "fast", "unroll", "approx_math", "backward")
)
def _batch(
    config,
    scenarios,
    conclusions,
    record,
    fast,
    unroll,
    approx_math=False,
    gradient=None,
    backward=None,
    margin=None,
):
    if fast:
        return _fast_batch(
            config,
            scenarios,
            conclusions,
            record,
            unroll,
            approx_math,
            gradient,
            backward,
            margin,
        )
    return _reference_batch(config, scenarios, conclusions, record, gradient, margin)


def rollout_batch(
    config: Config,
    scenarios: Scenario,
    conclusions: Conclusions | None = None,
    *,
    fast: bool | None = None,
    unroll: int = 1,
    approx_math: bool = False,
    gradient: GradientOptions | None = None,
    backward: str | None = None,
    clearance_margin_mm=None,
) -> tuple[Trajectory, Metrics]:
    """Jitted rollouts of a batch of scenarios (the one batched entry point).

    Equal to ``jax.vmap(rollout, in_axes=(None, 0))`` up to float rounding
    (bounds in tests/sim/test_batched.py). Configurations that
    :func:`kdiff.sim.kernel.supports` implements run on its batch-minor kernel;
    any other falls back to ``jit(vmap(rollout))``, so an option the kernel
    does not know is never silently ignored. Differentiable (grad/vmap/jit).

    Args:
        config: the configuration (shared by the batch).
        scenarios: a Scenario with a leading batch axis B (start (B, 3)).
        conclusions: optional rule conclusions with a leading population
            axis, a :class:`kdiff.model.controllers.Conclusions` with ``avoid``
            (P, 27, 2) and/or ``goal`` (P, 9, 2) (a None field keeps the
            config's). Every set runs on
            every scenario and the outputs get leading axes (P, B) (a GA
            population, or N perturbed sets of a gradient estimator; with
            P = 1 the fast kernel takes the set as one shared table rather
            than a copy per robot, which is faster to differentiate). None:
            the config's own conclusions, outputs (B,).
        fast: force (True) or forbid (False) the fast kernel; None picks it
            when supported. True on an unsupported config is a ValueError.
        unroll: scan unroll factor of the fast kernel.
        approx_math: the fast kernel's opt-in polynomial sin/cos/atan2
            (:func:`kdiff.sim.kernel.rollout`); results then differ from the
            reference by more than rounding. An unsupported config runs the
            exact reference whatever this says; with ``fast=False`` it is a
            ValueError.
        gradient: the backward pass's options (:mod:`kdiff.sim.backprop`:
            truncation windows, temporal decay), implemented by both the
            kernel and the reference; forward values never change.
        backward: the fast kernel's reverse pass (``"autodiff"`` or
            ``"adjoint"``, :func:`kdiff.sim.kernel.rollout`; None: its default).
            The reference is differentiated by autodiff whatever this says.
        clearance_margin_mm: also return the clearance deficit
            (:func:`kdiff.sim.clearance_deficit` with this margin, mm^2),
            which the fast kernel accumulates in its scan without the rows
            (:func:`kdiff.sim.kernel.rollout`); None: not computed.

    Returns:
        ``(trajectory, metrics)``, each field with the leading batch axes;
        with ``clearance_margin_mm``, ``(trajectory, metrics, deficit)``.

    Raises:
        ValueError: naming the field, before anything is traced: a batch
            :func:`kdiff.world.scenario.check_batch` refuses (a leaf of the
            wrong shape, batch size or dtype; when concrete, a non-finite or
            out-of-range value), a population of the wrong shape or of
            non-float dtype. Conclusion values are not checked: a NaN set
            gives NaN metrics, which the optimisers rank last.
    """
    return _dispatch(
        config,
        scenarios,
        conclusions,
        True,
        fast,
        unroll,
        approx_math,
        gradient,
        backward,
        clearance_margin_mm,
    )


@functools.partial(jax.jit, static_argnames=("record",))
def _pairs(config, scenarios, conclusions, record):
    return kernel.rollout(
        config, scenarios, conclusions.avoid, goal=conclusions.goal, record=record
    )


def rollout_pairs(
    config: Config, scenarios: Scenario, conclusions: Conclusions
) -> tuple[Trajectory, Metrics]:
    """Robot ``i`` runs scenario ``i`` with conclusion set ``i``: (N,) outputs.

    The flat batch of independent runs (:func:`kdiff.optim.batch.run_batch`'s
    GA populations of several rows at once): ``scenarios`` (N,) and
    ``conclusions`` with fields (N, 27, 2) / (N, 9, 2) (a None field keeps
    the config's), on the fast kernel, where each robot computes exactly
    what it computes in :func:`rollout_batch`'s population of one scenario
    (the kernel is elementwise over its batch). ValueError where
    :func:`kdiff.sim.kernel.supports` is False or the batches differ.
    """
    check_batch(scenarios)
    conclusions = _as_population(config, conclusions)
    if not kernel.supports(config):
        raise ValueError("rollout_pairs needs kdiff.sim.kernel.supports(config)")
    n = scenarios.start.shape[0]
    pop = jax.tree_util.tree_leaves(conclusions)[0].shape[0]
    if pop != n:
        raise ValueError(
            f"rollout_pairs pairs scenario i with set i: got {n} scenarios and "
            f"{pop} conclusion sets"
        )
    return _pairs(config, scenarios, conclusions, True)


def metrics_batch(
    config: Config,
    scenarios: Scenario,
    conclusions: Conclusions | None = None,
    *,
    fast: bool | None = None,
    unroll: int = 1,
    approx_math: bool = False,
    gradient: GradientOptions | None = None,
    backward: str | None = None,
    clearance_margin_mm=None,
) -> Metrics:
    """:func:`rollout_batch` without the per-step rows (cheaper); with
    ``clearance_margin_mm``, ``(metrics, deficit)``: the objective's whole
    cost without rows, so the fast kernel's gradient is its adjoint's."""
    out = _dispatch(
        config,
        scenarios,
        conclusions,
        False,
        fast,
        unroll,
        approx_math,
        gradient,
        backward,
        clearance_margin_mm,
    )
    return out[1] if clearance_margin_mm is None else out[1:]


def _dispatch(
    config,
    scenarios,
    conclusions,
    record,
    fast,
    unroll,
    approx_math,
    gradient=None,
    backward=None,
    margin=None,
):
    check_batch(scenarios)
    gradient = backprop.check(gradient)
    conclusions = _as_population(config, conclusions)
    supported = kernel.supports(config)
    if fast and not supported:
        raise ValueError(
            "fast=True but kdiff.sim.kernel.supports(config) is False for this config"
        )
    use_fast = supported if fast is None else fast
    if approx_math and not use_fast:
        if fast is False:
            raise ValueError("approx_math=True needs the fast kernel, got fast=False")
        approx_math = False  # the reference is exact
    backward = kernel.BACKWARD if backward is None else backward
    if backward not in kernel.BACKWARDS:
        raise ValueError(
            f"backward must be one of {kernel.BACKWARDS}, got {backward!r}"
        )
    backward = backward if use_fast else None
    if gradient is not None and gradient.off:
        gradient = None  # the plain gradient: the same compilation as None
    return _batch(
        config,
        scenarios,
        conclusions,
        record,
        use_fast,
        unroll,
        approx_math,
        gradient,
        backward,
        margin,
    )
