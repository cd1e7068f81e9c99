"""Closed-loop rollouts: sensors -> fuzzy controllers -> kinematics, in lax.scan.

One rollout simulates one robot in one scenario for ``config.sim.max_steps``
sample periods (a static budget, so rollouts batch with ``jax.vmap``). At
each step ``k`` the robot at pose ``k`` reads its sensors, the controllers
command wheel speeds (clipped to the robot's limit), and unless the episode is
over the pose is advanced by :func:`kdiff.model.robot.step`. The episode is over
(a *done* mask freezes the state) once the robot is within
``goal_tolerance_mm`` of the target (*reached*) or its body touches an obstacle
(*collided*); otherwise it ends at the budget (*timeout*). Collisions are
checked at the sampled poses; with steps of a few mm against 50 mm squares
this is what the paper's simulation does too. Obstacles are squares or
rectangles, and an arena's walls are four of them (:mod:`kdiff.world.scenario`), so
the sensors see the walls and a body that touches one has collided.

Smoothness: positions are smooth functions of the rule conclusions, start and
target while the same controller acts and no reading crosses a range or a hit
face; the switch, the range clip, ray hit/miss and termination are piecewise.
Gradients exist and are finite everywhere (NaN-free) and follow the branch
taken; use ``gate="smooth"`` (:mod:`kdiff.model.controllers`) where an optimiser needs
a gradient across the switch. Termination is an event: its step index has no
gradient, and the frozen steps after it contribute zero.

Time of impact at arrival (``config.sim.time_of_impact``, default off): the
move that brings the robot inside the tolerance circle counts in
``path_length_mm`` only up to where it crosses the circle (the smaller root
``t`` in [0, 1] of ``|p + t d - target| = tol``). Without it the path length
jumps by up to one step when a change of the conclusions moves the arrival
to the next step; with it both sides of that event give the length up to the
circle, so the path length is continuous there and its gradient includes
``dt``. Only the path length changes: poses, ``steps`` and times stay those
of the sampled poses (the arrival step index still has no gradient).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from kdiff.config import Config
from kdiff.model import controllers, robot, sensors
from kdiff.sim import backprop
from kdiff.sim.backprop import GradientOptions
from kdiff.sim.types import Metrics, SimState, Trajectory
from kdiff.world.geometry import box_clearance, in_contact, safe_norm
from kdiff.world.scenario import Scenario, check_shapes


def clearance(pose: robot.Pose, scenario: Scenario, params: robot.RobotParams):
    """Gap between the robot's body and the nearest obstacle or wall, mm
    (<= 0: contact)."""
    point = jnp.stack([pose.x_mm, pose.y_mm])
    if scenario.heights is None:
        per_box = jax.vmap(box_clearance, in_axes=(None, 0, 0))(
            point, scenario.centers, scenario.sides
        )
    else:
        per_box = jax.vmap(box_clearance, in_axes=(None, 0, 0, 0))(
            point, scenario.centers, scenario.sides, scenario.heights
        )
    return jnp.min(per_box, initial=jnp.inf) - params.radius_mm


def observe(pose: robot.Pose, scenario: Scenario, config: Config):
    """Readings (3,), commanded speeds (2,) and avoidance weight () at a pose."""
    readings = sensors.read_inputs(
        pose, config.sensors, scenario.centers, scenario.sides, scenario.heights
    )
    v, w = _command(pose, scenario, config, readings, config.controller)
    return readings, v, w


def _command(pose, scenario, config, readings, ctrl):
    ranges = sensors.input_ranges(config.sensors)
    v, w = controllers.wheel_speeds(pose, scenario.target, readings, ranges, ctrl)
    vl, vr = robot.command_wheel_speeds(v[0], v[1], config.robot)
    return jnp.stack([vl, vr]), w


def _distance_to_target(pose: robot.Pose, target: jax.Array) -> jax.Array:
    return safe_norm(jnp.stack([pose.x_mm, pose.y_mm]) - target)


def _check(state: SimState, pose, scenario: Scenario, config: Config):
    """Termination flags at ``pose``, for a state not yet done."""
    gap = clearance(pose, scenario, config.robot)
    reached_now = _distance_to_target(pose, scenario.target) <= (
        config.sim.goal_tolerance_mm
    )
    collided_now = in_contact(gap)
    live = ~state.done
    return gap, live & reached_now, live & collided_now


def _arrival_fraction(pose, moved, scenario: Scenario, config: Config) -> jax.Array:
    """Part in [0, 1] of the move ``pose -> moved`` before the tolerance circle.

    1 unless the move starts outside the circle and ends inside it (an arrival,
    decided by the same distance as :func:`_check`); then the smaller root of
    ``a t^2 + 2 b t + c = 0`` with ``a = |d|^2``, ``b = p . d``,
    ``c = |p|^2 - tol^2`` (``p``: start minus target), written
    ``t = c / (-b + sqrt(b^2 - a c))``: no cancellation, and ``b < 0``,
    ``c > 0`` there, so the denominator is positive (guarded all the same).
    Double-where keeps the square root and the division NaN-free on the other
    branch.
    """
    tol = config.sim.goal_tolerance_mm
    p = jnp.stack([pose.x_mm, pose.y_mm]) - scenario.target
    disp = jnp.stack([moved.x_mm - pose.x_mm, moved.y_mm - pose.y_mm])
    a, b = jnp.dot(disp, disp), jnp.dot(p, disp)
    c = jnp.dot(p, p) - tol * tol
    arriving = (_distance_to_target(pose, scenario.target) > tol) & (
        _distance_to_target(moved, scenario.target) <= tol
    )
    disc = jnp.where(arriving, jnp.maximum(b * b - a * c, 0.0), 1.0)
    denom = -b + jnp.sqrt(disc)
    denom = jnp.where(arriving & (denom > 0), denom, 1.0)
    return jnp.where(arriving, jnp.clip(c / denom, 0.0, 1.0), 1.0)


# update(controller_params, pose, readings) -> controller_params
ControllerUpdate = Callable[
    [controllers.ControllerParams, robot.Pose, jax.Array],
    controllers.ControllerParams,
]


def rollout(
    config: Config, scenario: Scenario, gradient: GradientOptions | None = None
) -> tuple[Trajectory, Metrics]:
    """Simulate one robot in one scenario; vmap over either argument to batch.

    ``gradient``: the backward pass's options (:mod:`kdiff.sim.backprop`:
    truncation windows, temporal decay); forward values never change.

    Returns:
        ``(trajectory, metrics)``; see :class:`Trajectory` and :class:`Metrics`.
    """
    trajectory, metrics, _ = adaptive_rollout(config, scenario, None, gradient)
    return trajectory, metrics


def adaptive_rollout(
    config: Config,
    scenario: Scenario,
    update: ControllerUpdate | None,
    gradient: GradientOptions | None = None,
) -> tuple[Trajectory, Metrics, controllers.ControllerParams]:
    """The rollout, with the controller parameters optionally changing online.

    This is the single code path of every simulation in kdiff. At each step,
    after the sensors are read at pose ``k`` and before the wheel speeds are
    commanded, ``update(params, pose, readings)`` may return new controller
    parameters (the paper's online rule, :mod:`kdiff.optim.online`); they command
    the move to pose ``k + 1`` and are carried to the next step. Once the
    episode is over the parameters are frozen. With ``update=None`` the
    parameters are ``config.controller`` throughout (:func:`rollout`).

    The steps are :func:`_initial_state`, then ``max_steps`` times
    :func:`_record` (sense, adapt, command, check) and :func:`_advance` (move),
    then a last :func:`_record` of the final pose and :func:`_finish`.
    ``gradient`` (:mod:`kdiff.sim.backprop`) acts on the pose at the start of
    each step and on the final pose; the online parameters' own carry is
    neither cut nor decayed.

    Returns:
        ``(trajectory, metrics, controller)``: the controller parameters
        reached at the end (``config.controller`` when ``update`` is None).
    """
    check_shapes(scenario)
    gradient = backprop.check(gradient)
    init = _initial_state(scenario)
    steps = config.sim.max_steps

    def backward(state: SimState, final=False) -> SimState:
        pose = backprop.through_step(
            state.pose, state.steps, state.done, gradient, final
        )
        return state._replace(pose=pose)

    if update is None:

        def body(state: SimState, _):
            state = backward(state)
            state, row, v, _ = _record(state, config.controller, config, scenario)
            return _advance(state, v, config, scenario), row

        # unroll=1. Tried 2026-12-24 (paper preset, 260 steps, one process,
        # min of 7 rounds): unroll 2 / 4 made one robot's straight-through
        # value_and_grad 5.0 -> 4.3 / 3.2 ms and its forward 0.80 -> 0.72 /
        # 0.65 ms, bit for bit the same; but the value_and_grad compiled in
        # 4.9 -> 4.9 / 8.5 s, and vmapped over 16 robots its results moved
        # by float rounding (Table 2's K-Adam path) for no gain (9.0 -> 9.9
        # / 8.1 ms). Not adopted: the tests compile many such programs.
        state, rows = jax.lax.scan(body, init, length=steps)
        ctrl = config.controller
    else:

        def body(carry, _):
            state, ctrl = carry
            state = backward(state)
            live_before = ~state.done
            state, row, v, new_ctrl = _record(state, ctrl, config, scenario, update)
            # An episode that is over keeps the parameters it ended with.
            ctrl = jax.tree_util.tree_map(
                lambda new, old: jnp.where(live_before, new, old), new_ctrl, ctrl
            )
            return (_advance(state, v, config, scenario), ctrl), row

        (state, ctrl), rows = jax.lax.scan(
            body, (init, config.controller), length=steps
        )
    state, last, _, _ = _record(backward(state, True), ctrl, config, scenario)
    trajectory, metrics = _finish(state, rows, last, config, scenario)
    return trajectory, metrics, ctrl


def _initial_state(scenario: Scenario) -> SimState:
    """At the start pose, nothing travelled, no clearance seen yet."""
    start = robot.Pose(scenario.start[0], scenario.start[1], scenario.start[2])
    dtype = scenario.start.dtype
    return SimState(
        pose=start,
        done=jnp.array(False),
        reached=jnp.array(False),
        collided=jnp.array(False),
        steps=jnp.array(0, jnp.int32),
        path_length_mm=jnp.zeros((), dtype),
        min_clearance_mm=jnp.full((), jnp.inf, dtype),
    )


def _record(
    state: SimState,
    ctrl,
    config: Config,
    scenario: Scenario,
    update: ControllerUpdate | None = None,
):
    """Sense, adapt (with ``update``), command, check termination at the pose.

    Returns ``(state, row, v, ctrl)``: the flags and clearance updated, the
    trajectory row of pose ``k``, the commanded wheel speeds and the
    parameters that commanded them.
    """
    pose = state.pose
    readings = sensors.read_inputs(
        pose, config.sensors, scenario.centers, scenario.sides, scenario.heights
    )
    if update is not None:
        ctrl = update(ctrl, pose, readings)
    v, w = _command(pose, scenario, config, readings, ctrl)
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


def _advance(
    state: SimState, v: jax.Array, config: Config, scenario: Scenario
) -> SimState:
    """Move by wheel speeds ``v`` (:func:`kdiff.model.robot.step`) unless done."""
    moved = robot.step(state.pose, v[0], v[1], config.robot)
    disp = jnp.stack([moved.x_mm - state.pose.x_mm, moved.y_mm - state.pose.y_mm])
    live = ~state.done
    pose = jax.tree_util.tree_map(
        lambda new, old: jnp.where(live, new, old), moved, state.pose
    )
    length = safe_norm(disp)
    if config.sim.time_of_impact:
        length = length * _arrival_fraction(state.pose, moved, scenario, config)
    return state._replace(
        pose=pose,
        steps=state.steps + live.astype(jnp.int32),
        path_length_mm=state.path_length_mm + jnp.where(live, length, 0.0),
    )


def _finish(
    state: SimState, rows, last, config: Config, scenario: Scenario
) -> tuple[Trajectory, Metrics]:
    """The trajectory (the scanned rows and the final pose's) and the metrics."""
    steps = config.sim.max_steps
    rows = jax.tree_util.tree_map(
        lambda r, x: jnp.concatenate([r, x[None]], axis=0), rows, last
    )
    rows = rows[:5] + (jnp.arange(steps + 1) <= state.steps,)
    trajectory = Trajectory(*rows)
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
    return trajectory, metrics


def clearance_deficit(trajectory: Trajectory, margin_mm) -> jax.Array:
    """``sum_k relu(margin_mm - clearance_k)^2`` (mm^2) over the visited rows.

    The collision hinge of :func:`kdiff.optim.objective.episode_cost`; rows
    after termination repeat the frozen pose and are not counted. Shape
    (): the trajectory's batch axes, if any, stay. The kernel accumulates
    the same sum in its carry (:func:`kdiff.sim.kernel.rollout`'s
    ``clearance_margin_mm``), to float summation order.
    """
    deficit = jax.nn.relu(margin_mm - trajectory.clearance_mm)
    return jnp.sum(jnp.where(trajectory.valid, deficit * deficit, 0.0), axis=-1)


def metrics_only(config: Config, scenario: Scenario) -> Metrics:
    """Like :func:`rollout` but returns only the metrics (cheaper to batch)."""
    return rollout(config, scenario)[1]
