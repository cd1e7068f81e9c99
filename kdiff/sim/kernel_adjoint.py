"""Hand-written reverse pass of the kernel's scan (``backward="adjoint"``).

:func:`scan` runs :mod:`kdiff.sim.kernel`'s step loop under a ``jax.custom_vjp``.
Its forward is the kernel's step, unchanged; differentiated, each step also
stores its linearisation (:class:`Lin`, about 35 (B,) arrays): the wheel
speeds' derivatives with respect to the sensing pose ``(x, y, cos, sin)``
(rays, input groups, ``ignore_beyond_target``, both TS controllers, eq.
(8)-(11), the gate, the speed clip), the normalised memberships of both rule
bases and the outputs' gains for the conclusions' cotangent, the clearance's
derivative, and the move's. The reverse scan is then a few products a step:
the kinematics, eq. (12)-(14), transposed by hand, and the conclusions'
cotangent ``sum_t (alpha_i / sum_j alpha_j) x gain_o x vbar_o`` (one
(27, B) x (B, 2) product a step for a shared table).

Gradient contract: autodiff's, to float rounding (the same branch conventions:
``lax.min``/``max`` split ties evenly, ``abs`` has slope 1 at 0; ray hits as
:func:`kdiff.sim.kernel_geometry.ray_hit`; ``quantize`` gives the wheel
speeds no derivative), in the initial carry (the starts) and the rule
tables, and of the clearance deficit the carry may accumulate (the
optimisers' collision hinge, :func:`kdiff.sim.kernel.rollout`'s
``clearance_margin_mm``: its cotangent is every step's, times the hinge's
slope and the clearance's derivative). Where the scene (targets, boxes),
the config's numbers or the margin are differentiated too, the whole
reverse pass falls back to autodiff (the kernel's checkpointed scan):
correct, at autodiff's price. :func:`ran_in` tells which one a gradient runs. With
``approx_math`` the backward uses exact atan2/cos/sin derivatives at the
approximated values.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from kdiff.model import fuzzy
from kdiff.sim.kernel_geometry import clearance, face_coefficients, target_terms


def memberships(centers, widths, inputs):
    """Each input's memberships, scaled by their largest, and the z-scores.

    ``centers``/``widths`` (n_inputs, n_sets); ``inputs`` (B,) arrays.
    Returns ``(mus, zs)``, tuples per input of (B,) arrays per set.
    """
    n_inputs, n_sets = centers.shape
    mus, zs = [], []
    for k in range(n_inputs):
        z = [(inputs[k] - centers[k, s]) / widths[k, s] for s in range(n_sets)]
        logs = [-0.5 * v * v for v in z]
        top = logs[0]
        for v in logs[1:]:
            top = jnp.maximum(top, v)
        top = jax.lax.stop_gradient(top)
        mus.append(tuple(jnp.exp(v - top) for v in logs))
        zs.append(tuple(z))
    return mus, zs


def _bal(x, z, y):
    """lax.min/max's JVP weight of ``x`` in ``z = min/max(x, y)``."""
    return jnp.where(x == z, jnp.where(y == z, 0.5, 1.0), 0.0)


def _strengths(muh):
    """Normalised rule strengths (rules in itertools.product order)."""
    out = []
    for sets in fuzzy.rule_table(len(muh), len(muh[0])):
        alpha = muh[0][sets[0]]
        for k in range(1, len(muh)):
            alpha = alpha * muh[k][sets[k]]
        out.append(alpha)
    return out


def _fuzzy_lin(centers, widths, table, inputs):
    """A TS controller's outputs' derivatives and normalised memberships.

    Returns ``(y, jac, muh)``: the outputs ``y[o]``, ``jac[o][k] = dy_o / dx_k``
    and ``muh[k][s] = mu_ks / sum_s' mu_ks'`` (what the table's cotangent is
    built from): ``y_o = sum_s muh_ks P_oks`` for any input k, with ``P`` the
    table contracted over the other inputs, and ``dy_o / dx_k = sum_s muh_ks
    (q_ks - qbar_k) P_oks``, ``q = dlog(mu) / dx``, ``qbar_k = sum_s muh_ks q_ks``.
    """
    mus, zs = memberships(centers, widths, inputs)
    n_inputs, n_sets = centers.shape
    muh, q = [], []
    for k in range(n_inputs):
        total = mus[k][0]
        for v in mus[k][1:]:
            total = total + v
        muh.append(tuple(m / total for m in mus[k]))
        q.append(tuple(-z / widths[k, s] for s, z in enumerate(zs[k])))
    cache = {}

    def contracted(o, axes):
        """The table for output o with the inputs in ``axes`` contracted."""
        key = (o, axes)
        if key not in cache:
            if not axes:
                grid = np.empty((n_sets,) * n_inputs, object)
                for i, sets in enumerate(fuzzy.rule_table(n_inputs, n_sets)):
                    grid[tuple(sets)] = table[i, o]
                cache[key] = grid
            else:
                j = axes[-1]
                grid = contracted(o, axes[:-1])
                parts = [np.take(grid, s, axis=j) for s in range(n_sets)]
                acc = np.empty(parts[0].shape, object)
                for idx in np.ndindex(acc.shape):
                    v = muh[j][0] * parts[0][idx]
                    for s in range(1, n_sets):
                        v = v + muh[j][s] * parts[s][idx]
                    acc[idx] = v
                cache[key] = np.expand_dims(acc, j)
        return cache[key]

    qbar = []
    for k in range(n_inputs):
        acc = muh[k][0] * q[k][0]
        for s in range(1, n_sets):
            acc = acc + muh[k][s] * q[k][s]
        qbar.append(acc)
    y, jac = [], []
    for o in range(table.shape[1]):
        row = []
        for k in range(n_inputs):
            others = tuple(sorted((j for j in range(n_inputs) if j != k), reverse=True))
            grid = contracted(o, others)
            part = [
                grid[tuple(s if j == k else 0 for j in range(n_inputs))]
                for s in range(n_sets)
            ]
            d = muh[k][0] * (q[k][0] - qbar[k]) * part[0]
            for s in range(1, n_sets):
                d = d + muh[k][s] * (q[k][s] - qbar[k]) * part[s]
            row.append(d)
            if k == 0:
                out = muh[0][0] * part[0]
                for s in range(1, n_sets):
                    out = out + muh[0][s] * part[s]
                y.append(out)
        jac.append(row)
    return y, jac, muh


class Lin(NamedTuple):
    """One step's linearisation; (B,) arrays (tuples of them)."""

    jv: tuple  # d(vl, vr) / d(x, y, cos, sin) at the sensing pose: 2 x 4, or
    # (d inputs / d pose 5 x 4, d(vl, vr) / d inputs 2 x 5): _per_input
    gain_avoid: tuple  # dv_o / dy_avoid_o (gate x clip), 2
    gain_goal: tuple  # dv_o / dy_goal_o, 2
    muh_avoid: tuple  # normalised memberships, inputs x sets
    muh_goal: tuple
    keep: jax.Array  # d min_clearance' / d min_clearance
    gap_xy: tuple  # d min_clearance' / d (x, y) at the sensing pose
    deficit_xy: tuple  # d deficit' / d (x, y), or () without a margin
    step: tuple  # d step_mm / d (ddx, ddy[, x, y]), zero unless moving


def _scale(vec, a):
    return tuple(a * v for v in vec)


def _axpy(a, x, y):
    return tuple(a * u + v for u, v in zip(x, y, strict=True))


def _read_lin(k, x, y, c, s):
    """The obstacle inputs and their derivatives w.r.t. (x, y, cos, sin)."""
    rays, raw, jraw = k.rays, [], []
    m = rays.mount_mm
    for r in range(rays.ranges.shape[0]):
        cm, sm, cd, sd = rays.cm[r], rays.sm[r], rays.cd[r], rays.sd[r]
        ox = x + m * (c * cm - s * sm)
        oy = y + m * (s * cm + c * sm)
        dx = c * cd - s * sd
        dy = s * cd + c * sd
        best, (ax, ay, bx, by) = face_coefficients(k.scene, ox, oy, dx, dy)
        value = jnp.minimum(best, rays.ranges[r])
        w = _bal(best, value, rays.ranges[r])
        jt = (
            -ax,
            -ay,
            -(ax * (m * cm) + ay * (m * sm) + bx * cd + by * sd),
            -(ay * (m * cm) - ax * (m * sm) + by * cd - bx * sd),
        )
        raw.append(value)
        jraw.append(_scale(jt, w))
    if rays.groups is None:
        return raw, jraw
    inputs, jin = [], []
    for g, members in enumerate(rays.groups):
        acc = jnp.full_like(x, jnp.inf)
        jacc = (jnp.zeros_like(x),) * 4
        for r in members:
            sees = raw[r] < rays.ranges[r]
            reading = jnp.where(sees, raw[r], rays.in_ranges[g])
            jread = _scale(jraw[r], sees)
            new = jnp.minimum(acc, reading)
            jacc = tuple(
                _bal(acc, new, reading) * u + _bal(reading, new, acc) * v
                for u, v in zip(jacc, jread, strict=True)
            )
            acc = new
        inputs.append(acc)
        jin.append(jacc)
    return inputs, jin


def _goal_lin(k, x, y, c, s):
    """Heading error and distance (kernel._goal_inputs) and their derivatives."""
    dx, dy, sq, root = target_terms(k.scene, x, y)
    at = sq < 1e-18
    ahead = jnp.where(at, 1.0, c * dx + s * dy)
    left = jnp.where(at, 0.0, c * dy - s * dx)
    error = jnp.where(at, 0.0, k.atan2(left, ahead))
    dist = jnp.where(at, 0.0, root)
    den = ahead * ahead + left * left
    live = jnp.where(at, 0.0, 1.0)
    je = _scale(
        (
            ahead * s + left * c,
            left * s - ahead * c,
            ahead * dy - left * dx,
            -(ahead * dx + left * dy),
        ),
        live / den,
    )
    zero = jnp.zeros_like(x)
    jd = (-dx * live / root, -dy * live / root, zero, zero)
    return (error, dist), (je, jd)


def _gate_lin(k, readings):
    """The avoidance weight (its forward value) and dw / d reading."""
    ctrl, in_ranges = k.config.controller, k.rays.in_ranges
    seen = readings[0] < in_ranges[0]
    for i in (1, 2):
        seen = seen | (readings[i] < in_ranges[i])
    w_hard = seen.astype(readings[0].dtype)
    if ctrl.gate == "hard":
        return w_hard, None
    outs, slopes = [], []
    for i in range(3):
        depth = (in_ranges[i] - readings[i]) / in_ranges[i]
        sig = jax.nn.sigmoid(ctrl.gate_sharpness * (depth - 0.1))
        outs.append(1.0 - sig)
        slopes.append(sig * (1.0 - sig) * (ctrl.gate_sharpness / in_ranges[i]))
    dw = [-(outs[(i + 1) % 3] * outs[(i + 2) % 3]) * slopes[i] for i in range(3)]
    if ctrl.gate == "straight_through":
        return w_hard, dw
    free = outs[0] * outs[1] * outs[2]
    return 1.0 - free, dw


def _per_input(k) -> bool:
    """Whether :class:`Lin` stores the pose derivatives of the controllers' 5
    inputs and the speeds' derivatives w.r.t. them (28 arrays), or their
    contraction (8): per input where an input groups several rays (khepera,
    value_and_grad 1.08x faster), contracted where each input is one ray
    (paper, 1.16x faster), measured in one process (batch 4096, 260 steps).
    XLA:CPU fuses each stored array with its own copy of what it depends on.
    """
    return k.rays.groups is not None


def _speeds_lin(k, x, y, c, s):
    """The linearised controller at the sensing pose: jv, gains, memberships."""
    ctrl, rb = k.config.controller, k.config.robot
    readings, jr = _read_lin(k, x, y, c, s)
    (error, dist), jg = _goal_lin(k, x, y, c, s)
    if ctrl.ignore_beyond_target:
        near = [d < dist for d in readings]
        readings = [
            jnp.where(n, d, k.rays.in_ranges[i])
            for i, (n, d) in enumerate(zip(near, readings, strict=True))
        ]
        jr = [_scale(j, n) for j, n in zip(jr, near, strict=True)]
    goal, avoid = ctrl.goal, ctrl.avoid
    y_g, jac_g, muh_g = _fuzzy_lin(goal.centers, goal.widths, k.goal, [error, dist])
    y_a, jac_a, muh_a = _fuzzy_lin(avoid.centers, avoid.widths, k.avoid, readings)
    w, dw = _gate_lin(k, readings)
    vmax = rb.max_wheel_speed_mm_s
    jv, gain_a, gain_g, coefs = [], [], [], []
    for o in range(2):
        ya, yg = y_a[o], y_g[o]
        if ctrl.gate == "hard":
            u = jnp.where(w > 0, ya, yg)
        else:
            u = w * ya + (1.0 - w) * yg
        low = jnp.maximum(-vmax, u)
        clip = _bal(u, low, -vmax) * _bal(low, jnp.minimum(vmax, low), vmax)
        ga, gg = clip * w, clip * (1.0 - w)
        coef = []
        for i in range(3):
            a = ga * jac_a[o][i]
            if dw is not None:
                a = a + clip * (ya - yg) * dw[i]
            coef.append(a)
        coef += [gg * jac_g[o][i] for i in range(2)]
        coefs.append(tuple(coef))
        gain_a.append(ga)
        gain_g.append(gg)
    inputs = tuple(jr) + tuple(jg)
    if _per_input(k):
        jv = (inputs, tuple(coefs))
    else:
        for coef in coefs:
            total = (jnp.zeros_like(x),) * 4
            for a, j in zip(coef, inputs, strict=True):
                total = _axpy(a, j, total)
            jv.append(total)
        jv = tuple(jv)
    return jv, tuple(gain_a), tuple(gain_g), muh_a, muh_g


def _clearance_lin(k, x, y, done, min_clearance):
    """d min_clearance' / d (min_clearance, x, y) and d deficit' / d (x, y)
    (empty without a margin) of kernel._sense_and_check."""
    sc, radius = k.scene, k.config.robot.radius_mm
    gap = clearance(sc, radius, x, y)
    num = sc.cx.shape[0]
    parts = []
    for n in range(num):
        rel_x, rel_y = x - sc.cx[n], y - sc.cy[n]
        qx = jnp.abs(rel_x) - sc.half[n]
        qy = jnp.abs(rel_y) - sc.half_y[n]
        px, py = jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0)
        sq = px * px + py * py
        root = jnp.sqrt(jnp.where(sq == 0, 1.0, sq))
        out = jnp.where(sq == 0, 0.0, root)
        dout = jnp.where(sq == 0, 0.0, 1.0 / root)
        top = jnp.maximum(qx, qy)
        inside = jnp.minimum(top, 0.0)
        d_in = _bal(top, inside, 0.0)
        gx = dout * px * _bal(qx, px, 0.0) + d_in * _bal(qx, top, qy)
        gy = dout * py * _bal(qy, py, 0.0) + d_in * _bal(qy, top, qx)
        value = jnp.where(sc.has_box[n], out + inside, jnp.inf)
        has = sc.has_box[n]
        sx = jnp.where(rel_x >= 0, 1.0, -1.0)
        sy = jnp.where(rel_y >= 0, 1.0, -1.0)
        parts.append(
            (value, jnp.where(has, sx * gx, 0.0), jnp.where(has, sy * gy, 0.0))
        )
    best = gap + radius
    if num == 1:
        dgx, dgy = parts[0][1], parts[0][2]
    else:
        hits = [(v == best).astype(x.dtype) for v, _, _ in parts]
        count = hits[0]
        for h in hits[1:]:
            count = count + h
        count = jnp.where(count > 0, count, 1.0)
        dgx = sum(h * p[1] for h, p in zip(hits, parts, strict=True)) / count
        dgy = sum(h * p[2] for h, p in zip(hits, parts, strict=True)) / count
    new = jnp.minimum(min_clearance, gap)
    keep = jnp.where(done, 1.0, _bal(min_clearance, new, gap))
    take = jnp.where(done, 0.0, _bal(gap, new, min_clearance))
    deficit = ()
    if k.margin_mm is not None:  # d relu(margin - gap)^2 / d gap, while running
        slope = jnp.where(done, 0.0, -2.0 * jax.nn.relu(k.margin_mm - gap))
        deficit = (slope * dgx, slope * dgy)
    return keep, (take * dgx, take * dgy), deficit


def _move_lin(k, carry):
    """d step_mm / d (ddx, ddy[, x, y]) of kernel._move, zero unless moving."""
    x, y, pend = carry.x_mm, carry.y_mm, carry.pending_mm
    ddx = (x + pend * carry.cos_heading) - x
    ddy = (y + pend * carry.sin_heading) - y
    sq = ddx * ddx + ddy * ddy
    root = jnp.sqrt(jnp.where(sq == 0, 1.0, sq))
    length = jnp.where(sq == 0, 0.0, root)
    gx, gy = jnp.where(sq == 0, 0.0, ddx / root), jnp.where(sq == 0, 0.0, ddy / root)
    mv = carry.moving.astype(x.dtype)
    if not k.config.sim.time_of_impact:
        return (mv * gx, mv * gy)
    frac, (fdx, fdy, fx, fy) = _arrival_lin(k, x, y, ddx, ddy)
    return (
        mv * (frac * gx + length * fdx),
        mv * (frac * gy + length * fdy),
        mv * length * fx,
        mv * length * fy,
    )


def _arrival_lin(k, x, y, ddx, ddy):
    """kernel._arrival_fraction and its derivatives w.r.t. (ddx, ddy, x, y)."""
    tol = k.config.sim.goal_tolerance_mm
    px, py = x - k.scene.tx, y - k.scene.ty
    a, b = ddx * ddx + ddy * ddy, px * ddx + py * ddy
    c = px * px + py * py - tol * tol
    dist0 = target_terms(k.scene, x, y)
    dist1 = target_terms(k.scene, x + ddx, y + ddy)
    far0 = jnp.where(dist0[2] == 0, 0.0, dist0[3]) > tol
    near1 = jnp.where(dist1[2] == 0, 0.0, dist1[3]) <= tol
    arriving = far0 & near1
    disc0 = b * b - a * c
    disc = jnp.where(arriving, jnp.maximum(disc0, 0.0), 1.0)
    root = jnp.sqrt(disc)
    den0 = -b + root
    use = arriving & (den0 > 0)
    den = jnp.where(use, den0, 1.0)
    f0 = c / den
    low = jnp.maximum(f0, 0.0)
    frac = jnp.where(arriving, jnp.minimum(low, 1.0), 1.0)
    # Reverse sweep with a unit cotangent on frac.
    f_bar = jnp.where(arriving, _bal(f0, low, 0.0) * _bal(low, frac, 1.0), 0.0)
    c_bar = f_bar / den
    den0_bar = jnp.where(use, -f_bar * c / (den * den), 0.0)
    b_bar = -den0_bar
    disc_bar = den0_bar * 0.5 / root
    disc0_bar = jnp.where(arriving, _bal(disc0, jnp.maximum(disc0, 0.0), 0.0), 0.0)
    disc0_bar = disc0_bar * disc_bar
    b_bar = b_bar + 2.0 * b * disc0_bar
    a_bar = -c * disc0_bar
    c_bar = c_bar - a * disc0_bar
    fdx = 2.0 * ddx * a_bar + px * b_bar
    fdy = 2.0 * ddy * a_bar + py * b_bar
    fx = ddx * b_bar + 2.0 * px * c_bar
    fy = ddy * b_bar + 2.0 * py * c_bar
    return frac, (fdx, fdy, fx, fy)


def linearise(k, carry, moved):
    """One step's :class:`Lin`: ``carry`` its input, ``moved`` after _move."""
    x, y = moved.x_mm, moved.y_mm
    c, s = carry.cos_heading, carry.sin_heading
    if k.config.robot.quantize:  # round: the wheel speeds have no derivative
        zero = jnp.zeros_like(x)
        jv, ga, gg, muh_a, muh_g = ((zero,) * 4,) * 2, (zero,) * 2, (zero,) * 2, (), ()
    else:
        jv, ga, gg, muh_a, muh_g = _speeds_lin(k, x, y, c, s)
    keep, gap_xy, deficit_xy = _clearance_lin(
        k, x, y, carry.done, carry.min_clearance_mm
    )
    return Lin(
        jv,
        ga,
        gg,
        tuple(muh_a),
        tuple(muh_g),
        keep,
        gap_xy,
        deficit_xy,
        _move_lin(k, carry),
    )


def _table_ct(muh, gains, vbar, table):
    alphas = jnp.stack(_strengths(muh))  # (rules, B)
    a_bar = jnp.stack([g * v for g, v in zip(gains, vbar, strict=True)])  # (2, B)
    if table.ndim == 2:
        return jnp.einsum("rb,ob->ro", alphas, a_bar)
    return alphas[:, None] * a_bar[None]


def _step_bwd(k, ct, lin: Lin, now, after):
    """Transpose of one step: the next carry's cotangent -> this one's.

    ``now``/``after``: (cos, sin, pending, moving) of this step's input and
    output carries. Returns the input carry's cotangent (float fields) and
    this step's (avoid, goal) table cotangents (None under quantize).
    """
    rb = k.config.robot
    c, s, pend, moving = now
    c2, s2, _, live = after
    live = live.astype(c.dtype)
    xb, yb, hb, cb, sb, pathb, mcb, pendb = ct[:8]
    dt, wb = rb.dt_s, rb.wheel_base_mm
    # _turn: h2 = h + dt (vr - vl) / wb, (c2, s2) = cos/sin(h2), kept where live.
    h2b = live * (hb - s2 * cb + c2 * sb)
    h_in = hb + live * (c2 * sb - s2 * cb)
    vr_b = h2b * (dt / wb) + (0.5 * dt) * pendb
    vl_b = -h2b * (dt / wb) + (0.5 * dt) * pendb
    cb, sb = (1.0 - live) * cb, (1.0 - live) * sb
    # _sense_and_check at (x1, y1, c, s).
    vbar = (vl_b, vr_b)
    x1b = xb + mcb * lin.gap_xy[0]
    y1b = yb + mcb * lin.gap_xy[1]
    if lin.deficit_xy:  # the deficit's cotangent, ct[8], is every step's
        x1b = x1b + ct[8] * lin.deficit_xy[0]
        y1b = y1b + ct[8] * lin.deficit_xy[1]
    tables = None
    if not rb.quantize:
        if _per_input(k):
            inputs, coefs = lin.jv
            for i, (jx, jy, jc, js) in enumerate(inputs):
                rb_i = vbar[0] * coefs[0][i] + vbar[1] * coefs[1][i]
                x1b = x1b + rb_i * jx
                y1b = y1b + rb_i * jy
                cb = cb + rb_i * jc
                sb = sb + rb_i * js
        else:
            for o in range(2):
                jx, jy, jc, js = lin.jv[o]
                x1b = x1b + vbar[o] * jx
                y1b = y1b + vbar[o] * jy
                cb = cb + vbar[o] * jc
                sb = sb + vbar[o] * js
        tables = (
            _table_ct(lin.muh_avoid, lin.gain_avoid, vbar, k.avoid),
            _table_ct(lin.muh_goal, lin.gain_goal, vbar, k.goal),
        )
    mc_in = mcb * lin.keep
    # _move: x1 = x + moving pend c (y likewise), path += step(ddx, ddy[, x, y]).
    mv = moving.astype(c.dtype)
    ddxb, ddyb = pathb * lin.step[0], pathb * lin.step[1]
    x_in, y_in = x1b, y1b
    if len(lin.step) == 4:
        x_in = x_in + pathb * lin.step[2]
        y_in = y_in + pathb * lin.step[3]
    xn, yn = mv * x1b + ddxb, mv * y1b + ddyb  # cotangents of pend c, pend s
    pend_in = xn * c + yn * s
    c_in = cb + xn * pend
    s_in = sb + yn * pend
    return (x_in, y_in, h_in, c_in, s_in, pathb, mc_in, pend_in, *ct[8:]), tables


_FLOATS = (
    "x_mm",
    "y_mm",
    "heading_rad",
    "cos_heading",
    "sin_heading",
    "path_length_mm",
    "min_clearance_mm",
    "pending_mm",
)


def scan(
    make_kernel,
    body,
    fallback,
    config,
    scene,
    init,
    avoid,
    goal,
    margin,
    steps,
    unroll=1,
):
    """``lax.scan`` of ``body`` for ``steps``: the final carry, with this reverse pass.

    ``make_kernel(config, scene, avoid, goal, margin)`` builds the kernel's
    context (``margin``: the clearance deficit's, or None);
    ``body(k, carry) -> (moved, next carry)`` is one step (moved: the carry
    after kernel._move). Differentiable in ``init``, ``avoid`` and ``goal`` by
    the hand-written reverse scan (:func:`reverse`); where ``config``,
    ``scene`` or ``margin`` is differentiated too, the whole reverse pass is
    ``jax.vjp`` of ``fallback(config, scene, init, avoid, goal, margin)`` (the
    same final carry by autodiff) instead.
    """

    def forward(config, scene, init, avoid, goal, margin):
        k = make_kernel(config, scene, avoid, goal, margin)
        return jax.lax.scan(
            lambda c, _: (body(k, c)[1], None), init, length=steps, unroll=unroll
        )[0]

    # The forward is a plain scan outside the custom_vjp, which passes its
    # result through (so an undifferentiated rollout's jaxpr is the kernel's
    # scan, as kdiff.studies.bench counts it); differentiated, fwd runs the
    # linearising scan instead, and the plain one's unused result is dropped.
    plain = forward(config, scene, *jax.lax.stop_gradient((init, avoid, goal)), margin)
    run = jax.custom_vjp(lambda final, *args: final)

    def fwd(final, config, scene, init, avoid, goal, margin):
        others = jax.tree_util.tree_leaves((config, scene, margin))
        args = jax.tree_util.tree_map(
            lambda p: p.value, (config, scene, init, avoid, goal, margin)
        )
        if any(p.perturbed for p in others):  # autodiff's reverse pass
            return jax.tree_util.tree_map(lambda p: p.value, final), args
        config, scene, init, avoid, goal, margin = args
        k = make_kernel(config, scene, avoid, goal, margin)

        def step(carry, _):
            moved, out = body(k, carry)
            return out, (linearise(k, carry, moved), _kin(carry))

        final, (lins, kins) = jax.lax.scan(step, init, length=steps, unroll=unroll)
        return final, (config, scene, avoid, goal, margin, lins, kins, _kin(final))

    def bwd(res, ct_final):
        if len(res) == 6:
            final, pullback = jax.vjp(fallback, *res)
            return (None, *pullback(_instantiate(ct_final, final)))
        config, scene, avoid, goal, margin, lins, kins, last = res
        k = make_kernel(config, scene, avoid, goal, margin)
        names = _FLOATS + (() if margin is None else ("deficit_mm2",))
        ct = tuple(_ct(ct_final, n, last[0]) for n in names)

        def reverse_scan(ct, lins, kins, last):  # its name marks it: ran_in
            return reverse(k, ct, lins, kins, last, unroll)

        ct, avoid_ct, goal_ct = jax.jit(reverse_scan)(ct, lins, kins, last)
        ct_init = init_like(ct_final, dict(zip(names, ct, strict=True)))
        return None, None, None, ct_init, avoid_ct, goal_ct, None

    run.defvjp(fwd, bwd, symbolic_zeros=True)
    return run(plain, config, scene, init, avoid, goal, margin)


def reverse(k, ct, lins, kins, last, unroll=1):
    """The reverse scan: the final carry's cotangent ``ct`` (float fields)
    -> the initial carry's, and the (avoid, goal) tables' cotangents.

    :func:`scan` calls it in a jit of its own only so that a program's
    jaxpr names it (``jit[name=reverse_scan]``): :func:`ran_in` tells which
    reverse pass a gradient runs (XLA inlines the call: the same program).
    """
    after = jax.tree_util.tree_map(
        lambda a, z: jnp.concatenate([a[1:], z[None]]), kins, last
    )
    zeros = (jnp.zeros_like(k.avoid), jnp.zeros_like(k.goal))

    def back(carry, xs):
        ct, acc = carry
        lin, now, nxt = xs
        ct, tables = _step_bwd(k, ct, lin, now, nxt)
        if tables is not None:
            acc = tuple(a + t for a, t in zip(acc, tables, strict=True))
        return (ct, acc), None

    (ct, acc), _ = jax.lax.scan(
        back, (ct, zeros), (lins, kins, after), reverse=True, unroll=unroll
    )
    return ct, acc[0], acc[1]


def ran_in(fun, *args) -> bool:
    """Whether ``jax.value_and_grad(fun)(*args)`` runs this module's reverse
    scan (else autodiff's) for at least one rollout; traces, runs nothing."""
    jaxpr = jax.make_jaxpr(jax.value_and_grad(fun))(*args)
    return re.search(r"\bname=reverse_scan\s", str(jaxpr)) is not None


def _instantiate(ct, like):
    """A cotangent pytree with its symbolic zeros as arrays (float0 where
    the primal is an integer or bool)."""

    def one(c, x):
        if not isinstance(c, SymbolicZero):
            return c
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.zeros_like(x)
        return np.zeros(x.shape, jax.dtypes.float0)

    return jax.tree_util.tree_map(
        one, ct, like, is_leaf=lambda c: isinstance(c, SymbolicZero)
    )


def _kin(carry):
    return (carry.cos_heading, carry.sin_heading, carry.pending_mm, carry.moving)


def _ct(ct_final, name, like):
    value = getattr(ct_final, name)
    if isinstance(value, SymbolicZero):
        return jnp.zeros_like(like)
    return value


def init_like(ct_final, floats):
    """The carry's cotangent: ``floats`` for the float fields, None (zero) else."""
    return type(ct_final)(**{n: floats.get(n) for n in ct_final._fields})
