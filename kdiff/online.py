"""Online gradient adaptation of the rule conclusions during a rollout.

Implements the paper's online rule, eq. (8)-(10) of section 4.2, in closed
loop: at every sample period ``k`` the robot reads its sensors, the rule bases
fire, the conclusions are moved one gradient step

    C <- C - eps dJ/dC,    J = 1/2 |(x_{k+1}, y_{k+1}) - target|^2     (8)-(10)

and the *updated* conclusions command the wheel speeds that take the robot to
pose ``k + 1``. The gradient is :func:`kdiff.gradients.conclusion_gradients`
(``method`` = ``"autodiff"``, ``"analytic"`` or ``"paper"``, eq. (12)/(14) as
printed), so it uses the paper's heading-first kinematics and ignores the
speed clip, whatever ``config.robot`` integrates with.

Only the controller that acts is adapted: both rule bases are treated as one
joint rule base whose normalised strengths are ``w * firing_avoid`` and
``(1 - w) * firing_goal`` (``w`` the avoidance weight of
:func:`kdiff.controllers.gate_weight`), which sum to one and reproduce the
commanded speed exactly. With the hard gate ``w`` is 0 or 1, so the inactive
controller's gradient is exactly zero; with the smooth gate each controller
is adapted in proportion to its share. ``adapt`` restricts the update to
``"avoid"``, ``"goal"`` or both.

Everything else (sensors, switch, speed clip, termination, the frozen state
after it, the metrics) is the code path of :func:`kdiff.sim.rollout`: the
update runs inside :func:`kdiff.sim.adaptive_rollout`, so with ``eps = 0`` the
trajectory and metrics are identical to a plain rollout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kdiff import controllers, fuzzy, gradients, robot, sensors, sim
from kdiff.config import Config
from kdiff.scenario import Scenario

ADAPTABLE = ("avoid", "goal")


def _check_adapt(adapt) -> tuple[str, ...]:
    if isinstance(adapt, str):
        adapt = (adapt,)
    adapt = tuple(adapt)
    bad = [a for a in adapt if a not in ADAPTABLE]
    if bad:
        raise ValueError(f"adapt must be a subset of {ADAPTABLE}, got {adapt!r}")
    return adapt


def adapted_conclusions(
    pose: robot.Pose,
    target: jax.Array,
    readings: jax.Array,
    ranges: jax.Array,
    params: controllers.ControllerParams,
    robot_params: robot.RobotParams,
    eps: jax.Array,
    method: str = "autodiff",
    adapt: tuple[str, ...] = ADAPTABLE,
    as_printed: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """One application of eq. (9)-(10) at a pose: the updated conclusions.

    Args:
        pose: robot pose at step k.
        target: ``(x_mm, y_mm)``, shape (2,).
        readings: raw controller inputs ``(d_g, d_a, d_d)`` in mm, shape (3,).
        ranges: range of each input, mm, shape (3,).
        params: both controllers, with the current conclusions.
        robot_params: ``dt_s`` and ``wheel_base_mm`` enter the gradient.
        eps: step size, >= 0, in (mm/s) / (mm^2 / (mm/s)) = 1/s^2.
        method: ``"autodiff"``, ``"analytic"`` or ``"paper"`` (static).
        adapt: which controllers may change (static).
        as_printed: use eq. (10) literally, ``C_G`` updated with ``dJ/dC_D``.

    Returns:
        ``(avoid_conclusions, goal_conclusions)``, shapes ``(R_avoid, 2)`` and
        ``(R_goal, 2)``.
    """
    goal_in = controllers.goal_inputs(pose, target)
    if params.ignore_beyond_target:
        readings = jnp.where(readings < goal_in[1], readings, ranges)
    f_goal = fuzzy.firing_strengths(params.goal, goal_in)
    f_avoid = fuzzy.firing_strengths(params.avoid, readings)
    w = controllers.gate_weight(readings, ranges, params)
    n_avoid = params.avoid.num_rules
    firing = jnp.concatenate([w * f_avoid, (1.0 - w) * f_goal])
    c = jnp.concatenate([params.avoid.conclusions, params.goal.conclusions])
    g_left, g_right = gradients.conclusion_gradients(
        pose, target, firing, c[:, 0], c[:, 1], robot_params, method
    )
    mask = jnp.concatenate(
        [
            jnp.full(n_avoid, float("avoid" in adapt), c.dtype),
            jnp.full(params.goal.num_rules, float("goal" in adapt), c.dtype),
        ]
    )
    new_left, new_right = gradients.online_update(
        c[:, 0], c[:, 1], (g_left * mask, g_right * mask), eps, as_printed
    )
    new = jnp.stack([new_left, new_right], axis=-1)
    return new[:n_avoid], new[n_avoid:]


def online_rollout(
    config: Config,
    scenario: Scenario,
    eps: float | jax.Array,
    method: str = "autodiff",
    adapt: tuple[str, ...] | str = ADAPTABLE,
    as_printed: bool = False,
) -> tuple[sim.Trajectory, sim.Metrics, controllers.ControllerParams]:
    """A rollout in which the acting controller's conclusions adapt online.

    Args:
        config: the configuration; its conclusions are the starting point.
        scenario: one scenario (vmap to batch).
        eps: gradient step of eq. (9)-(10), >= 0 (traced: vmap over it).
        method: gradient used in the update, see
            :func:`kdiff.gradients.conclusion_gradients` (static).
        adapt: controllers whose conclusions are updated (static).
        as_printed: eq. (10) literally (static).

    Returns:
        ``(trajectory, metrics, controller)``: as :func:`kdiff.sim.rollout`,
        plus the controllers with the conclusions reached at the end (frozen
        once the episode is over). ``trajectory.wheel_speeds`` are the speeds
        commanded by the updated conclusions.
    """
    if method not in gradients.METHODS:
        raise ValueError(f"method must be one of {gradients.METHODS}, got {method!r}")
    adapt = _check_adapt(adapt)
    if isinstance(eps, int | float) and not eps >= 0:
        raise ValueError(f"eps must be >= 0, got {eps!r}")
    ranges = sensors.input_ranges(config.sensors)

    def update(ctrl, pose, readings):
        avoid_c, goal_c = adapted_conclusions(
            pose,
            scenario.target,
            readings,
            ranges,
            ctrl,
            config.robot,
            eps,
            method,
            adapt,
            as_printed,
        )
        return controllers.with_conclusions(
            ctrl, controllers.Conclusions(avoid_c, goal_c)
        )

    return sim.adaptive_rollout(config, scenario, update)
