"""Closed-loop rollouts: sensors -> fuzzy controllers -> kinematics, in ``lax.scan``.

:func:`rollout` simulates one robot in one scenario (the readable reference,
:mod:`kdiff.sim.reference`; vmap it to batch). :func:`rollout_batch` and
:func:`metrics_batch` are the one batched entry point (:mod:`kdiff.sim.batch`):
a batch of scenarios and optionally a population of conclusions, on the fast
batch-minor kernel (:mod:`kdiff.sim.kernel`) where it supports the
configuration and on the reference otherwise; :func:`rollout_learnable`
does the same for a population of whole controllers (conclusions and
memberships, :mod:`kdiff.sim.learnable`). :class:`GradientOptions`
(:mod:`kdiff.sim.backprop`) truncates or decays the backward signal through
the steps, in both. Results are :class:`Trajectory`
and :class:`Metrics` (:mod:`kdiff.sim.types`). Units: mm, s, rad.
"""

from kdiff.sim.backprop import GradientOptions
from kdiff.sim.batch import metrics_batch, rollout_batch, rollout_pairs
from kdiff.sim.kernel import supports
from kdiff.sim.learnable import rollout_learnable, rollout_learnable_pairs
from kdiff.sim.reference import (
    ControllerUpdate,
    adaptive_rollout,
    clearance,
    clearance_deficit,
    metrics_only,
    observe,
    rollout,
)
from kdiff.sim.types import Metrics, SimState, Trajectory

__all__ = [
    "ControllerUpdate",
    "GradientOptions",
    "Metrics",
    "SimState",
    "Trajectory",
    "adaptive_rollout",
    "clearance",
    "clearance_deficit",
    "metrics_batch",
    "metrics_only",
    "observe",
    "rollout",
    "rollout_batch",
    "rollout_learnable",
    "rollout_learnable_pairs",
    "rollout_pairs",
    "supports",
]
