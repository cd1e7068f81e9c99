"""Infrared range sensors: rays against axis-aligned rectangular obstacles.

A sensor is a ray from an origin along an angle; it reads the distance to the
nearest boundary of any obstacle on the ray, clipped at its range
(section 4.1, Fig. 3 and 5 of the paper). Obstacles are padded arrays
(``centers`` (N, 2), ``sides`` (N,)); a side <= 0 marks an empty slot, so
scenarios with different obstacle counts stack and vmap. They are squares of
side ``sides``, or, given ``heights`` (N,), rectangles ``sides`` wide (along
x) and ``heights`` high (along y): the slab test below takes the half-extents
``(w / 2, h / 2)``. An arena's walls are four such rectangles
(:func:`kdiff.world.scenario.arena_walls`), so a ray that would leave the arena
reads the distance to its wall.

Layouts (:class:`SensorLayout`):

- ``paper``: the paper's three sensors, left ``a + pi/6`` (d_g), front ``a``
  (d_a), right ``a - pi/6`` (d_d), 50 mm each (``three_ray_layout``).
- ``long``: the same with the front sensor reaching 300 mm (section 4.1).
- ``ir8``: the Khepera II's eight IR directions (``khepera_ir_layout``), grouped
  into the controller's three inputs by taking the minimum per group.

The paper's own distance formula, eq. (2)-(7), is :func:`paper_sensor_form`.
Read literally it is not a distance: ``(Y_i - b) / tan(theta)`` with
``b = Y_R - tan(theta) X_R`` is the abscissa ``X_i`` of the hit point. The
Euclidean distance is ``(X_i - X_R) / cos(theta)``
(:func:`distance_from_paper_form`); ``tests/model/test_sensors.py`` shows the relation.
Eq. (4) also reuses ``Y_i2`` and ``b_2`` (front sensor) where the right sensor's
``Y_i3`` and ``b_3`` (eq. 7) are meant.

Smoothness: a reading is smooth in the pose while the ray hits the same face of
the same obstacle; it jumps at a hit/miss transition or when the nearest face
changes, and is flat (zero gradient) when clipped at the range. Gradients are
NaN-free everywhere, including rays parallel to a face (safe reciprocal).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.model.robot import Pose
from kdiff.pytree import pytree_dataclass, static_field

PAPER_SENSOR_OFFSET_RAD = math.pi / 6
# Khepera II IR sensor directions relative to the heading, sensors 0..7 of the
# K-Team manual: left side, front-left diagonal, two front, front-right diagonal,
# right side, and two at the back. Approximate mounting angles.
KHEPERA_IR_ANGLES_DEG = (90.0, 45.0, 10.0, -10.0, -45.0, -90.0, -170.0, 170.0)
_BIG = 1e30
_TINY = 1e-12


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class SensorLayout:
    """Where the robot's rays point and how far they reach.

    Attributes:
        angles_rad: mounting direction of each ray relative to the heading,
            shape (n_rays,).
        ranges_mm: maximum range of each ray, shape (n_rays,).
        mount_radius_mm: rays start this far from the robot centre, in their
            mounting direction (0: the paper's particle, sensors at the centre;
            35 mm: on the Khepera II's rim).
        beam_offsets_rad: each ray points at ``angle + offset`` (shape
            (n_rays,), or None for zeros); several rays with one mount and
            spread offsets model an IR sensor's beam width.
        name: label (static).
        groups: for each controller input (left, front, right), the ray indices
            whose minimum it reads (static).
    """

    angles_rad: jax.Array
    ranges_mm: jax.Array
    mount_radius_mm: float = 0.0
    beam_offsets_rad: jax.Array | None = None
    name: str = static_field("paper")
    groups: tuple[tuple[int, ...], ...] = static_field(((0,), (1,), (2,)))


def three_ray_layout(
    front_range_mm: float = 50.0,
    side_range_mm: float = 50.0,
    mount_radius_mm: float = 0.0,
    offset_rad: float = PAPER_SENSOR_OFFSET_RAD,
) -> SensorLayout:
    """The paper's layout: left ``+offset``, front ``0``, right ``-offset``."""
    for name, val in (
        ("front_range_mm", front_range_mm),
        ("side_range_mm", side_range_mm),
    ):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive finite number, got {val}")
    if not (math.isfinite(mount_radius_mm) and mount_radius_mm >= 0):
        raise ValueError(f"mount_radius_mm must be >= 0, got {mount_radius_mm}")
    return SensorLayout(
        angles_rad=jnp.array([offset_rad, 0.0, -offset_rad]),
        ranges_mm=jnp.array([side_range_mm, front_range_mm, side_range_mm]),
        mount_radius_mm=mount_radius_mm,
        name="long" if front_range_mm != side_range_mm else "paper",
    )


def khepera_ir_layout(
    range_mm: float = 50.0,
    mount_radius_mm: float = 35.0,
    long_front_range_mm: float | None = None,
    beam_half_width_deg: float = 15.0,
    rays_per_beam: int = 3,
) -> SensorLayout:
    """The Khepera II's eight IR sensors, grouped into left/front/right.

    Each sensor is a beam of ``rays_per_beam`` rays spread over
    ``+-beam_half_width_deg`` (a real IR emitter lights a cone; a single ray
    per sensor leaves gaps in which a square's corner reaches the 70 mm body
    unseen). Left reads sensors 0-1 (90 and 45 deg), front 2-3 (+-10 deg),
    right 4-5 (-45 and -90 deg); the two rear sensors are measured but unused
    by the avoidance controller. ``long_front_range_mm`` adds the paper's extra
    long-range sensor as one more ray straight ahead, in the front group.
    """
    for name, val in (
        ("range_mm", range_mm),
        ("long_front_range_mm", long_front_range_mm),
    ):
        if val is not None and not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive finite number, got {val}")
    if rays_per_beam < 1:
        raise ValueError(f"rays_per_beam must be >= 1, got {rays_per_beam}")
    spread = (
        np.linspace(-beam_half_width_deg, beam_half_width_deg, rays_per_beam)
        if rays_per_beam > 1
        else np.zeros(1)
    )
    angles = np.repeat(KHEPERA_IR_ANGLES_DEG, rays_per_beam)
    offsets = np.tile(spread, len(KHEPERA_IR_ANGLES_DEG))
    ranges = np.full(angles.shape, range_mm)

    def rays_of(*sensor_ids):
        return tuple(
            i * rays_per_beam + j for i in sensor_ids for j in range(rays_per_beam)
        )

    groups = (rays_of(0, 1), rays_of(2, 3), rays_of(4, 5))
    if long_front_range_mm is not None:
        angles = np.append(angles, 0.0)
        offsets = np.append(offsets, 0.0)
        ranges = np.append(ranges, long_front_range_mm)
        groups = (groups[0], groups[1] + (len(angles) - 1,), groups[2])
    return SensorLayout(
        angles_rad=jnp.deg2rad(jnp.asarray(angles)),
        ranges_mm=jnp.asarray(ranges),
        mount_radius_mm=mount_radius_mm,
        beam_offsets_rad=jnp.deg2rad(jnp.asarray(offsets)),
        name="ir8" if long_front_range_mm is None else "ir8+long",
        groups=groups,
    )


def _safe_reciprocal(d: jax.Array) -> jax.Array:
    """1/d, or a huge finite value of the same sign near 0 (NaN-free grads)."""
    small = jnp.abs(d) < _TINY
    d_safe = jnp.where(small, 1.0, d)
    return jnp.where(small, jnp.where(d >= 0, _BIG, -_BIG), 1.0 / d_safe)


def ray_box_distance(
    origin: jax.Array,
    direction: jax.Array,
    center: jax.Array,
    side: jax.Array,
    height: jax.Array | None = None,
) -> jax.Array:
    """Distance along a unit ray to one axis-aligned square (slab method).

    Returns 0 if the origin is inside the square and ``inf`` if the ray misses
    it or the slot is padding (``side <= 0``). The square is closed: a ray
    grazing along any face hits it. With ``height`` the box is a rectangle,
    ``side`` along x and ``height`` along y. Shapes: origin, direction, center
    (2,); side, height (); result ().
    """
    half = 0.5 * side if height is None else 0.5 * jnp.stack([side, height])
    lo, hi = center - half, center + half
    inv = _safe_reciprocal(direction)
    t1 = (lo - origin) * inv
    t2 = (hi - origin) * inv
    # A ray parallel to an axis stays in that slab forever or never enters it.
    # Decide it from the origin, not from 0 * _BIG: that product is 0 on the
    # slab's upper face, which made grazing the top/right face a miss.
    parallel = jnp.abs(direction) < _TINY
    in_slab = (origin >= lo) & (origin <= hi)
    unbounded = jnp.where(in_slab, _BIG, -_BIG)
    t_near = jnp.max(jnp.where(parallel, -unbounded, jnp.minimum(t1, t2)))
    t_far = jnp.min(jnp.where(parallel, unbounded, jnp.maximum(t1, t2)))
    hit = (t_near <= t_far) & (t_far >= 0.0) & (side > 0)
    return jnp.where(hit, jnp.maximum(t_near, 0.0), jnp.inf)


def _nearest_hit(
    origin: jax.Array,
    direction: jax.Array,
    centers: jax.Array,
    sides: jax.Array,
    max_range: jax.Array,
    heights: jax.Array | None = None,
) -> jax.Array:
    if heights is None:
        per_box = jax.vmap(ray_box_distance, in_axes=(None, None, 0, 0))(
            origin, direction, jnp.asarray(centers), jnp.asarray(sides)
        )
    else:
        per_box = jax.vmap(ray_box_distance, in_axes=(None, None, 0, 0, 0))(
            origin,
            direction,
            jnp.asarray(centers),
            jnp.asarray(sides),
            jnp.asarray(heights),
        )
    return jnp.minimum(jnp.min(per_box, initial=jnp.inf), max_range)


def ray_distance(
    origin: jax.Array,
    angle: jax.Array,
    centers: jax.Array,
    sides: jax.Array,
    max_range: jax.Array,
    *,
    heights: jax.Array | None = None,
) -> jax.Array:
    """Reading of one ray: distance to the nearest obstacle, clipped at range.

    Args:
        origin: ray start (x_mm, y_mm), shape (2,).
        angle: ray direction in the world frame, radians, shape ().
        centers: obstacle centres, shape (N, 2), mm.
        sides: obstacle side lengths (x extents), shape (N,), mm; <= 0 marks
            padding.
        max_range: sensor range, mm, shape ().
        heights: obstacle y extents, shape (N,), mm; None: squares.

    Returns:
        Distance in mm, shape (), in ``[0, max_range]``; ``max_range`` when
        nothing is within range.
    """
    direction = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    return _nearest_hit(
        jnp.asarray(origin), direction, centers, sides, max_range, heights
    )


def _rotate(c: jax.Array, s: jax.Array, offsets: jax.Array) -> jax.Array:
    """Unit vectors at ``heading + offsets`` from the heading's cos and sin.

    The offsets are parameters (not batched), so their cos/sin are computed
    once per batch, not once per robot: one sin/cos pair serves every ray.
    """
    co, so = jnp.cos(offsets), jnp.sin(offsets)
    return jnp.stack([c * co - s * so, s * co + c * so], axis=-1)


def ray_origins(pose: Pose, layout: SensorLayout) -> tuple[jax.Array, jax.Array]:
    """World-frame origins (n_rays, 2) and unit directions (n_rays, 2)."""
    c, s = jnp.cos(pose.heading_rad), jnp.sin(pose.heading_rad)
    mounts = _rotate(c, s, layout.angles_rad)
    centre = jnp.stack([pose.x_mm, pose.y_mm])
    origins = centre + layout.mount_radius_mm * mounts
    if layout.beam_offsets_rad is None:
        return origins, mounts
    return origins, _rotate(c, s, layout.angles_rad + layout.beam_offsets_rad)


def read_rays(
    pose: Pose,
    layout: SensorLayout,
    centers: jax.Array,
    sides: jax.Array,
    heights: jax.Array | None = None,
) -> jax.Array:
    """All raw ray readings of a layout at a pose, shape (n_rays,), mm.

    ``heights`` (N,) makes the obstacles rectangles (None: squares).
    """
    origins, directions = ray_origins(pose, layout)
    return jax.vmap(_nearest_hit, in_axes=(0, 0, None, None, 0, None))(
        origins, directions, centers, sides, layout.ranges_mm, heights
    )


def read_inputs(
    pose: Pose,
    layout: SensorLayout,
    centers: jax.Array,
    sides: jax.Array,
    heights: jax.Array | None = None,
) -> jax.Array:
    """The avoidance controller's inputs ``(d_g, d_a, d_d)``, shape (3,), mm.

    Each input is the minimum reading of its group of rays; ``heights`` as
    in :func:`read_rays`.
    """
    raw = read_rays(pose, layout, centers, sides, heights)
    if layout.groups == tuple((i,) for i in range(raw.shape[0])):
        return raw  # one ray per input: nothing to combine
    member = _group_mask(layout)  # (n_inputs, n_rays), static
    group_range = input_ranges(layout)
    # A ray that sees nothing reports its group's range, not its own (a short
    # ray must not mask what a longer one in its group sees). Masks rather
    # than gathers keep this a fused elementwise kernel.
    seen = jnp.where(
        raw[None, :] < layout.ranges_mm[None, :], raw[None, :], group_range[:, None]
    )
    return jnp.min(jnp.where(member, seen, jnp.inf), axis=-1)


def _group_mask(layout: SensorLayout) -> np.ndarray:
    n_rays = layout.ranges_mm.shape[0]
    mask = np.zeros((len(layout.groups), n_rays), dtype=bool)
    for i, g in enumerate(layout.groups):
        mask[i, list(g)] = True
    return mask


def input_ranges(layout: SensorLayout) -> jax.Array:
    """Range of each controller input (left, front, right), shape (3,), mm."""
    member = _group_mask(layout)
    return jnp.max(jnp.where(member, layout.ranges_mm[None, :], -jnp.inf), axis=-1)


def paper_sensor_form(pose: Pose, hit_y_mm: jax.Array, offset_rad: float) -> jax.Array:
    """Eq. (2)-(7) exactly as printed, for a sensor at ``heading + offset``.

    ``d = (Y_i - b) / tan(a + offset)`` with ``b = Y_R - tan(a + offset) X_R``.
    Algebraically this is the abscissa ``X_i`` of the hit point (the line
    ``y = tan(theta) x + b`` passes through it), not a distance; it is singular
    where ``tan`` is (rays along the y axis) or zero (rays along the x axis).
    """
    theta = pose.heading_rad + offset_rad
    b = pose.y_mm - jnp.tan(theta) * pose.x_mm
    return (hit_y_mm - b) / jnp.tan(theta)


def distance_from_paper_form(
    pose: Pose, paper_value: jax.Array, offset_rad: float
) -> jax.Array:
    """Corrected reading: Euclidean distance ``(X_i - X_R) / cos(theta)``."""
    theta = pose.heading_rad + offset_rad
    return (paper_value - pose.x_mm) / jnp.cos(theta)
