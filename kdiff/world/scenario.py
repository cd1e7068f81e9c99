"""Scenarios: start pose, target, obstacles and walls, validated before tracing.

A :class:`Scenario` is a pytree of arrays, so a batch of scenarios is the same
class with a leading axis and vmaps directly. Obstacles are padded to a fixed
number of slots; a slot with side 0 is empty (see :mod:`kdiff.model.sensors`).

Obstacles are axis-aligned rectangles: ``sides`` is each one's extent along
x (its width) and ``heights`` its extent along y. ``heights=None`` (the
default, and what :func:`make_scenario` keeps when every obstacle is a square)
means squares, ``heights == sides``: such a scenario is exactly what it was
before rectangles existed (same pytree, same arrays, same numbers).

An arena (``make_scenario(..., arena_mm=...)``) is four wall rectangles of
:data:`WALL_THICKNESS_MM` just outside its box, appended after the obstacles
(:func:`arena_walls`). Walls are obstacles like any other: the rays read them
(a ray that would leave the box hits a wall's inner face), the collision test
stops a body that touches one, and the lower bound
(:mod:`kdiff.analysis.lower_bound`) cannot leave the box, because the four walls
overlap at the corners and close it. Only drawings depend on the thickness.

Units: mm and rad. The paper's obstacle is a square of side 50 mm (section
4.1), the default side here. The paper never gives the start heading; when it
is omitted the robot starts facing the target (our convention, stated in the
results).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from kdiff import validate
from kdiff.pytree import pytree_dataclass
from kdiff.world.geometry import box_clearance, in_contact

DEFAULT_SIDE_MM = 50.0
# Walls are drawn this thick; nothing simulated depends on it (module doc).
WALL_THICKNESS_MM = 20.0


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """One navigation task (or a batch of them, with leading axes).

    Attributes:
        start: ``(x_mm, y_mm, heading_rad)``, shape (3,).
        target: ``(x_mm, y_mm)``, shape (2,).
        centers: obstacle centres, shape (N, 2), mm.
        sides: obstacle sides (x extents, widths), shape (N,), mm; 0 marks an
            empty slot.
        heights: obstacle y extents, shape (N,), mm, or None: squares
            (``heights == sides``). Use :func:`heights_of` to read it.
    """

    start: jax.Array
    target: jax.Array
    centers: jax.Array
    sides: jax.Array
    heights: jax.Array | None = None


def heights_of(scenario: Scenario):
    """The obstacles' y extents: ``scenario.heights``, or the sides (squares)."""
    return scenario.sides if scenario.heights is None else scenario.heights


def arena_box(arena_mm: Sequence[float]) -> tuple[float, float, float, float]:
    """``(x_min, y_min, x_max, y_max)`` mm of an arena given as ``(W, H)``
    (from the origin to ``(W, H)``) or as ``(x_min, y_min, x_max, y_max)``.

    Raises:
        ValueError: naming ``arena_mm``, for a non-number, a wrong length, an
            empty box, or walls beyond the supported coordinate range.
    """
    a = validate.numbers_of("arena_mm", arena_mm, (2, 4))
    box = (0.0, 0.0, a[0], a[1]) if len(a) == 2 else a
    for axis, name in ((0, "x"), (1, "y")):
        lo, hi = box[axis], box[axis + 2]
        if not hi - lo >= validate.COORD_RESOLUTION_MM:
            raise ValueError(
                f"arena_mm {a} must span a positive {name} range, got "
                f"[{lo:g}, {hi:g}] mm"
            )
        reach = max(abs(lo), abs(hi)) + WALL_THICKNESS_MM
        if reach > validate.COORD_LIMIT_MM:
            raise ValueError(
                f"arena_mm {a}: its walls reach {reach:g} mm from the origin, "
                f"beyond the supported {validate.COORD_LIMIT_MM:g} mm"
            )
    return tuple(float(v) for v in box)


def arena_walls(arena_mm: Sequence[float]) -> list[tuple[float, float, float, float]]:
    """The four walls of an arena as rectangles ``(x_mm, y_mm, w_mm, h_mm)``.

    Each lies just outside the box (:func:`arena_box`), :data:`WALL_THICKNESS_MM`
    thick; the bottom and top walls run over the corners, so the four overlap
    there and close the box (no seam for a ray or a path). Order: bottom,
    top, left, right.
    """
    x0, y0, x1, y1 = arena_box(arena_mm)
    t = WALL_THICKNESS_MM
    long_x, long_y = x1 - x0 + 2 * t, y1 - y0 + 2 * t
    mid_x, mid_y = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return [
        (mid_x, y0 - 0.5 * t, long_x, t),
        (mid_x, y1 + 0.5 * t, long_x, t),
        (x0 - 0.5 * t, mid_y, t, long_y),
        (x1 + 0.5 * t, mid_y, t, long_y),
    ]


@jax.jit
def _contact_gaps(point: jax.Array, centers, sides, heights, radius_mm):
    """Body clearance to each obstacle, computed as the rollout computes it."""
    per_box = jax.vmap(box_clearance, in_axes=(None, 0, 0, 0))(
        point, centers, sides, heights
    )
    return per_box - radius_mm


def check_shapes(scenario: Scenario) -> None:
    """Check a single (unbatched) scenario's shapes and dtypes; ValueError naming
    the field. Shapes are static, so this works on traced scenarios too: the
    rollout calls it (vmap a batch, so that each instance has these shapes).
    """
    n = np.shape(scenario.sides)
    want = {"start": (3,), "target": (2,), "centers": n + (2,), "sides": n}
    if scenario.heights is not None:
        want["heights"] = n
    if len(n) != 1:
        raise ValueError(
            f"Scenario.sides must have shape (N,) for one scenario, got {n} "
            "(vmap over a batch of scenarios)"
        )
    for name, shape in want.items():
        leaf = getattr(scenario, name)
        if not hasattr(leaf, "dtype"):
            raise ValueError(
                f"Scenario.{name} must be an array, got {leaf!r} (build scenarios "
                "with make_scenario)"
            )
        if tuple(np.shape(leaf)) != shape:
            raise ValueError(
                f"Scenario.{name} must have shape {shape}, got "
                f"{tuple(np.shape(leaf))} (build scenarios with make_scenario; "
                "vmap over a batch)"
            )
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            raise ValueError(
                f"Scenario.{name} must be a floating-point array, got dtype "
                f"{leaf.dtype}"
            )


def check_batch(scenarios: Scenario, field: str = "scenarios") -> int:
    """Check a batch of scenarios (leading axis B) before tracing; returns B.

    The batched entry points' check (:func:`kdiff.sim.rollout_batch` and its
    siblings), as :func:`make_scenario` checks one scenario: every leaf a
    floating-point array of its shape, ``start`` (B, 3), ``target`` (B, 2),
    ``centers`` (B, N, 2), ``sides`` and ``heights`` (B, N) with one B and
    N <= :data:`kdiff.validate.MAX_SLOTS` (nothing is broadcast); when the
    leaves are concrete, every value finite, positions within the coordinate
    range, headings within the heading range and extents >= 0
    (:mod:`kdiff.validate`). Traced leaves (under jit, vmap or grad) are
    checked for shapes and dtypes only: their values are the caller's
    contract. ValueError naming ``field``, the leaf and the first bad value.
    """
    if not isinstance(scenarios, Scenario):
        raise ValueError(
            f"{field} must be a kdiff.world.Scenario with a leading batch axis "
            f"(make_scenario + stack, or random_scenarios), got "
            f"{type(scenarios).__name__}"
        )
    start = scenarios.start
    if np.ndim(start) != 2 or np.shape(start)[-1] != 3:
        raise ValueError(
            f"{field}.start must have shape (batch, 3), got {tuple(np.shape(start))}"
        )
    b = np.shape(start)[0]
    n = np.shape(scenarios.sides)[1:2]
    want = {"start": (b, 3), "target": (b, 2), "centers": (b, *n, 2), "sides": (b, *n)}
    if scenarios.heights is not None:
        want["heights"] = (b, *n)
    for name, shape in want.items():
        leaf = getattr(scenarios, name)
        if not hasattr(leaf, "dtype") or not jnp.issubdtype(leaf.dtype, jnp.floating):
            what = getattr(leaf, "dtype", type(leaf).__name__)
            raise ValueError(
                f"{field}.{name} must be a floating-point array, got {what}"
            )
        if tuple(np.shape(leaf)) != shape or len(shape) < 2:
            raise ValueError(
                f"{field}.{name} must have shape "
                f"(batch, {', '.join(map(str, shape[1:]))}) "
                f"for the batch of {b} in {field}.start, got {tuple(np.shape(leaf))}"
            )
    if n[0] > validate.MAX_SLOTS:
        raise ValueError(
            f"{field} has {n[0]} obstacle slots, more than {validate.MAX_SLOTS}"
        )
    leaves = [getattr(scenarios, name) for name in want]
    if not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        _check_batch_values(scenarios, field, want)
    return b


def _check_batch_values(scenarios: Scenario, field: str, names) -> None:
    """The concrete checks of :func:`check_batch`: finite values in range."""
    limit, turn = validate.COORD_LIMIT_MM, validate.HEADING_LIMIT_RAD
    ranges = {
        "start": (np.array([-limit, -limit, -turn]), np.array([limit, limit, turn])),
        "target": (-limit, limit),
        "centers": (-limit, limit),
        "sides": (0.0, 2 * limit),
        "heights": (0.0, 2 * limit),
    }
    for name in names:
        a = np.asarray(getattr(scenarios, name), dtype=np.float64)
        low, high = (np.broadcast_to(r, a.shape) for r in ranges[name])
        bad = ~np.isfinite(a) | (a < low) | (a > high)
        if np.any(bad):
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            x = float(a[index])
            lo, hi = float(low[index]), float(high[index])
            rule = f"lie in [{lo:g}, {hi:g}]" if math.isfinite(x) else "be finite"
            raise ValueError(f"{field}.{name}{list(index)} must {rule}, got {x}")


def make_scenario(
    start: Sequence[float],
    target: Sequence[float],
    obstacles: Sequence[Sequence[float]] = (),
    *,
    heading_rad: float | None = None,
    num_slots: int | None = None,
    robot_radius_mm: float = 0.0,
    arena_mm: Sequence[float] | None = None,
) -> Scenario:
    """Build and validate a scenario.

    Every number is checked by :mod:`kdiff.validate`: positions within the
    float32-resolved range ``[-L, L]^2`` (``L`` =
    :data:`kdiff.validate.COORD_LIMIT_MM`, 65.5 m), headings within
    :data:`kdiff.validate.HEADING_LIMIT_RAD`; Python, NumPy or JAX numbers of
    any width are accepted, bools and strings rejected by name.

    Args:
        start: ``(x_mm, y_mm)`` or ``(x_mm, y_mm, heading_rad)``.
        target: ``(x_mm, y_mm)``.
        obstacles: each ``(x_mm, y_mm)`` (a square of
            :data:`DEFAULT_SIDE_MM`), ``(x_mm, y_mm, side_mm)`` (a square) or
            ``(x_mm, y_mm, width_mm, height_mm)`` (a rectangle, extents along
            x and y); the whole obstacle lies within the coordinate range.
        heading_rad: start heading if ``start`` has none; default: facing the
            target.
        num_slots: pad the obstacle arrays to this many slots (default: as many
            as obstacles and walls, at least 1); the walls take four.
        robot_radius_mm: the robot's body radius; the body at the start and at
            the target must be clear of every obstacle and wall by the
            rollout's own collision rule (:func:`in_contact`: touching is
            contact).
        arena_mm: ``(W, H)`` for walls around ``[0, W] x [0, H]``, or
            ``(x_min, y_min, x_max, y_max)``; None: no walls. The walls are
            appended after the obstacles (:func:`arena_walls`); start and
            target must lie inside the box.

    Returns:
        A :class:`Scenario`; ``heights`` is None when every obstacle is a
        square and there is no arena (the scenario of the square form).

    Raises:
        ValueError: naming the field and the value, for a non-number, NaN,
            a value out of range, wrong length, non-positive sides, a start or
            target in contact with an obstacle or a wall or outside the arena,
            or too few slots.
    """
    s, t, heading = _start_pose(start, target, heading_rad)
    radius = validate.number(
        "robot_radius_mm", robot_radius_mm, 0.0, validate.COORD_LIMIT_MM, unit="mm"
    )
    centers, sides, heights = _obstacle_boxes(obstacles)
    num_obstacles = len(centers)
    box = None if arena_mm is None else arena_box(arena_mm)
    centers, sides, heights, squares = _slots(
        centers, sides, heights, box, num_slots, num_obstacles
    )
    sc = Scenario(
        start=jnp.array([s[0], s[1], heading]),
        target=jnp.array(t),
        centers=jnp.asarray(centers),
        sides=jnp.asarray(sides),
        heights=None if squares else jnp.asarray(heights),
    )
    if box is not None:
        _check_inside(box, s[:2], t)
    if len(obstacles) or box is not None:
        _check_clear(sc, s[:2], t, radius, num_obstacles, box)
    return sc


def _start_pose(start, target, heading_rad) -> tuple[tuple, tuple, float]:
    """Validated ``start`` (2 or 3 numbers), ``target`` and start heading, rad
    (given in ``start`` or as ``heading_rad``; default: facing the target)."""
    s = validate.numbers_of("start", start, (2, 3))
    t = validate.numbers_of("target", target, 2)
    for label, p in (("start", s), ("target", t)):
        for i in range(2):
            validate.coordinate(f"{label}[{i}]", p[i])
    if len(s) == 3 and heading_rad is not None:
        raise ValueError("give the start heading either in start or as heading_rad")
    limit = validate.HEADING_LIMIT_RAD
    if len(s) == 3:
        heading = validate.number("start[2] (heading_rad)", s[2], -limit, limit)
    elif heading_rad is not None:
        heading = validate.number("heading_rad", heading_rad, -limit, limit)
    else:
        heading = math.atan2(t[1] - s[1], t[0] - s[0])
    return s, t, heading


def _slots(centers, sides, heights, box, num_slots, num_obstacles):
    """The obstacles and the arena's walls (if ``box``), padded to the slots.

    Returns ``(centers (n, 2), sides (n,), heights (n,), squares)`` as NumPy
    arrays; ``squares`` says whether every box is a square and there are no
    walls. ``n`` is ``num_slots`` (validated, at least the obstacles and
    walls) or, when None, as many as those (at least 1).
    """
    if box is not None:
        for wx, wy, ww, wh in arena_walls(box):
            centers.append((wx, wy))
            sides.append(ww)
            heights.append(wh)
    if len(centers) > validate.MAX_SLOTS:
        walls = "" if box is None else " and 4 walls"
        raise ValueError(
            f"obstacles: {num_obstacles} obstacles{walls} need more than the "
            f"{validate.MAX_SLOTS} obstacle slots supported"
        )
    if num_slots is None:
        n = max(len(centers), 1)
    else:
        n = validate.integer("num_slots", num_slots, 1, validate.MAX_SLOTS)
    if n < len(centers):
        walls = "" if box is None else " and 4 walls"
        raise ValueError(
            f"num_slots={num_slots} is fewer than {num_obstacles} obstacles{walls}"
        )
    squares = box is None and sides == heights
    pad = n - len(centers)
    centers = np.array(centers + [(0.0, 0.0)] * pad, dtype=float).reshape(n, 2)
    sides = np.array(sides + [0.0] * pad, dtype=float)
    heights = np.array(heights + [0.0] * pad, dtype=float)
    return centers, sides, heights, squares


def _obstacle_boxes(obstacles) -> tuple[list, list, list]:
    """Validated obstacle centres ``(x_mm, y_mm)``, x and y extents, mm
    (unpadded; a square's two extents are its side)."""
    if (
        obstacles is None
        or isinstance(obstacles, str | bytes)
        or not (isinstance(obstacles, Sequence | np.ndarray | jax.Array))
    ):
        raise ValueError(
            f"obstacles must be a sequence of (x_mm, y_mm[, side_mm]) or "
            f"(x_mm, y_mm, width_mm, height_mm), got {obstacles!r}"
        )
    centers, sides, heights = [], [], []
    for i, ob in enumerate(obstacles):
        o = validate.numbers_of(f"obstacle[{i}]", ob, (2, 3, 4))
        extent = o[2:] if len(o) > 2 else (DEFAULT_SIDE_MM,)
        names = ("side",) if len(extent) == 1 else ("width", "height")
        for name, size in zip(names, extent, strict=True):
            if size <= 0:
                raise ValueError(f"obstacle[{i}] {name} must be > 0 mm, got {size}")
            validate.number(
                f"obstacle[{i}] {name}",
                size,
                validate.COORD_RESOLUTION_MM,
                2 * validate.COORD_LIMIT_MM,
                unit="mm",
            )
        size_xy = (extent[0], extent[-1])
        size_text = (
            f"side {extent[0]} mm"
            if len(extent) == 1
            else f"{extent[0]:g} x {extent[1]:g} mm"
        )
        for k in range(2):
            reach = abs(o[k]) + 0.5 * size_xy[k]
            if reach > validate.COORD_LIMIT_MM:
                raise ValueError(
                    f"obstacle[{i}] at {o[:2]} ({size_text}) reaches {reach:g} "
                    f"mm from the origin, beyond the supported "
                    f"{validate.COORD_LIMIT_MM:g} mm"
                )
        centers.append(o[:2])
        sides.append(size_xy[0])
        heights.append(size_xy[1])
    return centers, sides, heights


def _check_inside(box, start, target) -> None:
    """Raise ValueError if the start or the target is not inside the arena."""
    for label, p in (("start", start), ("target", target)):
        if not (box[0] < p[0] < box[2] and box[1] < p[1] < box[3]):
            raise ValueError(
                f"{label} {p} is outside the arena [{box[0]:g}, {box[2]:g}] x "
                f"[{box[1]:g}, {box[3]:g}] mm"
            )


def _check_clear(sc: Scenario, start, target, radius, num_obstacles, box) -> None:
    """Raise ValueError if the body at the start or the target is in contact
    with an obstacle (slots below ``num_obstacles``) or a wall (the others)."""
    centers, sides = np.asarray(sc.centers), np.asarray(sc.sides)
    heights = np.asarray(heights_of(sc))
    for label, point in (("start", sc.start[:2]), ("target", sc.target)):
        gaps = np.asarray(
            _contact_gaps(point, sc.centers, sc.sides, heights_of(sc), radius)
        )
        hit = np.flatnonzero(in_contact(gaps))
        if hit.size:
            i = int(hit[0])
            p = start if label == "start" else target
            if i >= num_obstacles:
                raise ValueError(
                    f"{label} {p} touches the wall of the arena "
                    f"[{box[0]:g}, {box[2]:g}] x [{box[1]:g}, {box[3]:g}] mm "
                    f"(robot radius {radius} mm; touching counts as inside)"
                )
            size = (
                f"side {sides[i]} mm"
                if sides[i] == heights[i]
                else f"{sides[i]:g} x {heights[i]:g} mm"
            )
            raise ValueError(
                f"{label} {p} is inside obstacle[{i}] at "
                f"{tuple(centers[i].tolist())} ({size}, robot "
                f"radius {radius} mm; touching counts as inside)"
            )


def stack(scenarios: Sequence[Scenario]) -> Scenario:
    """Stack scenarios into a batch, padding obstacle slots to the largest.

    If any has rectangles (``heights``), every one gets ``heights`` (its sides
    for squares), so that the batch is one pytree.
    """
    if not scenarios:
        raise ValueError("stack needs at least one scenario")
    n = max(sc.sides.shape[-1] for sc in scenarios)
    squares = all(sc.heights is None for sc in scenarios)

    def pad(sc: Scenario) -> Scenario:
        k = n - sc.sides.shape[-1]

        def grow(a):
            return jnp.concatenate([a, jnp.zeros((k,), a.dtype)])

        return Scenario(
            sc.start,
            sc.target,
            jnp.concatenate([sc.centers, jnp.zeros((k, 2), sc.centers.dtype)]),
            grow(sc.sides),
            None if squares else grow(heights_of(sc)),
        )

    return jax.tree_util.tree_map(
        lambda *xs: jnp.stack(xs), *[pad(s) for s in scenarios]
    )
