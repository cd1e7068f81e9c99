"""kdiff: a differentiable JAX simulator of the Khepera II fuzzy navigation paper.

Quick start::

    import kdiff
    cfg = kdiff.preset("paper")
    sc = kdiff.make_scenario(start=(0, 0), target=(300, 400), obstacles=[(100, 100)])
    traj, metrics = kdiff.rollout(cfg, sc)

Modules, one idea each: :mod:`kdiff.robot` (Khepera II parameters,
kinematics), :mod:`kdiff.sensors` (IR rays against squares),
:mod:`kdiff.fuzzy` (Takagi-Sugeno order-0 inference), :mod:`kdiff.controllers`
(goal seeking, obstacle avoidance, switching, the ``Conclusions`` pytree),
:mod:`kdiff.scenario` and :mod:`kdiff.scenario_sampler` (random task
sets), :mod:`kdiff.config` (presets), :mod:`kdiff.sim`
(rollouts, the batched entry point) and :mod:`kdiff.batched` (its batch-minor
kernel; :mod:`kdiff.fastmath`, polynomial sin/cos/atan2 for its opt-in
``approx_math``); :mod:`kdiff.gradients` and :mod:`kdiff.gradient_audit` (eq. 8-14
versus autodiff, errata); :mod:`kdiff.objective`, :mod:`kdiff.online`
(eq. 9-10), :mod:`kdiff.trajopt` (full-horizon, optax), :mod:`kdiff.ga`,
:mod:`kdiff.ga_operators` (selection, crossover, mutation) and
:mod:`kdiff.evolve` (GA), :mod:`kdiff.estimators` (smoothed gradient
estimators), :mod:`kdiff.optim` (the optimiser shape, its driver, K-Adam,
memetic, gradient GA, distribution fits), :mod:`kdiff.compare` (Table 2's
methods side by side) and :mod:`kdiff.fair_comparison` (equal budgets, seeds, tuning),
:mod:`kdiff.shortest_path` (lower bound) and :mod:`kdiff.visibility` (its
visibility graph); :mod:`kdiff.smoothness`, :mod:`kdiff.stats`,
:mod:`kdiff.success` (success rates, failure classes), :mod:`kdiff.paper`
(the paper's Tables 1 and 2 as typed rows); :mod:`kdiff.sweep` (a package;
figures in :mod:`kdiff.sweep.plots`); :mod:`kdiff.hardware` (serial protocol,
client, IR model, emulator, real-time runner; optional extra ``hardware``);
:mod:`kdiff.plotting`, :mod:`kdiff.animation`, :mod:`kdiff.provenance`
(provenance, atomic writes, CSV), :mod:`kdiff.checkpoint`,
:mod:`kdiff.pytree` (dataclass pytrees), :mod:`kdiff.validate` (input checks
and the float32 ranges), :mod:`kdiff.bench`, :mod:`kdiff.cli`;
:mod:`kdiff.xla_flags` (a measured XLA:CPU flag).
Units: mm, s, rad inside; degrees only at the command line.
"""

from kdiff import xla_flags

xla_flags.apply()  # before any JAX computation: see kdiff/xla_flags.py

from kdiff.config import Config, SimParams, preset  # noqa: E402
from kdiff.scenario import Scenario, make_scenario  # noqa: E402
from kdiff.sim import Metrics, Trajectory, rollout  # noqa: E402

__all__ = [
    "Config",
    "Metrics",
    "Scenario",
    "SimParams",
    "Trajectory",
    "make_scenario",
    "preset",
    "rollout",
]
__version__ = "0.1.0"
