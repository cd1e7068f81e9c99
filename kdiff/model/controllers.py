"""The paper's two fuzzy controllers and the switch between them (Fig. 4).

Section 4.1: a *goal-seeking* controller drives the robot to the target when no
obstacle is sensed; an *obstacle-avoidance* controller takes over as soon as
any of the three distances ``(d_g, d_a, d_d)`` (left, front, right) is below
its sensor's range. Both are Takagi-Sugeno order-0 systems (:mod:`kdiff.model.fuzzy`)
whose two outputs are the wheel speeds ``(vL, vR)`` = the paper's ``(V_G, V_D)``,
in mm/s.

- Goal seeking (the paper does not give its inputs; our choice): inputs the
  heading error ``e = wrap(atan2(yT - y, xT - x) - a)`` in rad and the
  distance to the target ``rho`` in mm (:func:`goal_inputs`, NaN-free at the
  target), 3 x 3 Gaussian sets, 9 rules (:func:`default_goal_params`).
- Obstacle avoidance (inputs fixed by the paper): ``(d_g, d_a, d_d)`` in mm,
  near/medium/far Gaussian sets over each sensor's universe ``[0, R]``, 27
  rules (:func:`default_avoid_params`, :func:`default_avoidance_conclusions`).

Switching (:func:`wheel_speeds`), the ``gate`` option and its gradient
contract: ``"hard"`` is the paper's switch, not differentiable at the
switching surface (the gradient is blind to it); ``"smooth"`` blends the two
with a soft-OR of sigmoids (another forward pass, a gradient across the
switch); ``"straight_through"`` is the hard switch forward, bit for bit, and
the smooth gate's derivative backward (a biased gradient that sees the switch
coming). The details are in :func:`wheel_speeds`.

Continuation (:func:`continuation_sharpness`): a schedule of
``gate_sharpness`` over an optimiser's iterations, from a soft gate (a smooth
cost, a gradient that sees far across the switch) to a sharp one (close to the
hard switch); :func:`with_gate_sharpness` applies one value to a controller.
It only changes ``"smooth"`` and ``"straight_through"`` gates.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.model import fuzzy
from kdiff.model.robot import Pose
from kdiff.pytree import pytree_dataclass, static_field

GATES = ("hard", "smooth", "straight_through")
GOAL = 0  # controller id recorded in trajectories
AVOID = 1


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Both rule bases and the switch.

    Attributes:
        goal: goal-seeking rule base, inputs (heading error rad, distance mm).
        avoid: obstacle-avoidance rule base, inputs (d_g, d_a, d_d) mm.
        gate_sharpness: slope of the smooth gate's sigmoids, per unit of
            relative depth ``(R - d) / R`` (used by ``gate="smooth"``, and by
            ``"straight_through"`` for its derivative only).
        gate: ``"hard"`` (the paper's switch), ``"smooth"`` or
            ``"straight_through"`` (static; see :func:`wheel_speeds`).
        ignore_beyond_target: a reading farther than the target is treated as
            "nothing seen" (static). Our addition: with the paper's literal
            switch (False) a target just in front of an obstacle can never be
            reached, since facing it triggers avoidance.
    """

    goal: fuzzy.FuzzyParams
    avoid: fuzzy.FuzzyParams
    gate_sharpness: float = 40.0
    gate: str = static_field("hard")
    ignore_beyond_target: bool = static_field(True)

    def __post_init__(self):
        if self.gate not in GATES:
            raise ValueError(
                f"ControllerParams.gate must be one of {GATES}, got {self.gate!r}"
            )


def default_goal_params(cruise_mm_s: float = 120.0) -> fuzzy.FuzzyParams:
    """The goal-seeking rule base (9 rules), outputs ``(vL, vR)`` in mm/s.

    Goal seeking (the paper does not give its inputs; our choice):
    inputs: heading error ``e = wrap(atan2(yT - y, xT - x) - a)`` in rad, and the
    distance to the target ``rho`` in mm. Sets: e in {right (-pi/2), ahead (0),
    left (+pi/2)}, width pi/4; rho in {near (0), mid (100), far (300)} mm, widths
    (40, 60, 120) mm. 9 rules. Each rule's conclusion is ``(fwd - turn,
    fwd + turn)``: forward speed grows with distance (0.25, 0.7, 1 of the cruise
    speed) when the target is ahead; the off-axis sets carry a small negative
    forward speed so the blended speed is zero at ``|e| = pi/2`` (like
    ``v ~ cos e``), which prevents orbiting the target; the turn has the sign of
    ``e`` (target on the left: the right wheel is faster).
    """
    half_pi = math.pi / 2
    centers = np.array([[-half_pi, 0.0, half_pi], [0.0, 100.0, 300.0]])
    widths = np.array([[math.pi / 4] * 3, [40.0, 60.0, 120.0]])
    # Rows: heading-error set (right, ahead, left); columns: distance set.
    ahead = np.array([0.25, 0.7, 1.0])
    # Off-axis sets get a small *negative* forward speed, chosen so that the
    # blended forward speed crosses zero at |e| = pi/2 (membership ratio
    # exp(-2) there): the robot never moves tangentially, so it cannot orbit.
    side = -math.exp(-2.0) * ahead
    fwd = np.stack([side, ahead, side])
    turn = np.array([[-0.4, -0.5, -0.5], [0.0, 0.0, 0.0], [0.4, 0.5, 0.5]])
    fwd, turn = cruise_mm_s * fwd.ravel(), cruise_mm_s * turn.ravel()
    conclusions = np.stack([fwd - turn, fwd + turn], axis=-1)
    return fuzzy.FuzzyParams(
        jnp.asarray(centers), jnp.asarray(widths), jnp.asarray(conclusions)
    )


def default_avoidance_conclusions(
    cruise_mm_s: float = 120.0, turn_gain: float = 0.8, tie_turn: float = 0.8
) -> np.ndarray:
    """The 27 avoidance conclusions ``(vL, vR)`` in mm/s, shape (27, 2).

    Rule order is (d_g, d_a, d_d) sets as in :func:`kdiff.model.fuzzy.rule_table`,
    each set in (near, medium, far).

    Obstacle avoidance (inputs fixed by the paper): ``(d_g, d_a, d_d)`` with three
    Gaussian sets each, near/medium/far at ``(0, R/2, R)`` with width ``R/4`` over
    the sensor's universe ``[0, R]`` (R = 50 mm, or 300 mm for the long-range
    front sensor). 27 rules. Each rule's conclusion follows three principles:
    (1) forward speed falls as the front gets closer (far 1, medium 0.35, near
    0 of the cruise speed: it turns on the spot) and, by a factor (1, 0.6, 0),
    as the nearer side gets closer; (2) the robot turns away from the side that is
    closer (closeness near 1, medium 0.5, far 0), proportionally to the
    difference; (3) when both sides are equally close but something is ahead, it
    turns right by default, so a symmetric head-on approach does not deadlock.
    """
    closeness = np.array([1.0, 0.5, 0.0])  # near, medium, far
    front_speed = np.array([0.0, 0.35, 1.0])
    side_speed = np.array([0.0, 0.6, 1.0])
    rows = []
    for g, a, d in fuzzy.rule_table(3, 3):
        # Positive: turn right (left wheel faster), away from a closer left side.
        turn = closeness[g] - closeness[d]
        if g == d:
            turn = tie_turn * closeness[a]
        fwd = front_speed[a] * min(side_speed[g], side_speed[d])
        rows.append((fwd + turn_gain * turn, fwd - turn_gain * turn))
    return cruise_mm_s * np.array(rows)


def default_avoid_params(
    input_ranges_mm: tuple[float, float, float], cruise_mm_s: float = 120.0
) -> fuzzy.FuzzyParams:
    """Avoidance rule base over the universes ``[0, R]`` of each input."""
    ranges = np.asarray(input_ranges_mm, dtype=float)
    centers = np.stack([fuzzy.grid_centers(0.0, r) for r in ranges])
    widths = np.repeat(ranges[:, None] / 4.0, 3, axis=1)
    return fuzzy.FuzzyParams(
        jnp.asarray(centers),
        jnp.asarray(widths),
        jnp.asarray(default_avoidance_conclusions(cruise_mm_s)),
    )


def rescale_avoid_sets(
    avoid: fuzzy.FuzzyParams, old_ranges_mm: jax.Array, new_ranges_mm: jax.Array
) -> fuzzy.FuzzyParams:
    """The avoidance sets moved from the universes ``[0, R_old]`` to ``[0, R_new]``.

    The sets of :func:`default_avoid_params` are linear in each input's range
    (centres ``(0, R/2, R)``, width ``R/4``), so multiplying the centres and
    widths of input ``i`` by ``R_new_i / R_old_i`` turns the default sets of
    the old ranges into those of the new ones, and keeps any other sets at
    the same place relative to their universe. Traceable (a sweep moves the
    ranges inside a batch); exact where a range is unchanged.
    """
    dtype = jnp.result_type(jnp.asarray(avoid.centers).dtype, float)
    ratio = (jnp.asarray(new_ranges_mm) / jnp.asarray(old_ranges_mm)).astype(dtype)
    return dataclasses.replace(
        avoid,
        centers=jnp.asarray(avoid.centers, dtype) * ratio[:, None],
        widths=jnp.asarray(avoid.widths, dtype) * ratio[:, None],
    )


@pytree_dataclass
class Conclusions:
    """Rule conclusions ``(vL, vR)`` in mm/s; None = that rule base is not adapted.

    The unit every optimiser of the paper's section 4.2 works on (online rule,
    full-horizon gradient, GA): a pytree whose None fields are absent leaves,
    so ``jax.grad``, ``optax`` and ``ravel_pytree`` see only the adapted
    rule bases.

    Attributes:
        avoid: obstacle-avoidance conclusions, shape=(27, 2) mm/s, or None.
        goal: goal-seeking conclusions, shape=(9, 2) mm/s, or None.
    """

    avoid: jax.Array | None = None  # shape=(27, 2) mm/s
    goal: jax.Array | None = None  # shape=(9, 2) mm/s

    @classmethod
    def of(
        cls, params: ControllerParams, avoid: bool = True, goal: bool = True
    ) -> Conclusions:
        """The controllers' own conclusions of the rule bases to adapt."""
        if not (avoid or goal):
            raise ValueError("Conclusions.of: adapt at least one of avoid, goal")
        return cls(
            avoid=params.avoid.conclusions if avoid else None,
            goal=params.goal.conclusions if goal else None,
        )

    @property
    def adapted(self) -> tuple[str, ...]:
        """Names of the rule bases present (adapted), in field order."""
        return tuple(
            f.name
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None
        )


def with_conclusions(params: ControllerParams, c: Conclusions) -> ControllerParams:
    """A copy of ``params`` with the conclusions of ``c`` (None keeps them)."""
    if c.avoid is not None:
        params = dataclasses.replace(
            params, avoid=dataclasses.replace(params.avoid, conclusions=c.avoid)
        )
    if c.goal is not None:
        params = dataclasses.replace(
            params, goal=dataclasses.replace(params.goal, conclusions=c.goal)
        )
    return params


def goal_inputs(pose: Pose, target: jax.Array) -> jax.Array:
    """``(heading error rad, distance mm)``, NaN-free at the target itself."""
    dx, dy = target[0] - pose.x_mm, target[1] - pose.y_mm
    sq = dx * dx + dy * dy
    at_target = sq < 1e-18
    # The error is atan2 of the target direction in the robot frame (already
    # wrapped to (-pi, pi]). Double-where keeps atan2 and sqrt away from (0, 0)
    # in both passes.
    c, s = jnp.cos(pose.heading_rad), jnp.sin(pose.heading_rad)
    ahead = jnp.where(at_target, 1.0, c * dx + s * dy)
    left = jnp.where(at_target, 0.0, c * dy - s * dx)
    error = jnp.where(at_target, 0.0, jnp.arctan2(left, ahead))
    dist = jnp.where(at_target, 0.0, jnp.sqrt(jnp.where(at_target, 1.0, sq)))
    return jnp.stack([error, dist])


def gate_weight(
    readings: jax.Array, ranges: jax.Array, params: ControllerParams
) -> jax.Array:
    """Weight of the avoidance controller in [0, 1], shape ().

    Hard: 1 when any reading is strictly below its range (the paper's switch).
    Smooth: soft-OR of ``sigmoid(k ((R - d) / R - 0.1))`` over the inputs.
    Straight-through: the hard value with the smooth one's derivative.
    """
    hard = jnp.any(readings < ranges).astype(readings.dtype)
    if params.gate == "hard":
        return hard
    depth = (ranges - readings) / ranges
    inside = jax.nn.sigmoid(params.gate_sharpness * (depth - 0.1))
    smooth = 1.0 - jnp.prod(1.0 - inside)
    if params.gate == "smooth":
        return smooth
    # (s - stop_gradient(s)) is exactly 0 forward, so w is exactly hard.
    return hard + (smooth - jax.lax.stop_gradient(smooth))


def continuation_sharpness(
    iteration: jax.Array, num_iterations: int, start: float = 5.0, end: float = 200.0
) -> jax.Array:
    """Gate sharpness at ``iteration`` of a continuation, shape ().

    Geometric from ``start`` (iteration 0) to ``end`` (iteration
    ``num_iterations - 1`` and after): ``start (end / start) ** t`` with
    ``t = min(iteration / (num_iterations - 1), 1)``. Traceable in
    ``iteration`` (a jitted optimiser step); apply it with
    :func:`with_gate_sharpness`. The default 40 of :class:`ControllerParams`
    lies inside the default range.
    """
    if not (isinstance(num_iterations, int) and num_iterations >= 1):
        raise ValueError(f"num_iterations must be an int >= 1, got {num_iterations!r}")
    for name, val in (("start", start), ("end", end)):
        if not (float(val) > 0 and math.isfinite(float(val))):
            raise ValueError(f"{name} must be a positive finite number, got {val!r}")
    t = jnp.minimum(jnp.asarray(iteration) / max(num_iterations - 1, 1), 1.0)
    return start * (end / start) ** t


def with_gate_sharpness(params: ControllerParams, sharpness) -> ControllerParams:
    """A copy of ``params`` with the gate's sharpness (traceable)."""
    return dataclasses.replace(params, gate_sharpness=sharpness)


def wheel_speeds(
    pose: Pose,
    target: jax.Array,
    readings: jax.Array,
    ranges: jax.Array,
    params: ControllerParams,
) -> tuple[jax.Array, jax.Array]:
    """Commanded ``(vL, vR)`` and the avoidance weight (1 = avoidance acted).

    The ``gate`` option (``params.gate``) and its gradient contract:

    - ``"hard"``: the paper's switch. Not differentiable at the switching surface:
      the gradient follows whichever controller acted and is blind to the switch.
    - ``"smooth"``: blends the two with a soft-OR of sigmoids of how deep each
      reading is inside its range; the forward pass differs from the paper's, the
      gradient crosses the switch.
    - ``"straight_through"``: the paper's hard switch forward, bit for bit (same
      wheel speeds, same trajectory), and the smooth gate's derivative backward:
      ``w = w_hard + (w_smooth - stop_gradient(w_smooth))``, so ``dw/d readings``
      is the smooth gate's while ``w`` is exactly 0 or 1, and
      ``v = w v_avoid + (1 - w) v_goal``. The gradient is therefore that of the
      hard rollout plus the term ``(v_avoid - v_goal) dw_smooth`` a switch would
      contribute if it were the smooth one: biased (it is not the derivative of
      any rollout), but it sees the switch coming while the paths stay the
      paper's.

    Args:
        pose: robot pose.
        target: (x_mm, y_mm), shape (2,).
        readings: ``(d_g, d_a, d_d)`` in mm, shape (3,).
        ranges: range of each input, shape (3,), mm.
        params: the controllers.

    Returns:
        ``(v, weight)`` with ``v`` shape (2,) in mm/s and ``weight`` shape ().
    """
    goal_in = goal_inputs(pose, target)
    if params.ignore_beyond_target:
        readings = jnp.where(readings < goal_in[1], readings, ranges)
    v_goal, _ = fuzzy.infer(params.goal, goal_in)
    v_avoid, _ = fuzzy.infer(params.avoid, readings)
    w = gate_weight(readings, ranges, params)
    if params.gate == "hard":
        v = jnp.where(w > 0.5, v_avoid, v_goal)
    elif params.gate == "straight_through":
        # w is exactly 0 or 1: 1 * a + 0 * b == a, so v is the hard switch's.
        v = w * v_avoid + (1.0 - w) * v_goal
    else:
        v = w * v_avoid + (1.0 - w) * v_goal
    return v, w
