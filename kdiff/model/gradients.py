"""Gradient of the one-step target criterion with respect to the TS conclusions.

Implements eq. (8)-(14) of the paper: the criterion

    J = 1/2 [(x' - xT)^2 + (y' - yT)^2]                                   (8)

evaluated at the pose ``(x', y', a')`` one sample period after the current one,
its derivative with respect to the conclusions of the active zero-order
Takagi-Sugeno rule base, and the online update (9)-(10) (:func:`online_update`).
Three methods are offered by :func:`conclusion_gradients`: ``"autodiff"``
(``jax.grad``), ``"analytic"`` (the complete hand derivative, equal to
autodiff to rounding) and ``"paper"`` (eq. (12) and (14) exactly as printed,
:func:`paper_eq12`, :func:`paper_eq14`).

Model. With normalised firing strengths ``w_i = alpha_i / sum_j alpha_j``
(``(R,)``, held constant: they depend on the sensor inputs at step ``k``, not
on the conclusions) the wheel speeds (mm/s) are ``vL = sum_i w_i cG_i`` (the
paper's ``V_G``) and ``vR = sum_i w_i cD_i`` (``V_D``); the kinematics are the
paper's heading-first update (:func:`kdiff.model.robot.step_paper`, ``T`` the
sample period in s, ``L`` the wheel base in mm, whatever ``robot.integrator``
says). No speed clipping is applied (it would zero the gradient beyond the
limit; see :func:`kdiff.model.robot.command_wheel_speeds`).

Gradient contract: ``J`` is a polynomial in ``cos a'``, ``sin a'`` and the
speeds, so the gradient is smooth and finite everywhere (no masking is
needed; at the target it is exactly zero). The derivation, and why the
paper's (12)-(14) keep only its heading term, is in
:func:`conclusion_gradients`; the reading of the paper's symbols in
:func:`paper_eq12`; every erratum of the paper, each checked against the
derivation, in :data:`ERRATA`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdiff.model.robot import Pose, RobotParams, step_paper

GRADIENT_METHODS = ("autodiff", "analytic", "paper")


class Erratum(NamedTuple):
    """One erratum of the paper, as a printable record."""

    equation: str  # equation number(s), e.g. "(14)"
    printed: str  # what the paper prints
    correct: str  # what it should be
    consequence: str  # what goes wrong if implemented as printed


ERRATA: tuple[Erratum, ...] = (
    Erratum(
        equation="(8)",
        printed="(X_R, Y_R): the robot's current position",
        correct="(X_R, Y_R) = (x', y'), the position after one sample period",
        consequence=(
            "at the current pose J does not depend on the conclusions used at "
            "step k, so every gradient would be zero; the text ('the next sample "
            "step') and (12) need the next pose"
        ),
    ),
    Erratum(
        equation="(10)",
        printed="C_Gi^new = C_Gi^old - eps dJ/dC_Di",
        correct="C_Gi^new = C_Gi^old - eps dJ/dC_Gi",
        consequence=(
            "left conclusions follow the right wheel's gradient; harmless with "
            "the paper's own (12) = (14), but with true gradients both wheels "
            "change alike and the update no longer steers"
        ),
    ),
    Erratum(
        equation="(11), (13)",
        printed="dJ/dC_G = dJ/dX_R dX_R/dV_G dV_G/dC_G + dJ/dY_R dY_R/dV_G dV_G/dC_G",
        correct=(
            "valid only with total dX_R/dV_G = T/2 cos a' + T^2 v/L sin a' "
            "(speed path + heading path dX_R/da' da'/dV_G)"
        ),
        consequence=(
            "the heading path, the only one (12) evaluates, is hidden; read as "
            "partials at fixed heading, (11) gives only the speed term and "
            "cannot yield (12)'s T^2 (V_G + V_D)/(2L)"
        ),
    ),
    Erratum(
        equation="(12), (14)",
        printed=(
            "T^2 (V_G + V_D)/(2L) alpha_i/sum alpha_j "
            "[(X_R - X_T) sin a - (Y_R - Y_T) cos a]"
        ),
        correct=(
            "w_i [T/2 (ex cos a' + ey sin a') +/- T^2 v/L (ex sin a' - ey cos a')]"
        ),
        consequence=(
            "the speed term T/2 (ex cos a' + ey sin a') is dropped although its "
            "coefficient is L/(2T|v|) times larger (5.3 at 100 mm/s, T = 0.05 s, "
            "L = 53 mm); the printed gradient is zero whenever the target lies "
            "on the new heading line"
        ),
    ),
    Erratum(
        equation="(14)",
        printed="same sign of the heading term as (12)",
        correct="dJ/dC_Di = w_i [T/2 (...) - T^2 v/L (ex sin a' - ey cos a')]",
        consequence=(
            "da'/dV_D = -da'/dV_G, so (12) and (14) cannot both be right; with "
            "the counter-clockwise angles of (2)-(7) (left sensor at "
            "alpha_R + pi/6) (12) is right and (14) is wrong; as printed both "
            "wheels change alike, turning a lateral error into a speed change "
            "that never steers"
        ),
    ),
    Erratum(
        equation="(12), (14)",
        printed="sum_{j=0}^r alpha_j; alpha_i (firing) and alpha (heading)",
        correct="sum_{j=1}^r alpha_j over the r rules; heading alpha_R",
        consequence=(
            "off-by-one: alpha_0 names no rule (read as the sum over all "
            "rules); the shared symbol invites confusing firing and heading"
        ),
    ),
    Erratum(
        equation="(2)-(4)",
        printed="d = (Y_i - b) / tan(theta), b = Y_R - tan(theta) X_R",
        correct="d = (X_i - X_R) / cos(theta)",
        consequence=(
            "since Y_i = tan(theta) X_i + b, the printed value is X_i, the "
            "abscissa of the hit point: not a distance, not translation "
            "invariant, possibly negative"
        ),
    ),
    Erratum(
        equation="(4)",
        printed="d_d = (Y_i2 - b_2) / tan(alpha_R - pi/6)",
        correct="d_d = (Y_i3 - b_3) / tan(alpha_R - pi/6) (then fixed as in (2)-(4))",
        consequence=(
            "mixes the front ray's hit with the right ray's slope; b_3 of (7) "
            "is otherwise unused"
        ),
    ),
    Erratum(
        equation="(2)-(7)",
        printed="slope-intercept form with tan(theta), 1/tan(theta)",
        correct="parametric ray (x_R + t cos theta, y_R + t sin theta), range t",
        consequence=(
            "tan is infinite at theta = +-pi/2 (b undefined) and 1/tan is 0/0 "
            "at theta = 0, pi (Y_i - b = 0): every axis-aligned ray, e.g. the "
            "front ray at heading 0"
        ),
    ),
    Erratum(
        equation="(9), (10)",
        printed="superscripts 'mouv' and 'anc'",
        correct="'nouv' (nouveau, new) and 'anc' (ancien, old)",
        consequence="typographical only",
    ),
)


def _as_pose(pose) -> Pose:
    if isinstance(pose, Pose):
        fields = tuple(jnp.asarray(f) for f in pose)
        for name, f in zip(Pose._fields, fields, strict=True):
            if f.shape != ():
                raise ValueError(f"pose.{name} must be a scalar, got shape {f.shape}")
        return Pose(*fields)
    arr = jnp.asarray(pose)
    if arr.shape != (3,):
        raise ValueError(
            f"pose must be a Pose or have shape (3,) = (x_mm, y_mm, heading_rad), "
            f"got shape {arr.shape}"
        )
    return Pose(arr[0], arr[1], arr[2])


def _as_target(target) -> jax.Array:
    arr = jnp.asarray(target)
    if arr.shape != (2,):
        raise ValueError(
            f"target must have shape (2,) = (x_mm, y_mm), got shape {arr.shape}"
        )
    return arr


def _check_rules(**arrays) -> tuple[jax.Array, ...]:
    """Check that every array is 1-D with the same, non-zero length R."""
    out, n_rules, first = [], None, None
    for name, value in arrays.items():
        arr = jnp.asarray(value)
        if arr.ndim != 1 or arr.shape[0] == 0:
            raise ValueError(
                f"{name} must have shape (R,) with R >= 1, got shape {arr.shape}"
            )
        if n_rules is None:
            n_rules, first = arr.shape[0], name
        elif arr.shape[0] != n_rules:
            raise ValueError(
                f"{name} has shape {arr.shape} but {first} has shape ({n_rules},)"
            )
        out.append(arr)
    return tuple(out)


def _check_robot(robot) -> None:
    if not isinstance(robot, RobotParams):
        raise ValueError(f"robot must be a RobotParams, got {type(robot).__name__}")


def _next_pose(pose: Pose, firing, c_left, c_right, robot: RobotParams):
    v_left = jnp.dot(firing, c_left)
    v_right = jnp.dot(firing, c_right)
    return step_paper(pose, v_left, v_right, robot), v_left, v_right


def _cost(pose, target, firing, c_left, c_right, robot):
    nxt, _, _ = _next_pose(pose, firing, c_left, c_right, robot)
    ex = nxt.x_mm - target[0]
    ey = nxt.y_mm - target[1]
    return 0.5 * (ex * ex + ey * ey)


def next_step_cost(
    pose: Pose | Sequence[float] | jax.Array,
    target: Sequence[float] | jax.Array,
    firing: jax.Array,
    c_left: jax.Array,
    c_right: jax.Array,
    robot: RobotParams,
) -> jax.Array:
    """Eq. (8) at the next pose: ``1/2 |(x', y') - target|^2`` in mm^2.

    Args:
        pose: ``(x_mm, y_mm, heading_rad)`` at step k.
        target: ``(x_mm, y_mm)``.
        firing: normalised firing strengths, shape ``(R,)``.
        c_left: conclusions of the left wheel speed ``V_G``, mm/s, ``(R,)``.
        c_right: conclusions of the right wheel speed ``V_D``, mm/s, ``(R,)``.
        robot: ``dt_s`` and ``wheel_base_mm`` are used.

    Returns:
        ``J``, shape ``()``.
    """
    _check_robot(robot)
    pose = _as_pose(pose)
    target = _as_target(target)
    firing, c_left, c_right = _check_rules(
        firing=firing, c_left=c_left, c_right=c_right
    )
    return _cost(pose, target, firing, c_left, c_right, robot)


def paper_eq12(
    x_r_mm: jax.Array,
    y_r_mm: jax.Array,
    alpha_rad: jax.Array,
    x_t_mm: jax.Array,
    y_t_mm: jax.Array,
    v_g_mm_s: jax.Array,
    v_d_mm_s: jax.Array,
    firing: jax.Array,
    dt_s: float,
    wheel_base_mm: float,
) -> jax.Array:
    """Eq. (12) as printed: dJ/dC_G for every rule, shape ``(R,)``.

    ``T^2 (V_G + V_D) / (2L) * firing_i * [(X_R - X_T) sin(alpha)
    - (Y_R - Y_T) cos(alpha)]``, with ``firing_i = alpha_i / sum_j alpha_j``.

    Reading of the symbols (used by ``method="paper"``): ``X_R, Y_R, alpha`` are
    the next pose ``x', y', a'``; ``X_T, Y_T`` the target; ``T`` is
    ``robot.dt_s``; ``L`` is ``robot.wheel_base_mm``; ``V_G, V_D`` are ``vL, vR``;
    ``alpha_i / sum_j alpha_j`` is ``firing[i]`` (sum over all ``R`` rules).
    Why the next pose: (a) the text defines the criterion as the distance "to that
    of the next sample step", and a criterion at the current pose would not depend
    on the conclusions used at step ``k`` (its gradient would be identically
    zero), so ``X_R - X_T`` in (12), which stands for ``dJ/dX_R``, is ``x' - xT``;
    (b) with ``alpha = a'`` the bracket times ``T^2 v / L`` is exactly
    ``ex dx'/da' da'/dvL + ey dy'/da' da'/dvL`` of the heading-first model, i.e. an
    exact term of the true derivative, whereas the current heading ``a`` makes it
    only approximate (``a' - a = T (vR - vL) / L``); (c) ``alpha`` without
    subscript is the heading (``alpha_R`` in eq. (2)-(7)), not a firing strength
    ``alpha_i``.
    """
    sin_a, cos_a = jnp.sin(alpha_rad), jnp.cos(alpha_rad)
    bracket = (x_r_mm - x_t_mm) * sin_a - (y_r_mm - y_t_mm) * cos_a
    return dt_s**2 * (v_g_mm_s + v_d_mm_s) / (2.0 * wheel_base_mm) * firing * bracket


def paper_eq14(
    x_r_mm: jax.Array,
    y_r_mm: jax.Array,
    alpha_rad: jax.Array,
    x_t_mm: jax.Array,
    y_t_mm: jax.Array,
    v_g_mm_s: jax.Array,
    v_d_mm_s: jax.Array,
    firing: jax.Array,
    dt_s: float,
    wheel_base_mm: float,
) -> jax.Array:
    """Eq. (14) as printed: dJ/dC_D, the same expression as eq. (12).

    The correct heading term has the opposite sign (see ``ERRATA``).
    """
    return paper_eq12(
        x_r_mm,
        y_r_mm,
        alpha_rad,
        x_t_mm,
        y_t_mm,
        v_g_mm_s,
        v_d_mm_s,
        firing,
        dt_s,
        wheel_base_mm,
    )


def _analytic(pose, target, firing, c_left, c_right, robot):
    nxt, v_left, v_right = _next_pose(pose, firing, c_left, c_right, robot)
    dt, wheel_base = robot.dt_s, robot.wheel_base_mm
    ex = nxt.x_mm - target[0]
    ey = nxt.y_mm - target[1]
    cos_a, sin_a = jnp.cos(nxt.heading_rad), jnp.sin(nxt.heading_rad)
    v = 0.5 * (v_left + v_right)
    speed_term = 0.5 * dt * (ex * cos_a + ey * sin_a)
    heading_term = dt**2 * v / wheel_base * (ex * sin_a - ey * cos_a)
    return (speed_term + heading_term) * firing, (speed_term - heading_term) * firing


def _paper(pose, target, firing, c_left, c_right, robot):
    nxt, v_left, v_right = _next_pose(pose, firing, c_left, c_right, robot)
    args = (
        nxt.x_mm,
        nxt.y_mm,
        nxt.heading_rad,
        target[0],
        target[1],
        v_left,
        v_right,
        firing,
        robot.dt_s,
        robot.wheel_base_mm,
    )
    return paper_eq12(*args), paper_eq14(*args)


_grad_cost = jax.grad(_cost, argnums=(3, 4))


def conclusion_gradients(
    pose: Pose | Sequence[float] | jax.Array,
    target: Sequence[float] | jax.Array,
    firing: jax.Array,
    c_left: jax.Array,
    c_right: jax.Array,
    robot: RobotParams,
    method: str = "autodiff",
) -> tuple[jax.Array, jax.Array]:
    """Gradient of eq. (8) at the next pose w.r.t. the rule conclusions.

    The kinematics differentiated are the paper's heading-first update, with
    ``v = (vL + vR) / 2``:

        a' = a + T (vR - vL) / L
        x' = x + T v cos a'
        y' = y + T v sin a'

    Derivation. Write ``ex = x' - xT``, ``ey = y' - yT``. Since
    ``da'/dvL = -T/L``, ``da'/dvR = +T/L`` and ``dv/dvL = dv/dvR = 1/2``, the
    total derivatives of the next position are

        dx'/dvL = T/2 cos a' + T^2 v / L sin a'
        dy'/dvL = T/2 sin a' - T^2 v / L cos a'
        dx'/dvR = T/2 cos a' - T^2 v / L sin a'
        dy'/dvR = T/2 sin a' + T^2 v / L cos a'

    (the first term is the path through the speed ``v`` at fixed heading, the
    second the path through the heading ``a'``). With ``dJ/dx' = ex`` and
    ``dJ/dy' = ey``:

        dJ/dvL = T/2 (ex cos a' + ey sin a') + T^2 v / L (ex sin a' - ey cos a')
        dJ/dvR = T/2 (ex cos a' + ey sin a') - T^2 v / L (ex sin a' - ey cos a')
        dJ/dcG_i = w_i dJ/dvL,    dJ/dcD_i = w_i dJ/dvR

    The "speed term" ``T/2 (ex cos a' + ey sin a')`` is the error component
    along the new heading; the "heading term" ``T^2 v / L (ex sin a' - ey cos a')``
    is the lateral error component times the turn rate sensitivity, and enters
    the two wheels with opposite signs. The map is a polynomial in ``cos a'``,
    ``sin a'`` and the speeds, so the gradient is finite everywhere (no masking is
    needed; at the target it is exactly zero).

    Comparison with the paper. The paper prints, for both wheels,

        dJ/dC = T^2 (V_G + V_D) / (2L) alpha_i / sum_{j=0}^r alpha_j
                [(X_R - X_T) sin alpha - (Y_R - Y_T) cos alpha]          (12), (14)

    Since ``T^2 (V_G + V_D) / (2L) = T^2 v / L``, this is exactly the heading term
    of ``dJ/dcG_i`` under the reading of :func:`paper_eq12`, and only that term;
    the errata this implies are in :data:`ERRATA`.

    Args:
        pose: ``(x_mm, y_mm, heading_rad)`` at step k, a ``Pose`` or a
            3-sequence/array.
        target: ``(x_mm, y_mm)``.
        firing: normalised firing strengths of the active rule base,
            ``alpha_i / sum_j alpha_j``, shape ``(R,)``; held constant.
        c_left: conclusions for the left wheel speed ``V_G``, mm/s, ``(R,)``.
        c_right: conclusions for the right wheel speed ``V_D``, mm/s, ``(R,)``.
        robot: ``dt_s`` (T) and ``wheel_base_mm`` (L) are used; the paper's
            heading-first integrator is always used and speeds are not clipped.
        method: ``"autodiff"`` (``jax.grad``), ``"analytic"`` (complete hand
            derivative, equal to autodiff to rounding) or ``"paper"`` (eq. (12)
            and (14) as printed, with the reading of :func:`paper_eq12`; not
            the gradient of J). Static.

    Returns:
        ``(dJ/dc_left, dJ/dc_right)``, each shape ``(R,)``, in mm^2 / (mm/s).

    Raises:
        ValueError: on an unknown method or inconsistent shapes.
    """
    if method not in GRADIENT_METHODS:
        raise ValueError(f"method must be one of {GRADIENT_METHODS}, got {method!r}")
    _check_robot(robot)
    pose = _as_pose(pose)
    target = _as_target(target)
    firing, c_left, c_right = _check_rules(
        firing=firing, c_left=c_left, c_right=c_right
    )
    if method == "autodiff":
        return _grad_cost(pose, target, firing, c_left, c_right, robot)
    if method == "analytic":
        return _analytic(pose, target, firing, c_left, c_right, robot)
    return _paper(pose, target, firing, c_left, c_right, robot)


def online_update(
    c_left: jax.Array,
    c_right: jax.Array,
    grads: tuple[jax.Array, jax.Array],
    eps: float | jax.Array,
    as_printed: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Eq. (9)-(10): one gradient step on the conclusions, ``C <- C - eps dJ/dC``.

    Args:
        c_left: left-wheel conclusions ``C_G``, shape ``(R,)``.
        c_right: right-wheel conclusions ``C_D``, shape ``(R,)``.
        grads: ``(dJ/dc_left, dJ/dc_right)`` as returned by
            ``conclusion_gradients``.
        eps: step size (eq. (1)'s fixed positive parameter), >= 0.
        as_printed: reproduce eq. (10) literally, updating ``C_G`` with
            ``dJ/dC_D`` (a typo for ``dJ/dC_G``). Static.

    Returns:
        ``(new_c_left, new_c_right)``.
    """
    if not isinstance(grads, (tuple, list)) or len(grads) != 2:
        raise ValueError(
            "grads must be a pair (dJ/dc_left, dJ/dc_right), "
            f"got {type(grads).__name__}"
        )
    if isinstance(eps, (int, float)) and eps < 0:
        raise ValueError(f"eps must be >= 0, got {eps!r}")
    c_left, c_right, g_left, g_right = _check_rules(
        c_left=c_left, c_right=c_right, grad_left=grads[0], grad_right=grads[1]
    )
    g_for_left = g_right if as_printed else g_left
    return c_left - eps * g_for_left, c_right - eps * g_right
