"""Khepera II differential-drive kinematics.

Implements the discrete-time unicycle update that eq. (12)-(14) of the paper
differentiate: with sample period ``T``, wheel base ``L`` and wheel speeds
``vL`` (left, the paper's ``V_G``) and ``vR`` (right, ``V_D``),

    a' = a + T (vR - vL) / L
    x' = x + T (vL + vR) / 2 cos a'
    y' = y + T (vL + vR) / 2 sin a'

i.e. the heading is updated first and the robot then moves straight along the
*new* heading (``integrator="paper"``, the default). ``integrator="arc"`` is the
exact solution for constant wheel speeds over one period: the robot moves on a
circular arc, whose chord has length ``T v sinc(dθ / 2)`` and direction
``a + dθ / 2``. The sinc form is NaN-free (value and gradient) at ``vL == vR``.

Units: millimetres, seconds, radians. Khepera II values (K-Team user manual):
70 mm body diameter, 53 mm between the wheels, wheel speed up to about
1000 mm/s, commanded in units of 8 mm/s on the real robot.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdiff.pytree import pytree_dataclass, static_field

INTEGRATORS = ("paper", "arc")


class Pose(NamedTuple):
    """Planar robot pose. Each field has shape ``()`` (or a batch shape)."""

    x_mm: jax.Array
    y_mm: jax.Array
    heading_rad: jax.Array


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class RobotParams:
    """Physical parameters of the robot (a pytree; numeric fields are leaves).

    Attributes:
        wheel_base_mm: distance between the wheels, the paper's ``L``
            (53 mm on the Khepera II).
        radius_mm: body radius used for collisions and sensor mounting. 0 makes
            the robot the paper's particle (section 4); 35 mm is the Khepera II.
        dt_s: sample period ``T`` of the controller and the integrator. The
            paper does not state it; 0.05 s (20 Hz) is our default.
        max_wheel_speed_mm_s: commanded wheel speeds are clipped to
            ``[-max, max]`` (about 1000 mm/s on the Khepera II).
        speed_quantum_mm_s: resolution of the real robot's speed command
            (8 mm/s). Only applied when ``quantize`` is True.
        integrator: ``"paper"`` (heading first, eq. 12's model) or ``"arc"``
            (exact constant-speed arc). Static.
        quantize: round commanded speeds to ``speed_quantum_mm_s`` as the real
            robot does. Rounding has zero gradient almost everywhere, so it is
            off by default and meant for realism checks only. Static.
    """

    wheel_base_mm: float = 53.0
    radius_mm: float = 0.0
    dt_s: float = 0.05
    max_wheel_speed_mm_s: float = 1000.0
    speed_quantum_mm_s: float = 8.0
    integrator: str = static_field("paper")
    quantize: bool = static_field(False)

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(
                f"RobotParams.integrator must be one of {INTEGRATORS}, "
                f"got {self.integrator!r}"
            )


def command_wheel_speeds(
    v_left: jax.Array, v_right: jax.Array, robot: RobotParams
) -> tuple[jax.Array, jax.Array]:
    """Apply the robot's speed limit (and optional quantisation) to commands.

    Clipping is not smooth at the limit: its gradient is zero beyond it.
    """
    vmax = robot.max_wheel_speed_mm_s
    v_left = jnp.clip(v_left, -vmax, vmax)
    v_right = jnp.clip(v_right, -vmax, vmax)
    if robot.quantize:
        q = robot.speed_quantum_mm_s
        v_left = jnp.round(v_left / q) * q
        v_right = jnp.round(v_right / q) * q
    return v_left, v_right


def step_paper(
    pose: Pose, v_left: jax.Array, v_right: jax.Array, robot: RobotParams
) -> Pose:
    """The paper's update: heading first, then a straight move along it."""
    dt, wheel_base = robot.dt_s, robot.wheel_base_mm
    heading = pose.heading_rad + dt * (v_right - v_left) / wheel_base
    v = 0.5 * (v_left + v_right)
    return Pose(
        pose.x_mm + dt * v * jnp.cos(heading),
        pose.y_mm + dt * v * jnp.sin(heading),
        heading,
    )


def step_arc(
    pose: Pose, v_left: jax.Array, v_right: jax.Array, robot: RobotParams
) -> Pose:
    """Exact integration of constant wheel speeds over one period (an arc)."""
    dt, wheel_base = robot.dt_s, robot.wheel_base_mm
    dtheta = dt * (v_right - v_left) / wheel_base
    # jnp.sinc is sin(pi x)/(pi x) with a correct derivative at x = 0.
    chord = dt * 0.5 * (v_left + v_right) * jnp.sinc(dtheta / (2.0 * jnp.pi))
    mid = pose.heading_rad + 0.5 * dtheta
    return Pose(
        pose.x_mm + chord * jnp.cos(mid),
        pose.y_mm + chord * jnp.sin(mid),
        pose.heading_rad + dtheta,
    )


def step(pose: Pose, v_left: jax.Array, v_right: jax.Array, robot: RobotParams) -> Pose:
    """Advance one sample period with the robot's integrator (no clipping)."""
    if robot.integrator == "arc":
        return step_arc(pose, v_left, v_right, robot)
    return step_paper(pose, v_left, v_right, robot)


def wrap_angle(angle_rad: jax.Array) -> jax.Array:
    """Wrap to ``[-pi, pi)``; derivative 1 everywhere except at the cut."""
    return jnp.remainder(angle_rad + jnp.pi, 2.0 * jnp.pi) - jnp.pi
