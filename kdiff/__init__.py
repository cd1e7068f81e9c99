"""kdiff: a differentiable JAX simulator of the Khepera II fuzzy navigation paper.

Quick start::

    import kdiff
    cfg = kdiff.preset("paper")
    sc = kdiff.make_scenario(start=(0, 0), target=(300, 400), obstacles=[(100, 100)])
    traj, metrics = kdiff.rollout(cfg, sc)

Modules: :mod:`kdiff.robot` (kinematics), :mod:`kdiff.sensors` (IR rays),
:mod:`kdiff.fuzzy` (Takagi-Sugeno inference), :mod:`kdiff.controllers` (goal
seeking, obstacle avoidance, switching), :mod:`kdiff.scenario`,
:mod:`kdiff.config` (presets), :mod:`kdiff.sim` (rollouts).
Units: mm, s, rad inside; degrees only at the command line.
"""

from kdiff.config import Config, SimParams, preset
from kdiff.scenario import Scenario, make_scenario
from kdiff.sim import Metrics, Trajectory, rollout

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
