"""Batch-minor rollout kernel: the fast path of :func:`kdiff.sim.rollout_batch`.

:func:`kdiff.sim.rollout` is the readable single-instance model and the test
oracle; ``jax.vmap`` of it stores a batch as ``(B, rays, boxes)`` arrays
whose tiny minor axes XLA:CPU sweeps in dozens of short fused loops per step.
This module computes the same step (sensors, eq. (2)-(7) corrected; the two TS
controllers, eq. (8)-(11); the switch; the kinematics, eq. (12)-(14)) on a
structure of arrays: every quantity is one ``(B,)`` array, the rays, rules
and fuzzy sets are unrolled Python loops over static sizes, and the boxes are
one ``(N, B)`` axis reduced over (:mod:`kdiff.sim.kernel_geometry`), so one step
is a few long elementwise loops over the batch.

What differs from the reference (same model, same units, mm, s, rad):

- the rule base is contracted input by input and normalised once, and
  :func:`_rule_sum`'s custom VJP returns the conclusion table's cotangent
  stacked (eq. (10)-(11)): results agree to rounding, not bitwise
  (tests/sim/test_batched.py states the bounds);
- the heading's cos/sin are carried to the next step, and the kinematic
  update is split across the scan's iterations (:func:`_turn`, then
  :func:`_move`): the same metrics and poses bit for bit;
- reverse mode runs :mod:`kdiff.sim.kernel_adjoint`'s hand-written reverse
  scan (:data:`BACKWARD`; gradients in the starts and the rule tables, with
  the config's own memberships, of the metrics and of the clearance deficit
  that ``clearance_margin_mm`` accumulates in the carry, the optimisers'
  collision hinge), or autodiff of the scan body checkpointed to store
  :data:`SAVED` (where rows are recorded);
- a batch runs padded to an odd number of cache lines (:func:`padded_size`);
- conclusions and memberships may be per robot (a population of whole
  controllers, :mod:`kdiff.sim.learnable`), batch last; more than 3 sets per
  input take their reverse pass from a stacked form (:func:`_fuzzy_fine`).

Smoothness and NaN-freedom are the reference's (the same double-``where``
guards); the backward options of :mod:`kdiff.sim.backprop` act on the pose
right after :func:`_move`, where the reference's step starts.
:func:`supports` names the configurations implemented here;
:func:`kdiff.sim.rollout_batch` falls back to ``jit(vmap(sim.rollout))`` for
the others, so a new option cannot silently diverge. Why each difference,
with its measurements: docs/performance_modules.md.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name as _cn

from kdiff.config import with_conclusions
from kdiff.model import fuzzy
from kdiff.model.controllers import Conclusions
from kdiff.sim import backprop, fastmath
from kdiff.sim import kernel_adjoint as _adjoint
from kdiff.sim.kernel_geometry import Rays as _Rays
from kdiff.sim.kernel_geometry import Scene as _Scene
from kdiff.sim.kernel_geometry import clearance as _clearance
from kdiff.sim.kernel_geometry import distance as _distance
from kdiff.sim.kernel_geometry import ray_hit as _ray_hit
from kdiff.sim.kernel_geometry import rays as _rays
from kdiff.sim.kernel_geometry import scene as _scene
from kdiff.sim.kernel_geometry import target_terms as _target_terms
from kdiff.sim.types import Metrics, Trajectory
from kdiff.world.scenario import check_batch

# What autodiff's reverse mode keeps per step of the checkpointed scan body
# besides the carry (jax.checkpoint_policies.save_only_these_names): the
# values named with jax.ad_checkpoint.checkpoint_name that cost the most to
# recompute. "ray": each ray's reading; "ray_jvp": the coefficients of
# ray_hit's JVP rule (so the slab test is not re-run); "trig": the heading's
# cos/sin and the goal controller's atan2 (libm calls); "mu": the
# memberships' exp. Everything else (cheap arithmetic) is recomputed; this
# cuts value_and_grad's cost from about 5.4 to 3.8 forwards (paper), 8 to 4
# (khepera). The backward pass still recomputes the exp of "mu" and the
# cos/sin of "trig" (jnp's JVP rules use unnamed values of their own);
# custom JVPs that avoid that, and dropping "mu", were tried and were slower:
# see docs/performance_modules.md.
SAVED = ("ray", "ray_jvp", "trig", "mu")

# How rollout's reverse mode runs: "adjoint" (kdiff.sim.kernel_adjoint's
# hand-written reverse scan; value_and_grad / forward at batch 4096, 260
# steps, measured in one process: paper 6.3 -> 3.2, khepera 7.4 -> 3.2) or
# "autodiff" (jax.checkpoint of the scan body, saving SAVED; still what
# record=True, GradientOptions and gradients in the scene or the config's
# numbers run; the optimisers' cost records no rows since its collision
# hinge is a carry field, clearance_margin_mm, so it gets the adjoint). The
# default of rollout(backward=None); docs/performance_modules.md, Adjoint.
BACKWARDS = ("autodiff", "adjoint")
BACKWARD = "adjoint"

# Sets per input up to which the rule base is unrolled set by set (the
# paper's 3: fastest); finer partitions are stacked arrays (_fuzzy_stacked).
UNROLLED_SETS = 3

# Option values this kernel implements. A field not listed here (an option
# added after this kernel was written) makes supports() False, so the entry
# point falls back to the reference until the kernel learns it.
_SUPPORTED_META = {
    "robot": {"integrator": ("paper",), "quantize": (False, True)},
    "controller": {
        "gate": ("hard", "smooth", "straight_through"),
        "ignore_beyond_target": (False, True),
    },
    "sim": {"max_steps": None, "time_of_impact": (False, True)},
    "sensors": {"name": None, "groups": None},
}
_KNOWN_DATA = {
    "robot": {
        "wheel_base_mm",
        "radius_mm",
        "dt_s",
        "max_wheel_speed_mm_s",
        "speed_quantum_mm_s",
    },
    "controller": {"goal", "avoid", "gate_sharpness"},
    "sim": {"goal_tolerance_mm"},
    "sensors": {"angles_rad", "ranges_mm", "mount_radius_mm", "beam_offsets_rad"},
}
_KNOWN_CONFIG = {"robot", "sensors", "controller", "sim", "preset", "sensor"}


def supports(config) -> bool:
    """True when this kernel implements every option of ``config``.

    Unknown fields (options added to the config classes later) count as
    unsupported: the batched entry points then use the reference. Any
    number of Gaussian sets per input is implemented, and so are
    memberships per robot (:func:`rollout`'s ``avoid_sets``/``goal_sets``).
    """
    if {f.name for f in dataclasses.fields(config)} != _KNOWN_CONFIG:
        return False
    for part, metas in _SUPPORTED_META.items():
        obj = getattr(config, part)
        names = {f.name for f in dataclasses.fields(obj)}
        if names != set(metas) | _KNOWN_DATA[part]:
            return False
        for name, allowed in metas.items():
            if allowed is not None and getattr(obj, name) not in allowed:
                return False
    goal, avoid = config.controller.goal, config.controller.avoid
    return np.shape(goal.centers)[0] == 2 and np.shape(avoid.centers)[0] == 3


class Carry(NamedTuple):
    """Scan carry; every field has shape (B,).

    Between two scan iterations the robot has turned but not yet moved: the
    heading (and its cos/sin) is the new one, and the move along it,
    ``pending_mm`` (applied where ``moving``), is made at the start of the
    next iteration by :func:`_move` (see :func:`_turn` for why).
    """

    x_mm: jax.Array
    y_mm: jax.Array
    heading_rad: jax.Array
    cos_heading: jax.Array
    sin_heading: jax.Array
    done: jax.Array
    reached: jax.Array
    collided: jax.Array
    steps: jax.Array  # int32
    path_length_mm: jax.Array
    min_clearance_mm: jax.Array
    pending_mm: jax.Array  # dt x speed of the move still to make
    moving: jax.Array  # bool: the robot was running when it turned
    # sum of relu(margin - clearance)^2 over the rows sensed while running
    # (mm^2), where rollout's clearance_margin_mm is given; else None
    deficit_mm2: jax.Array | None = None


def _fuzzy(centers, widths, conclusions, inputs):
    """TS order-0 outputs ``[y_0, y_1]`` for inputs given as (B,) arrays.

    ``centers``/``widths`` (n_inputs, n_sets) (shared) or (n_inputs, n_sets,
    B) (per robot, batch last); ``conclusions`` is the rule table, shape
    (n_rules, n_outputs) (shared) or (n_rules, n_outputs, B) (per robot).
    Same memberships as :func:`kdiff.model.fuzzy.firing_strengths` (each
    input scaled by its largest). More than :data:`UNROLLED_SETS` sets per
    input: :func:`_fuzzy_fine`.
    """
    if centers.shape[1] > UNROLLED_SETS:
        return _fuzzy_fine(centers, widths, conclusions, inputs)
    return _fuzzy_unrolled(centers, widths, conclusions, inputs)


def _fuzzy_unrolled(centers, widths, conclusions, inputs):
    n_inputs, n_sets = centers.shape[:2]
    mus = []
    for k in range(n_inputs):
        logs = []
        for s in range(n_sets):
            z = (inputs[k] - centers[k, s]) / widths[k, s]
            logs.append(-0.5 * z * z)
        top = logs[0]
        for v in logs[1:]:
            top = jnp.maximum(top, v)
        top = jax.lax.stop_gradient(top)
        mus.append(tuple(_cn(jnp.exp(v - top), "mu") for v in logs))
    denom = None
    for k in range(n_inputs):
        total = mus[k][0]
        for v in mus[k][1:]:
            total = total + v
        denom = total if denom is None else denom * total
    return [y / denom for y in _rule_sum(tuple(mus), conclusions)]


def _fuzzy_stacked(centers, widths, conclusions, inputs):
    """:func:`_fuzzy` with each input's sets as one (n_sets, B) array.

    The rule strengths are one (n_rules, B) outer product and the outputs
    one contraction with the table: the reverse pass of a finer partition
    (:func:`_fuzzy_fine`).
    """
    mus, denom = [], None
    for k in range(centers.shape[0]):
        c, w = centers[k], widths[k]  # (n_sets,) or (n_sets, B)
        if c.ndim == 1:
            c, w = c[:, None], w[:, None]
        z = (inputs[k][None, :] - c) / w
        log = -0.5 * z * z
        mu = _cn(jnp.exp(log - jax.lax.stop_gradient(jnp.max(log, axis=0))), "mu")
        mus.append(mu)
        total = jnp.sum(mu, axis=0)
        denom = total if denom is None else denom * total
    alpha = mus[0]
    for mu in mus[1:]:  # itertools.product order, as fuzzy.rule_table
        alpha = (alpha[:, None, :] * mu[None, :, :]).reshape(-1, mu.shape[-1])
    if conclusions.ndim == 2:
        y = jnp.einsum("ro,rb->ob", conclusions, alpha)
    else:
        y = jnp.einsum("rob,rb->ob", conclusions, alpha)
    return [y[o] / denom for o in range(y.shape[0])]


@jax.custom_vjp
def _fuzzy_fine(centers, widths, conclusions, inputs):
    """A finer partition's rule base: the unrolled forward (fastest), the
    reverse pass of :func:`_fuzzy_stacked` (the unrolled one's took a minute
    to compile at 5 sets, 125 rules; this one seconds). Reverse mode only
    (``jax.jvp`` does not go through it); gradients to float rounding."""
    return _fuzzy_unrolled(centers, widths, conclusions, inputs)


def _fuzzy_fine_fwd(centers, widths, conclusions, inputs):
    out = _fuzzy_unrolled(centers, widths, conclusions, inputs)
    return out, (centers, widths, conclusions, inputs)


def _fuzzy_fine_bwd(res, cts):
    _, pullback = jax.vjp(_fuzzy_stacked, *res)
    return pullback(list(cts))


_fuzzy_fine.defvjp(_fuzzy_fine_fwd, _fuzzy_fine_bwd)


def _contract(mus, table):
    """``[sum_i prod_k mu_{k, s_k(i)} table[i, o] for o]``, input by input.

    Rules are in itertools.product order, so the last input is contracted
    first; the 3x3 memberships are shared by every output.
    """
    n_sets = len(mus[0])
    outputs = []
    for o in range(table.shape[1]):
        row = [table[i, o] for i in range(table.shape[0])]
        for k in reversed(range(len(mus))):
            row = [
                _sum_sets(mus[k], row[j * n_sets : (j + 1) * n_sets])
                for j in range(len(row) // n_sets)
            ]
        outputs.append(row[0])
    return outputs


@jax.custom_vjp
def _rule_sum(mus, table):
    """:func:`_contract`, with a reverse rule that keeps the table whole.

    Autodiff of the unrolled contraction gives each of the table's
    ``n_rules * n_outputs`` entries its own cotangent, which the rollout's
    ``lax.scan`` then accumulates in as many separate loops per step (54 for
    the avoidance table). This rule returns the table's cotangent as one
    stacked array, ``firing strength x output cotangent`` (eq. (10)-(11):
    ``dy_o / dc_io`` is rule i's strength over the normaliser, which the
    caller divides by): the same values as plain autodiff's, up to float
    summation order.
    """
    return _contract(mus, table)


def _rule_sum_fwd(mus, table):
    return _contract(mus, table), (mus, table)


def _rule_sum_bwd(res, cts):
    mus, table = res
    strengths = []
    for sets in fuzzy.rule_table(len(mus), len(mus[0])):  # rule i's sets
        alpha = mus[0][sets[0]]
        for k in range(1, len(mus)):
            alpha = alpha * mus[k][sets[k]]
        strengths.append(alpha)
    ct_table = jnp.stack(strengths)[:, None] * jnp.stack(cts)[None]
    if table.ndim == 2:  # shared conclusions: sum over the batch
        ct_table = jnp.sum(ct_table, axis=-1)
    _, pullback = jax.vjp(lambda m: _contract(m, table), mus)
    (ct_mus,) = pullback(list(cts))
    return ct_mus, ct_table.astype(table.dtype)


_rule_sum.defvjp(_rule_sum_fwd, _rule_sum_bwd)


def _sum_sets(mu, values):
    acc = mu[0] * values[0]
    for m, v in zip(mu[1:], values[1:], strict=True):
        acc = acc + m * v
    return acc


def _exact_cos_sin(x):
    return jnp.cos(x), jnp.sin(x)


def _approx_cos_sin(x):
    s, c = fastmath.sincos(x)
    return c, s


class _Kernel(NamedTuple):
    """Everything one step needs besides the carry (closed over by the scan)."""

    config: object
    scene: _Scene
    rays: _Rays
    avoid: jax.Array  # (27, 2) shared, or (27, 2, B) per robot
    goal: jax.Array  # (9, 2) or (9, 2, B)
    avoid_sets: tuple  # (centers, widths), each (3, n_sets) or (3, n_sets, B)
    goal_sets: tuple  # (centers, widths), each (2, n_sets) or (2, n_sets, B)
    dtype: object
    cos_sin: object  # heading -> (cos, sin): jnp, or kdiff.sim.fastmath
    atan2: object
    margin_mm: jax.Array | None = None  # the clearance deficit's margin, or None


def _read(k: _Kernel, x, y, c, s):
    """The controller's obstacle inputs (sensors.read_inputs), each (B,)."""
    rays, raw = k.rays, []
    for r in range(rays.ranges.shape[0]):
        ox = x + rays.mount_mm * (c * rays.cm[r] - s * rays.sm[r])
        oy = y + rays.mount_mm * (s * rays.cm[r] + c * rays.sm[r])
        dx = c * rays.cd[r] - s * rays.sd[r]
        dy = s * rays.cd[r] + c * rays.sd[r]
        raw.append(
            _cn(jnp.minimum(_ray_hit(k.scene, ox, oy, dx, dy), rays.ranges[r]), "ray")
        )
    if rays.groups is None:
        return raw
    inputs = []
    for g, members in enumerate(rays.groups):
        acc = jnp.full_like(x, jnp.inf)
        for r in members:
            reading = jnp.where(raw[r] < rays.ranges[r], raw[r], rays.in_ranges[g])
            acc = jnp.minimum(acc, reading)
        inputs.append(acc)
    return inputs


def _goal_inputs(k: _Kernel, carry: Carry):
    """Heading error (rad) and distance (mm) to the target, eq. (8)-(9)."""
    x, y, c, s = carry.x_mm, carry.y_mm, carry.cos_heading, carry.sin_heading
    dx, dy, sq, root = _target_terms(k.scene, x, y)
    at_target = sq < 1e-18
    ahead = jnp.where(at_target, 1.0, c * dx + s * dy)
    left = jnp.where(at_target, 0.0, c * dy - s * dx)
    error = jnp.where(at_target, 0.0, _cn(k.atan2(left, ahead), "trig"))
    dist = jnp.where(at_target, 0.0, root)
    return error, dist, sq, root


def _seen(readings, in_ranges):
    seen = readings[0] < in_ranges[0]
    for i in (1, 2):
        seen = seen | (readings[i] < in_ranges[i])
    return seen


def _blend(k: _Kernel, readings, v_avoid, v_goal):
    """The switch between the controllers (kdiff.model.controllers.gate_weight)."""
    ctrl, in_ranges = k.config.controller, k.rays.in_ranges
    if ctrl.gate == "hard":
        seen = _seen(readings, in_ranges)
        w = seen.astype(k.dtype)
        v = [jnp.where(seen, a, g) for a, g in zip(v_avoid, v_goal, strict=True)]
        return w, v
    free = None
    for i in range(3):
        depth = (in_ranges[i] - readings[i]) / in_ranges[i]
        out = 1.0 - jax.nn.sigmoid(ctrl.gate_sharpness * (depth - 0.1))
        free = out if free is None else free * out
    w = 1.0 - free
    if ctrl.gate == "straight_through":
        # The hard switch forward, the smooth gate's derivative backward.
        seen = _seen(readings, in_ranges)
        w = seen.astype(k.dtype) + (w - jax.lax.stop_gradient(w))
    v = [w * a + (1.0 - w) * g for a, g in zip(v_avoid, v_goal, strict=True)]
    return w, v


def _wheel_speeds(k: _Kernel, readings, error, dist):
    """Both TS controllers, the switch, the speed limit and quantisation."""
    ctrl, rb = k.config.controller, k.config.robot
    if ctrl.ignore_beyond_target:
        in_ranges = k.rays.in_ranges
        readings = [
            jnp.where(d < dist, d, in_ranges[i]) for i, d in enumerate(readings)
        ]
    v_goal = _fuzzy(*k.goal_sets, k.goal, [error, dist])
    v_avoid = _fuzzy(*k.avoid_sets, k.avoid, readings)
    w, v = _blend(k, readings, v_avoid, v_goal)
    vmax = rb.max_wheel_speed_mm_s
    v = [jnp.clip(u, -vmax, vmax) for u in v]
    if rb.quantize:
        q = rb.speed_quantum_mm_s
        v = [jnp.round(u / q) * q for u in v]
    return readings, w, v


def _sense_and_check(k: _Kernel, carry: Carry):
    """Sensors, controllers and the reach/collision test at the current pose."""
    x, y, c, s = carry.x_mm, carry.y_mm, carry.cos_heading, carry.sin_heading
    readings = _read(k, x, y, c, s)
    error, dist, sq, root = _goal_inputs(k, carry)
    readings, w, v = _wheel_speeds(k, readings, error, dist)
    gap = _clearance(k.scene, k.config.robot.radius_mm, x, y)
    live = ~carry.done
    tolerance = k.config.sim.goal_tolerance_mm
    reached_now = live & (jnp.where(sq == 0, 0.0, root) <= tolerance)
    collided_now = live & (gap <= 0.0)
    if carry.deficit_mm2 is not None:
        # objective.episode_cost's collision hinge, over the rows it counts
        # (valid: sensed before the robot was done).
        short = jax.nn.relu(k.margin_mm - gap)
        carry = carry._replace(
            deficit_mm2=carry.deficit_mm2 + jnp.where(live, short * short, 0.0)
        )
    carry = carry._replace(
        reached=carry.reached | reached_now,
        collided=carry.collided | collided_now,
        done=carry.done | reached_now | collided_now,
        min_clearance_mm=jnp.where(
            carry.done,
            carry.min_clearance_mm,
            jnp.minimum(carry.min_clearance_mm, gap),
        ),
    )
    row = (
        jnp.stack([x, y, carry.heading_rad], axis=-1),
        jnp.stack(v, axis=-1),
        jnp.stack(readings, axis=-1),
        w,
        gap,
    )
    return carry, v, row


def _arrival_fraction(k: _Kernel, x, y, ddx, ddy):
    """kdiff.sim.reference._arrival_fraction, batch-minor."""
    tol = k.config.sim.goal_tolerance_mm
    px, py = x - k.scene.tx, y - k.scene.ty
    a, b = ddx * ddx + ddy * ddy, px * ddx + py * ddy
    c = px * px + py * py - tol * tol
    arriving = (_distance(k.scene, x, y) > tol) & (
        _distance(k.scene, x + ddx, y + ddy) <= tol
    )
    disc = jnp.where(arriving, jnp.maximum(b * b - a * c, 0.0), 1.0)
    denom = -b + jnp.sqrt(disc)
    denom = jnp.where(arriving & (denom > 0), denom, 1.0)
    return jnp.where(arriving, jnp.clip(c / denom, 0.0, 1.0), 1.0)


def _turn(k: _Kernel, carry: Carry, v) -> Carry:
    """The kinematic update, eq. (12)-(14), first half: the new heading.

    Only the heading, its cos/sin and the step's length ``dt x speed`` are
    computed here; :func:`_move` moves the robot along the new heading at
    the start of the next scan iteration. Same operations on the same
    values as moving here, so the same metrics bit for bit; what changes is
    what XLA:CPU sees. Moving in the same iteration made the new cos/sin
    inputs of the position, the path length and the carried cos/sin: XLA
    fuses cheap elementwise work into each of its consumers, so it computed
    each of the two libm calls three times a step, in loops that a libm call
    keeps from vectorising. Carried, each is computed once, and the next
    iteration reads it from the scan's carry.
    """
    rb = k.config.robot
    vl, vr = v
    dt = rb.dt_s
    heading = carry.heading_rad + dt * (vr - vl) / rb.wheel_base_mm
    speed = 0.5 * (vl + vr)
    c_new, s_new = k.cos_sin(heading)
    c_new, s_new = _cn(c_new, "trig"), _cn(s_new, "trig")
    live = ~carry.done

    def keep(new, old):
        return jnp.where(live, new, old)

    return carry._replace(
        heading_rad=keep(heading, carry.heading_rad),
        cos_heading=keep(c_new, carry.cos_heading),
        sin_heading=keep(s_new, carry.sin_heading),
        steps=carry.steps + live.astype(jnp.int32),
        pending_mm=dt * speed,
        moving=live,
    )


def _move(k: _Kernel, carry: Carry) -> Carry:
    """The kinematic update, second half: the move along the new heading
    (:func:`_turn`), and its length added to the path (up to the tolerance
    circle with ``time_of_impact``), for the robots that were running."""
    x_new = carry.x_mm + carry.pending_mm * carry.cos_heading
    y_new = carry.y_mm + carry.pending_mm * carry.sin_heading
    ddx, ddy = x_new - carry.x_mm, y_new - carry.y_mm
    sq = ddx * ddx + ddy * ddy
    step_mm = jnp.where(sq == 0, 0.0, jnp.sqrt(jnp.where(sq == 0, 1.0, sq)))
    if k.config.sim.time_of_impact:
        step_mm = step_mm * _arrival_fraction(k, carry.x_mm, carry.y_mm, ddx, ddy)
    moving = carry.moving

    def keep(new, old):
        return jnp.where(moving, new, old)

    return carry._replace(
        x_mm=keep(x_new, carry.x_mm),
        y_mm=keep(y_new, carry.y_mm),
        path_length_mm=carry.path_length_mm + jnp.where(moving, step_mm, 0.0),
    )


def _backward(carry: Carry, gradient, final=False) -> Carry:
    """The pose after :func:`_move` (position, heading and its cos/sin), its
    tangent cut or decayed as :func:`kdiff.sim.backprop.through_step` says:
    the reference's pose at the start of its step."""
    names = ("x_mm", "y_mm", "heading_rad", "cos_heading", "sin_heading")
    pose = backprop.through_step(
        tuple(getattr(carry, n) for n in names),
        carry.steps,
        carry.done,
        gradient,
        final,
    )
    return carry._replace(**dict(zip(names, pose, strict=True)))


def _step(k: _Kernel, carry: Carry):
    """One scan iteration: (the carry after :func:`_move`, the next carry)."""
    moved = _move(k, carry)
    sensed, v, _ = _sense_and_check(k, moved)
    return moved, _turn(k, sensed, v)


def _init(k: _Kernel, start) -> Carry:
    """The carry at step 0 from the starts, shape (3, B)."""
    batch, dtype = start.shape[1], k.dtype
    false = jnp.zeros(batch, bool)
    cos_heading, sin_heading = k.cos_sin(start[2])
    return Carry(
        x_mm=start[0],
        y_mm=start[1],
        heading_rad=start[2],
        cos_heading=cos_heading,
        sin_heading=sin_heading,
        done=false,
        reached=false,
        collided=false,
        steps=jnp.zeros(batch, jnp.int32),
        path_length_mm=jnp.zeros(batch, dtype),
        min_clearance_mm=jnp.full(batch, jnp.inf, dtype),
        pending_mm=jnp.zeros(batch, dtype),
        moving=false,
        deficit_mm2=None if k.margin_mm is None else jnp.zeros(batch, dtype),
    )


def _metrics(k: _Kernel, final: Carry):
    dt_s = k.config.robot.dt_s
    time_s = final.steps * dt_s
    _, _, sq_final, root = _target_terms(k.scene, final.x_mm, final.y_mm)
    return Metrics(
        path_length_mm=final.path_length_mm,
        reached=final.reached,
        collided=final.collided,
        steps=final.steps,
        time_s=time_s,
        time_to_target_s=jnp.where(final.reached, time_s, jnp.inf),
        min_clearance_mm=final.min_clearance_mm,
        mean_speed_mm_s=final.path_length_mm / jnp.maximum(time_s, dt_s),
        final_distance_mm=jnp.where(sq_final == 0, 0.0, root),
    )


def _trajectory(rows, last, final: Carry, steps: int):
    """Per-step rows (steps, ...) and the final row as a batch of Trajectory."""
    rows = jax.tree_util.tree_map(
        lambda r, x: jnp.swapaxes(jnp.concatenate([r, x[None]], axis=0), 0, 1),
        rows,
        last,
    )
    valid = jnp.arange(steps + 1)[None, :] <= final.steps[:, None]
    return Trajectory(*rows, valid)


# Batches from this size up are padded (padded_size); smaller ones are not,
# where a few more robots would cost more than the cache conflicts.
PAD_FROM = 256
_LINE_BYTES = 64


def padded_size(batch: int, itemsize: int) -> int:
    """The batch :func:`rollout` runs for ``batch`` robots of ``itemsize`` bytes.

    Every per-robot quantity is one (B,) array, so with B a multiple of 1024
    (float32) every array, and every row of the scan's residual stacks, is a
    whole number of 4 KiB and starts at the same offset in the CPU caches' set
    index: the dozens of arrays one fused loop reads and writes then evict
    each other (cache-set conflicts, "4K aliasing"). The kernel therefore runs
    a batch of whole 64-byte cache lines, an odd number of them, padding with
    copies of the last robot (less than two lines' worth), and drops them
    from its outputs. Measured at 400 steps, paper preset, one process, 5
    rounds: batch 4096 ran 13.4e6 robot-steps/s forward and 2.35e6
    value_and_grad; 4080, 4112 and 4128 ran 14.4-15.0e6 and 3.0-3.1e6
    (value_and_grad 30% faster).

    Whole lines since 2026-12-24: XLA:CPU splits each large fused loop of a
    step into two tasks (one per thread), and a batch that is not a whole
    number of lines ran up to 3x slower, an odd batch the most. Measured
    forward, 260 steps, paper preset, through
    :func:`kdiff.optim.genetic.population_fitness` (best of 5, 2 cores): 1025
    robots 56.6 ms (4.7e6 robot-steps/s) against 17.6 ms for 1024 (run as
    1040), 2049 112 ms against 31.9 ms for 2048 (run as 2064), 513 31.0 ms
    against 14.9 ms for 512, 241 7.6 ms against 5.6 ms for 240; 1026-1032
    21-22 ms. Below :data:`PAD_FROM` the loops run as one task, and a batch
    is run as it is.
    """
    if batch < PAD_FROM:
        return batch
    per_line = max(1, _LINE_BYTES // itemsize)
    lines = -(-batch // per_line)
    return (lines if lines % 2 else lines + 1) * per_line


def _table(default, given):
    """The kernel's rule table: (rules, outputs) shared, or batch last."""
    if given is None:
        return jnp.asarray(default)
    given = jnp.asarray(given)
    return given if given.ndim == 2 else jnp.moveaxis(given, 0, -1)


def _sets(default, given):
    """The kernel's ``(centers, widths)``: (inputs, sets) shared, or batch last."""
    if given is None:
        given = (default.centers, default.widths)
    out = tuple(jnp.asarray(a) for a in given)
    return tuple(a if a.ndim == 2 else jnp.moveaxis(a, 0, -1) for a in out)


def rollout(
    config,
    scenarios,
    avoid=None,
    *,
    goal=None,
    avoid_sets=None,
    goal_sets=None,
    record: bool = False,
    unroll: int = 1,
    remat: bool = True,
    approx_math: bool = False,
    gradient=None,
    backward: str | None = None,
    clearance_margin_mm=None,
):
    """Batched rollout of ``config`` on ``scenarios`` (leading batch axis B).

    Args:
        config: a configuration with ``supports(config)``.
        scenarios: a :class:`kdiff.world.scenario.Scenario` batch, start (B, 3).
        avoid: optional avoidance conclusions, per robot (B, 27, 2) or one
            table (27, 2) shared by the batch (differentiable either way; the
            shared table's reverse rule sums its cotangent over the batch at
            each step, which made value_and_grad 10-15% faster than the same
            table repeated per robot, both presets, batch 4096); None uses
            ``config.controller.avoid.conclusions``.
        goal: optional goal-seeking conclusions, (B, 9, 2) or (9, 2).
        avoid_sets, goal_sets: optional memberships ``(centers, widths)`` of
            a rule base, per robot (B, n_inputs, n_sets) each or shared
            (n_inputs, n_sets) (differentiable); None uses the config's.
        record: also return the per-step rows (a batch of
            :class:`kdiff.sim.Trajectory`); otherwise ``None`` in its place.
        unroll: ``lax.scan`` unroll factor.
        remat: with autodiff's reverse pass, checkpoint the scan body
            (``jax.checkpoint`` saving the values named in :data:`SAVED`):
            the same values, and gradients to float rounding; only reverse
            mode's memory and time change.
        approx_math: compute the heading's cos/sin and the goal controller's
            atan2 with :mod:`kdiff.sim.fastmath`'s polynomials (vectorised by
            XLA:CPU; errors stated there) instead of ``jnp``'s libm calls.
            Off by default: it changes results by rounding-level amounts that
            a long rollout can amplify (bounds in tests/sim/test_batched.py).
        gradient: a :class:`kdiff.sim.GradientOptions` for the backward pass
            (truncation windows, temporal decay), as the reference's; None
            (default) for the plain gradient.
        backward: how reverse mode runs (the forward is the same either way,
            bit for bit): ``"adjoint"`` (:mod:`kdiff.sim.kernel_adjoint`:
            each step stores its linearisation and a hand-written reverse
            scan transposes it; autodiff's gradients to float rounding, about
            2x faster at batch 4096) or ``"autodiff"`` (``jax`` of the scan,
            with ``remat``; what ``record=True``, ``gradient`` options and
            gradients in the scene or the config's numbers run either way).
            None: :data:`BACKWARD`.
        clearance_margin_mm: also accumulate, in the scan's carry, the
            clearance deficit ``sum_k relu(margin - clearance_k)^2`` (mm^2)
            over the rows ``k`` the robot visited: the collision hinge of
            :func:`kdiff.optim.objective.episode_cost` without recording the
            rows, so the adjoint covers it (:func:`kdiff.sim.clearance_deficit`
            of the rows, to float summation order). A scalar, differentiable
            (by autodiff's reverse pass). None (default): not computed, the
            program unchanged.

    Returns:
        ``(trajectory or None, metrics)`` with a leading batch axis, as
        ``jax.vmap(kdiff.sim.rollout, in_axes=(None, 0))``; with
        ``clearance_margin_mm``, ``(trajectory or None, metrics, deficit)``,
        the deficit (B,).
    """
    batch = check_batch(scenarios)  # values too, where called with concrete ones
    size = padded_size(batch, jnp.dtype(scenarios.start.dtype).itemsize)
    if size != batch:
        # Run a few copies of the last robot too, then drop them: their
        # outputs are not returned, so they add nothing to any gradient.
        def pad(a):
            return jnp.concatenate([a, jnp.repeat(a[-1:], size - batch, axis=0)])

        scenarios = jax.tree_util.tree_map(pad, scenarios)
        avoid, goal = (
            t if t is None or jnp.ndim(t) == 2 else pad(jnp.asarray(t))
            for t in (avoid, goal)
        )
        avoid_sets, goal_sets = (
            t if t is None or jnp.ndim(t[0]) == 2 else tuple(map(pad, t))
            for t in (avoid_sets, goal_sets)
        )
        out = rollout(
            config,
            scenarios,
            avoid,
            goal=goal,
            avoid_sets=avoid_sets,
            goal_sets=goal_sets,
            record=record,
            unroll=unroll,
            remat=remat,
            approx_math=approx_math,
            gradient=gradient,
            backward=backward,
            clearance_margin_mm=clearance_margin_mm,
        )
        return jax.tree_util.tree_map(lambda a: a[:batch], out)
    backward = BACKWARD if backward is None else backward
    if backward not in BACKWARDS:
        raise ValueError(f"backward must be one of {BACKWARDS}, got {backward!r}")
    ctrl = config.controller
    dtype = scenarios.start.dtype
    cos_sin = _approx_cos_sin if approx_math else _exact_cos_sin
    atan2 = fastmath.atan2 if approx_math else jnp.arctan2

    margin = None
    if clearance_margin_mm is not None:
        margin = jnp.asarray(clearance_margin_mm, dtype)

    def make_kernel(config, scene, avoid, goal, margin=margin):
        c = config.controller
        return _Kernel(
            config,
            scene,
            _rays(config.sensors),
            avoid,
            goal,
            _sets(c.avoid, avoid_sets),
            _sets(c.goal, goal_sets),
            dtype,
            cos_sin,
            atan2,
            margin,
        )

    k = make_kernel(
        config,
        _scene(scenarios),
        _table(ctrl.avoid.conclusions, avoid),
        _table(ctrl.goal.conclusions, goal),
    )
    steps = config.sim.max_steps
    init = _init(k, scenarios.start.T)
    gradient = backprop.check(gradient)
    shaped = gradient is not None and not gradient.off

    def autodiff_scan(k: _Kernel, init: Carry):
        def body(carry, _):
            moved = _move(k, carry)
            if shaped:
                moved = _backward(moved, gradient)
            carry, v, row = _sense_and_check(k, moved)
            return _turn(k, carry, v), (row if record else None)

        if remat:
            # Reverse mode then stores the carry and the SAVED values per step,
            # not every intermediate (hundreds of (B,) arrays per step), and
            # recomputes the rest of the step.
            policy = jax.checkpoint_policies.save_only_these_names(*SAVED)
            body = jax.checkpoint(body, policy=policy)
        return jax.lax.scan(body, init, length=steps, unroll=unroll)

    # The adjoint linearises the config's own memberships, set by set:
    # memberships per robot (or given apart from the config) and finer
    # partitions run autodiff's scan.
    own_sets = avoid_sets is None and goal_sets is None
    unrolled = max(np.shape(ctrl.avoid.centers)[1], np.shape(ctrl.goal.centers)[1])
    adjoint = own_sets and unrolled <= UNROLLED_SETS
    if backward == "adjoint" and adjoint and not record and not shaped:

        def fallback(config, scene, init, avoid, goal, margin):
            k = make_kernel(config, scene, avoid, goal, margin)
            return autodiff_scan(k, init)[0]

        # The tables enter as k.avoid / k.goal; the config's own copies are
        # unused, so they do not count as a differentiated config.
        plain = jax.lax.stop_gradient((ctrl.avoid.conclusions, ctrl.goal.conclusions))
        plain = Conclusions(avoid=plain[0], goal=plain[1])
        final = _adjoint.scan(
            make_kernel,
            _step,
            fallback,
            with_conclusions(config, plain),
            k.scene,
            init,
            k.avoid,
            k.goal,
            margin,
            steps,
            unroll,
        )
        rows = None
    else:
        final, rows = autodiff_scan(k, init)
    final = _move(k, final)
    if shaped:
        final = _backward(final, gradient, True)
    final, _, last = _sense_and_check(k, final)
    metrics = _metrics(k, final)
    trajectory = _trajectory(rows, last, final, steps) if record else None
    if margin is None:
        return trajectory, metrics
    return trajectory, metrics, final.deficit_mm2
