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
after it, the metrics) is the code path of :func:`kdiff.sim.rollout`: with
``eps = 0`` the trajectory and metrics are identical to it, bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdiff import controllers, fuzzy, gradients, robot, sensors
from kdiff.config import Config
from kdiff.scenario import Scenario

# The termination test is shared with kdiff.sim so that eps = 0 is rollout().
from kdiff.sim import (
    Metrics,
    SimState,
    Trajectory,
    _check,
    _distance_to_target,
    safe_norm,
)

ADAPTABLE = ("avoid", "goal")


class OnlineState(NamedTuple):
    """Scan carry: the rollout state and the conclusions being adapted."""

    sim: SimState
    avoid_conclusions: jax.Array  # shape=(27, 2) for the paper, mm/s
    goal_conclusions: jax.Array  # shape=(9, 2), mm/s


def _with_conclusions(
    params: controllers.ControllerParams, avoid: jax.Array, goal: jax.Array
) -> controllers.ControllerParams:
    return dataclasses.replace(
        params,
        avoid=dataclasses.replace(params.avoid, conclusions=avoid),
        goal=dataclasses.replace(params.goal, conclusions=goal),
    )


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
) -> tuple[Trajectory, Metrics, controllers.ControllerParams]:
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
    params = config.controller
    ranges = sensors.input_ranges(config.sensors)
    start = robot.Pose(scenario.start[0], scenario.start[1], scenario.start[2])
    dtype = scenario.start.dtype
    init = OnlineState(
        sim=SimState(
            pose=start,
            done=jnp.array(False),
            reached=jnp.array(False),
            collided=jnp.array(False),
            steps=jnp.array(0, jnp.int32),
            path_length_mm=jnp.zeros((), dtype),
            min_clearance_mm=jnp.full((), jnp.inf, dtype),
        ),
        avoid_conclusions=params.avoid.conclusions,
        goal_conclusions=params.goal.conclusions,
    )

    def record(state: SimState, ctrl: controllers.ControllerParams, update: bool):
        """Sense, (adapt), command; the same row and flags as sim.rollout."""
        pose = state.pose
        readings = sensors.read_inputs(
            pose, config.sensors, scenario.centers, scenario.sides
        )
        if update:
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
            ctrl = _with_conclusions(ctrl, avoid_c, goal_c)
        v, w = controllers.wheel_speeds(pose, scenario.target, readings, ranges, ctrl)
        vl, vr = robot.command_wheel_speeds(v[0], v[1], config.robot)
        v = jnp.stack([vl, vr])
        gap, reached_now, collided_now = _check(state, pose, scenario, config)
        row = (
            jnp.stack([pose.x_mm, pose.y_mm, pose.heading_rad]),
            v,
            readings,
            w,
            gap,
            ~state.done,
        )
        state = state._replace(
            reached=state.reached | reached_now,
            collided=state.collided | collided_now,
            done=state.done | reached_now | collided_now,
            min_clearance_mm=jnp.where(
                state.done,
                state.min_clearance_mm,
                jnp.minimum(state.min_clearance_mm, gap),
            ),
        )
        return state, row, v, ctrl

    def body(carry: OnlineState, _):
        ctrl = _with_conclusions(
            params, carry.avoid_conclusions, carry.goal_conclusions
        )
        live_before = ~carry.sim.done
        state, row, v, new_ctrl = record(carry.sim, ctrl, update=True)
        moved = robot.step(state.pose, v[0], v[1], config.robot)
        disp = jnp.stack([moved.x_mm - state.pose.x_mm, moved.y_mm - state.pose.y_mm])
        live = ~state.done
        pose = jax.tree_util.tree_map(
            lambda new, old: jnp.where(live, new, old), moved, state.pose
        )
        state = state._replace(
            pose=pose,
            steps=state.steps + live.astype(jnp.int32),
            path_length_mm=state.path_length_mm + jnp.where(live, safe_norm(disp), 0.0),
        )
        # An episode that is over keeps the conclusions it ended with.
        avoid_c = jnp.where(
            live_before, new_ctrl.avoid.conclusions, carry.avoid_conclusions
        )
        goal_c = jnp.where(
            live_before, new_ctrl.goal.conclusions, carry.goal_conclusions
        )
        return OnlineState(state, avoid_c, goal_c), row

    carry, rows = jax.lax.scan(body, init, length=config.sim.max_steps)
    final_ctrl = _with_conclusions(
        params, carry.avoid_conclusions, carry.goal_conclusions
    )
    state, last, _, _ = record(carry.sim, final_ctrl, update=False)
    rows = jax.tree_util.tree_map(
        lambda r, x: jnp.concatenate([r, x[None]], axis=0), rows, last
    )
    rows = rows[:5] + (jnp.arange(config.sim.max_steps + 1) <= state.steps,)
    time_s = state.steps * config.robot.dt_s
    metrics = Metrics(
        path_length_mm=state.path_length_mm,
        reached=state.reached,
        collided=state.collided,
        steps=state.steps,
        time_s=time_s,
        time_to_target_s=jnp.where(state.reached, time_s, jnp.inf),
        min_clearance_mm=state.min_clearance_mm,
        mean_speed_mm_s=state.path_length_mm / jnp.maximum(time_s, config.robot.dt_s),
        final_distance_mm=_distance_to_target(state.pose, scenario.target),
    )
    return Trajectory(*rows), metrics, final_ctrl
