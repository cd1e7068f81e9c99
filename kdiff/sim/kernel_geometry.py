"""Geometry of the batch-minor kernel (:mod:`kdiff.sim.kernel`), one (B,) array each.

The batch's scene (target, boxes) and sensor layout as per-ray constants, and
the pieces of one step that are pure geometry: the distance to the target,
the body's signed clearance to the nearest box, and one ray against every box
(:func:`kdiff.model.sensors.ray_distance`'s slab test, on every box at once as
(N, B) arrays). Same formulas and the same NaN-free double-``where`` guards
as the reference in :mod:`kdiff.model.sensors` and :mod:`kdiff.sim`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from kdiff.model import sensors


def safe_reciprocal(d):
    small = jnp.abs(d) < sensors._TINY
    d_safe = jnp.where(small, 1.0, d)
    return jnp.where(
        small, jnp.where(d >= 0, sensors._BIG, -sensors._BIG), 1.0 / d_safe
    )


class Scene(NamedTuple):
    """The batch's geometry, batch-minor: target (B,), boxes (N, B)."""

    tx: jax.Array
    ty: jax.Array
    cx: jax.Array
    cy: jax.Array
    half: jax.Array  # half-extent along x
    half_y: jax.Array  # half-extent along y
    lo_x: jax.Array
    hi_x: jax.Array
    lo_y: jax.Array
    hi_y: jax.Array
    has_box: jax.Array  # bool, False for an empty slot


class Rays(NamedTuple):
    """The sensor layout as per-ray constants (R,) and the input grouping."""

    cm: jax.Array  # cos/sin of each mount angle
    sm: jax.Array
    cd: jax.Array  # cos/sin of each beam direction
    sd: jax.Array
    ranges: jax.Array
    mount_mm: float
    groups: tuple | None  # None: one ray per input
    in_ranges: jax.Array  # (inputs,) the range an input reads on a miss


def scene(scenarios) -> Scene:
    cx, cy = scenarios.centers[:, :, 0].T, scenarios.centers[:, :, 1].T  # (N, B)
    sides = scenarios.sides.T
    # Half-extents along x and y: rectangles (scenario.heights), or squares.
    half = 0.5 * sides
    half_y = half if scenarios.heights is None else 0.5 * scenarios.heights.T
    return Scene(
        tx=scenarios.target[:, 0],
        ty=scenarios.target[:, 1],
        cx=cx,
        cy=cy,
        half=half,
        half_y=half_y,
        lo_x=cx - half,
        hi_x=cx + half,
        lo_y=cy - half_y,
        hi_y=cy + half_y,
        has_box=sides > 0,
    )


def rays(layout) -> Rays:
    angles = jnp.asarray(layout.angles_rad)
    ranges = jnp.asarray(layout.ranges_mm)
    n_rays = ranges.shape[0]
    cm, sm = jnp.cos(angles), jnp.sin(angles)
    if layout.beam_offsets_rad is None:
        cd, sd = cm, sm
    else:
        beam = angles + layout.beam_offsets_rad
        cd, sd = jnp.cos(beam), jnp.sin(beam)
    grouped = layout.groups != tuple((i,) for i in range(n_rays))
    return Rays(
        cm=cm,
        sm=sm,
        cd=cd,
        sd=sd,
        ranges=ranges,
        mount_mm=layout.mount_radius_mm,
        groups=layout.groups if grouped else None,
        in_ranges=sensors.input_ranges(layout),
    )


def target_terms(scene: Scene, x, y):
    dx, dy = scene.tx - x, scene.ty - y
    sq = dx * dx + dy * dy
    root = jnp.sqrt(jnp.where(sq == 0, 1.0, sq))
    return dx, dy, sq, root


def distance(scene: Scene, x, y):
    _, _, sq, root = target_terms(scene, x, y)
    return jnp.where(sq == 0, 0.0, root)


class _BoxAxis(NamedTuple):
    """How the geometry holds the boxes: an (N, B) axis, or (B,) for one box.

    With one box (the paper preset) there is nothing to reduce over, and the
    (B,) form keeps the paper's compiled step as it was: with a (1, B)
    reduction its value_and_grad ran about 7% slower.
    """

    field: Callable  # a box field (N, B) -> the form computed on
    row: Callable  # (values in that form, n) -> box n's (B,) values
    nearest: Callable  # values in that form -> their minimum over the boxes


def _box_axis(num: int) -> _BoxAxis:
    if num == 1:
        return _BoxAxis(lambda a: a[0], lambda a, n: a, lambda v: v)
    return _BoxAxis(
        lambda a: a,
        lambda a, n: a[n],
        lambda v: jnp.min(v, axis=0, initial=jnp.inf),  # inf: no boxes
    )


def clearance(scene: Scene, radius_mm, x, y):
    """Signed distance from the robot's body to the nearest box (mm).

    Every box at once, as (N, B) arrays reduced over the boxes (see
    :func:`_slab_hits` for why not a loop over them).
    """
    axis = _box_axis(scene.cx.shape[0])
    box = axis.field
    qx = jnp.abs(x - box(scene.cx)) - box(scene.half)
    qy = jnp.abs(y - box(scene.cy)) - box(scene.half_y)
    px, py = jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0)
    sq = px * px + py * py
    out = jnp.where(sq == 0, 0.0, jnp.sqrt(jnp.where(sq == 0, 1.0, sq)))
    inside = jnp.minimum(jnp.maximum(qx, qy), 0.0)
    gap = jnp.where(box(scene.has_box), out + inside, jnp.inf)
    return axis.nearest(gap) - radius_mm


def _slab_hits(scene: Scene, ox, oy, dx, dy, track: bool = False):
    """Nearest hit over every box; with ``track``, also which face it is on.

    Returns ``best`` (B,) (inf on a miss), and with ``track`` the selected
    face: ``(face_value, on_x)``, where ``face_value(fields)`` picks the
    face's lo_x, hi_x, lo_y or hi_y of a :class:`Scene` of values or
    tangents and ``on_x`` says the face is normal to x, and ``moving`` (False
    where the reading is locally constant: a miss, an origin inside the box,
    a ray parallel to the face).

    The slab test runs on every box at once, as (N, B) arrays, and ``best``
    is their minimum over the boxes. An unrolled loop over the boxes (what
    this was until 2026-12-23) gave the same readings bit for bit, but XLA:CPU
    fused it into more and shorter loops: khepera's 3 boxes x 8 rays forward
    went from 2.2e6 to 4.5e6 robot-steps/s at batch 4096 with this form
    (value_and_grad 1.2x faster, compile time of both about halved; the paper
    preset's single box unchanged), measured side by side in one process.
    The selected face is the first box's with the smallest hit, as the
    loop's strict ``<`` chose it.
    """
    ix, iy = safe_reciprocal(dx), safe_reciprocal(dy)
    par_x = jnp.abs(dx) < sensors._TINY
    par_y = jnp.abs(dy) < sensors._TINY
    big = sensors._BIG
    num = scene.cx.shape[0]
    axis = _box_axis(num)
    box, row = axis.field, axis.row
    lo_x, hi_x = box(scene.lo_x), box(scene.hi_x)
    lo_y, hi_y = box(scene.lo_y), box(scene.hi_y)
    t1x, t2x = (lo_x - ox) * ix, (hi_x - ox) * ix
    t1y, t2y = (lo_y - oy) * iy, (hi_y - oy) * iy
    # A ray parallel to a slab is inside it for every t or for none.
    ub_x = jnp.where((ox >= lo_x) & (ox <= hi_x), big, -big)
    ub_y = jnp.where((oy >= lo_y) & (oy <= hi_y), big, -big)
    near_x = jnp.where(par_x, -ub_x, jnp.minimum(t1x, t2x))
    near_y = jnp.where(par_y, -ub_y, jnp.minimum(t1y, t2y))
    near = jnp.maximum(near_x, near_y)
    far = jnp.minimum(
        jnp.where(par_x, ub_x, jnp.maximum(t1x, t2x)),
        jnp.where(par_y, ub_y, jnp.maximum(t1y, t2y)),
    )
    hit = (near <= far) & (far >= 0.0) & box(scene.has_box)
    candidate = jnp.where(hit, jnp.maximum(near, 0.0), jnp.inf)  # (N, B)
    if track == "reduce" and num > 1:
        return _first_nearest(
            scene,
            candidate,
            (ox, oy, ix, iy),
            (near_x, near_y, par_x, par_y),
            (t1x, t2x, t1y, t2y),
            hit & (near > 0.0),
        )
    best = axis.nearest(candidate)
    if not track:
        return best, None, None
    first = jnp.full(best.shape, num, jnp.int32)  # num: no box hit
    for n in range(num - 1, -1, -1):
        first = jnp.where(row(candidate, n) == best, n, first)
    first = jnp.where(best < jnp.inf, first, num)
    x_face = near_x >= near_y
    low_x, low_y = t1x <= t2x, t1y <= t2y  # entering through lo_x / lo_y
    varies = (near > 0.0) & ~jnp.where(x_face, par_x, par_y)

    def chosen(values):
        """The first nearest box's entry of (N, B) ``values`` (0 on a miss)."""
        out = jnp.zeros(best.shape, values.dtype)
        for n in range(num):
            out = jnp.where(first == n, row(values, n), out)
        return out

    def face_value(fields: Scene):
        """``fields``' lo_x, hi_x, lo_y or hi_y, whichever face was hit."""
        return chosen(
            jnp.where(
                x_face,
                jnp.where(low_x, box(fields.lo_x), box(fields.hi_x)),
                jnp.where(low_y, box(fields.lo_y), box(fields.hi_y)),
            )
        )

    return best, (face_value, chosen(x_face)), chosen(hit & varies)


def _first_nearest(scene, candidate, ray, nears, ts, hit_ahead):
    """:func:`face_coefficients` for several boxes, in one reduction.

    The coefficients of every box's face, then one variadic reduction over
    the boxes picks the first nearest box's (as ``_slab_hits(track=True)``
    does): XLA then computes each ray's slab tests once, in that reduction's
    loop, where the selects of ``chosen`` are fused into each of their
    consumers. Returns ``best, (ax, ay, bx, by)``.
    """
    ox, oy, ix, iy = ray
    near_x, near_y, par_x, par_y = nears
    t1x, t2x, t1y, t2y = ts
    on_x = near_x >= near_y
    plane = jnp.where(
        on_x,
        jnp.where(t1x <= t2x, scene.lo_x, scene.hi_x),
        jnp.where(t1y <= t2y, scene.lo_y, scene.hi_y),
    )
    moving = hit_ahead & ~jnp.where(on_x, par_x, par_y)
    o, inv = jnp.where(on_x, ox, oy), jnp.where(on_x, ix, iy)
    a = jnp.where(moving, inv, 0.0)
    b = jnp.where(moving, (plane - o) * inv * inv, 0.0)
    index = jax.lax.broadcasted_iota(jnp.int32, candidate.shape, 0)

    def pick(u, v):
        take_u = (u[0] < v[0]) | ((u[0] == v[0]) & (u[-1] < v[-1]))
        return tuple(jnp.where(take_u, p, q) for p, q in zip(u, v, strict=True))

    operands = (
        candidate,
        jnp.where(on_x, a, 0.0),
        jnp.where(on_x, 0.0, a),
        jnp.where(on_x, b, 0.0),
        jnp.where(on_x, 0.0, b),
        index,
    )
    inits = (jnp.inf, 0.0, 0.0, 0.0, 0.0, candidate.shape[0])
    inits = tuple(jnp.asarray(v, x.dtype) for v, x in zip(inits, operands, strict=True))
    best, ax, ay, bx, by, _ = jax.lax.reduce(operands, inits, pick, (0,))
    return best, (ax, ay, bx, by)


@jax.custom_jvp
def ray_hit(scene: Scene, ox, oy, dx, dy):
    """Distance along the ray (ox, oy) + t (dx, dy) to the nearest box, or inf.

    :func:`kdiff.model.sensors.ray_distance`'s slab test, one ray against every box.

    Gradient contract: the derivative is the selected face's, ``t = (plane -
    o) / d`` along the axis of the face hit (zero on a miss, inside a box, or
    parallel to the face), which is what autodiff of the min/max chain gives
    away from ties; written as a JVP rule so that reverse mode transposes
    a few products per ray instead of the chain's selects (each box added
    about 43 fused loops to the backward step). The forward is unchanged.
    """
    return _slab_hits(scene, ox, oy, dx, dy)[0]


def hit_coefficients(scene: Scene, ox, oy, dx, dy):
    """:func:`ray_hit` and the coefficients of its derivative.

    Returns ``(best, face_value, a, (ax, ay, bx, by))``: the reading, the
    selected face's picker (see :func:`_slab_hits`), and the coefficients of
    ``dt = a * d_plane - ax * d_ox - ay * d_oy - bx * d_dx - by * d_dy``
    (zero where the reading is locally constant).
    """
    best, (face_value, on_x), moving = _slab_hits(scene, ox, oy, dx, dy, track=True)
    # The selected face's plane, picked per box (N, B) and then of the box
    # hit: a select per box, not one per box and face (that cost
    # value_and_grad 1.2x on khepera, measured in one process).
    a, coefficients = _coefficients(ox, oy, dx, dy, face_value(scene), on_x, moving)
    return best, face_value, a, coefficients


def face_coefficients(scene: Scene, ox, oy, dx, dy):
    """:func:`hit_coefficients`' ``(best, (ax, ay, bx, by))``; with several
    boxes, picked by one reduction over them (:func:`_first_nearest`)."""
    if scene.cx.shape[0] == 1:
        # One box: reduce over it and an empty copy (has_box False, never
        # hit), so that the slab test still runs in one loop.
        scene = Scene(
            *(jnp.concatenate([f, f]) for f in scene[:-1]),
            jnp.concatenate([scene.has_box, jnp.zeros_like(scene.has_box)]),
        )
    return _slab_hits(scene, ox, oy, dx, dy, track="reduce")


def _coefficients(ox, oy, dx, dy, plane, on_x, moving):
    o, d = jnp.where(on_x, ox, oy), jnp.where(on_x, dx, dy)
    inv = safe_reciprocal(d)
    # t = (plane - o) * inv: dt = (d_plane - d_o) * inv - (plane - o) inv^2 d_d.
    a = jnp.where(moving, inv, 0.0)
    b = jnp.where(moving, (plane - o) * inv * inv, 0.0)
    ax, ay = jnp.where(on_x, a, 0.0), jnp.where(on_x, 0.0, a)
    bx, by = jnp.where(on_x, b, 0.0), jnp.where(on_x, 0.0, b)
    return a, (ax, ay, bx, by)


@ray_hit.defjvp
def _ray_hit_jvp(primals, tangents):
    scene, ox, oy, dx, dy = primals
    d_scene, d_ox, d_oy, d_dx, d_dy = tangents
    best, face_value, a, coefficients = hit_coefficients(scene, ox, oy, dx, dy)
    # The coefficients of the origin's and direction's tangents, per axis,
    # are named so that kdiff.sim.kernel's checkpoint policy saves them: reverse
    # mode then transposes four products instead of re-running the slab test.
    ax, ay, bx, by = (checkpoint_name(v, "ray_jvp") for v in coefficients)
    d_t = a * face_value(d_scene) - ax * d_ox - ay * d_oy - bx * d_dx - by * d_dy
    return best, d_t
