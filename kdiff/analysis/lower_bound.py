"""Shortest collision-free path among axis-aligned boxes: a path-length oracle.

Computes the length of the shortest path in the plane from a start point to a
target point that keeps a disc of radius ``clearance_mm`` (the robot body)
out of the interior of every obstacle, a square or (given ``heights_mm``) an
axis-aligned rectangle. Equivalently, the robot centre must stay outside each
box grown by the clearance (the Minkowski sum of the box and a disc: a
rounded rectangle). Contact is allowed: the path may touch a (grown) boundary
or run along it. An arena's walls are four rectangles that overlap at the
corners (:func:`kdiff.world.scenario.arena_walls`): passed with the obstacles (as a
:class:`kdiff.world.scenario.Scenario` holds them) they close the box, so the path
stays inside the arena, at least ``clearance_mm`` from every wall. (For the
point robot an obstacle that merely touches a wall leaves a zero-width seam
along it, as two touching squares do: see Robustness.)

Why it is a lower bound for the simulator. Any collision-free continuous
motion of the simulated robot's centre from start to target is a path in the
free space, so the distance it travels is at least this length, whatever the
controller does. The kdiff integrators move the centre along straight chords
(``integrator="paper"``) or circular arcs (``"arc"``) between samples, and an
arc is no shorter than its chord, so the travelled distance
(``Metrics.path_length_mm``, a sum of chords) of a trajectory whose chords are
collision-free is bounded below by this length, with ``clearance_mm`` set to
the robot's ``radius_mm``. Two caveats: :mod:`kdiff.sim` checks collisions at
the sampled poses only, so a chord may cut a corner within one step; and a
run stops once within ``goal_tolerance_mm`` of the target, so compare its
length with ``length_mm - goal_tolerance_mm``. Padding slots (side <= 0) are
ignored, as in the simulator's fixed-size scene arrays.

The method (the visibility graph and the inscribed and circumscribed polygons),
its robustness and its cost are in :mod:`kdiff.analysis.visibility`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from kdiff.analysis.visibility import REL_TOL, grown_polygons, solve


class ShortestPath(NamedTuple):
    """Result of :func:`shortest_path`.

    Attributes:
        length_mm: the reported path length: exact for the point robot, equal
            to ``lower_mm`` for ``clearance_mm > 0``; ``inf`` if the target
            cannot be reached.
        waypoints_mm: shape ``(K, 2)``, the path from start to target
            (``K >= 2``); shape ``(0, 2)`` if the target cannot be reached.
        lower_mm: a lower bound on the exact length (inscribed polygons).
        upper_mm: an upper bound on the exact length (circumscribed polygons);
            ``inf`` if a passage is open for the exact rounded squares but
            closed by the slightly larger circumscribed polygons.
    """

    length_mm: float
    waypoints_mm: np.ndarray
    lower_mm: float
    upper_mm: float


def _as_point(value, name: str) -> np.ndarray:
    try:
        point = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be numeric, got {value!r}") from error
    if point.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got shape {point.shape}")
    if not np.all(np.isfinite(point)):
        raise ValueError(f"{name} must be finite, got {point.tolist()}")
    return point


def _validate(
    start_xy, target_xy, centers_mm, sides_mm, clearance_mm, arc_segments, heights_mm
):
    start = _as_point(start_xy, "start_xy")
    target = _as_point(target_xy, "target_xy")
    try:
        centers = np.asarray(centers_mm, dtype=np.float64)
        sides = np.asarray(sides_mm, dtype=np.float64)
        heights = sides if heights_mm is None else np.asarray(heights_mm, np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"centers_mm, sides_mm and heights_mm must be numeric: {error}"
        ) from error
    if centers.ndim != 2 or centers.shape[1] != 2:
        raise ValueError(
            f"centers_mm must have shape (N, 2), got shape {centers.shape}"
        )
    if sides.shape != (centers.shape[0],):
        raise ValueError(
            f"sides_mm must have shape ({centers.shape[0]},) to match centers_mm, "
            f"got shape {sides.shape}"
        )
    if heights.shape != sides.shape:
        raise ValueError(
            f"heights_mm must have shape {sides.shape} to match sides_mm, got "
            f"shape {heights.shape}"
        )
    for name, array in (
        ("centers_mm", centers),
        ("sides_mm", sides),
        ("heights_mm", heights),
    ):
        finite = np.isfinite(array) if array.ndim == 1 else np.isfinite(array).all(1)
        bad = np.flatnonzero(~finite)
        if bad.size:
            raise ValueError(
                f"{name} must be finite, got {array[bad[0]].tolist()} "
                f"at obstacle {bad[0]}"
            )
    try:
        clearance = float(clearance_mm)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"clearance_mm must be a number, got {clearance_mm!r}"
        ) from error
    if not math.isfinite(clearance) or clearance < 0.0:
        raise ValueError(f"clearance_mm must be finite and >= 0, got {clearance_mm}")
    if (
        isinstance(arc_segments, bool)
        or not isinstance(arc_segments, int | np.integer)
        or arc_segments < 4
    ):
        raise ValueError(f"arc_segments must be an integer >= 4, got {arc_segments!r}")
    keep = sides > 0.0
    if np.any(keep & ~(heights > 0.0)):
        i = int(np.flatnonzero(keep & ~(heights > 0.0))[0])
        raise ValueError(
            f"heights_mm must be > 0 where sides_mm is, got {heights[i]} at "
            f"obstacle {i}"
        )
    half = 0.5 * np.stack([sides[keep], heights[keep]], axis=1)  # shape=(N, 2)
    return start, target, centers[keep], half, clearance, int(arc_segments)


def _describe_box(half) -> str:
    if half[0] == half[1]:
        return f"side {2.0 * half[0]}"
    return f"{2.0 * half[0]} x {2.0 * half[1]}"


def _check_outside(point, name, centers, half, clearance, tol) -> None:
    """Raise if ``point`` is strictly inside a grown obstacle."""
    if not len(half):
        return
    excess = np.abs(point - centers) - half  # shape=(N, 2)
    outside = np.hypot(*np.maximum(excess, 0.0).T)
    signed_distance = np.where(outside > 0.0, outside, excess.max(axis=1))
    inside = np.flatnonzero(signed_distance < clearance - tol)
    if inside.size:
        i = inside[0]
        raise ValueError(
            f"{name} {point.tolist()} lies strictly inside obstacle {i} "
            f"(centre {centers[i].tolist()}, {_describe_box(half[i])}) grown by "
            f"clearance_mm={clearance}"
        )


def shortest_path(
    start_xy,
    target_xy,
    centers_mm,
    sides_mm,
    clearance_mm: float = 0.0,
    arc_segments: int = 64,
    *,
    heights_mm=None,
) -> ShortestPath:
    """Shortest collision-free path for a disc robot among box obstacles.

    Args:
        start_xy: shape ``(2,)``, start of the robot centre in mm.
        target_xy: shape ``(2,)``, target of the robot centre in mm. It may lie
            on a (grown) obstacle boundary, but not strictly inside.
        centers_mm: shape ``(N, 2)``, obstacle centres; ``N`` may be 0.
        sides_mm: shape ``(N,)``, side lengths (x extents); a side ``<= 0``
            marks a padding slot and is ignored.
        clearance_mm: robot body radius ``r >= 0``; the centre must stay at
            distance ``>= r`` from every obstacle. 0 is a point robot.
        arc_segments: polygon segments per full circle that approximate the
            corner arcs when ``r > 0`` (rounded up to a multiple of 4).
        heights_mm: shape ``(N,)``, the y extents of rectangles (a
            :class:`kdiff.world.scenario.Scenario`'s ``heights``, walls included);
            None: squares.

    Returns:
        A :class:`ShortestPath`. ``length_mm == lower_mm <= exact <= upper_mm``,
        with equality throughout for the point robot.

    Raises:
        ValueError: on wrong shapes, non-finite values, a negative clearance,
            ``arc_segments < 4``, or a start or target strictly inside a grown
            obstacle. The message names the offending argument.
    """
    start, target, centers, half, clearance, arc_segments = _validate(
        start_xy,
        target_xy,
        centers_mm,
        sides_mm,
        clearance_mm,
        arc_segments,
        heights_mm,
    )
    extent = [np.abs(start).max(), np.abs(target).max()]
    if len(half):
        extent.append(np.max(np.abs(centers) + half) + clearance)
    tol = REL_TOL * max(1.0, *extent)
    _check_outside(start, "start_xy", centers, half, clearance, tol)
    _check_outside(target, "target_xy", centers, half, clearance, tol)

    per_quarter = -(-arc_segments // 4)
    lower_polygons = grown_polygons(
        centers, half, clearance, per_quarter, "inscribed", extra_points=()
    )
    lower, waypoints = solve(start, target, lower_polygons, tol)
    if clearance == 0.0:
        upper = lower
    else:
        upper_polygons = grown_polygons(
            centers,
            half,
            clearance,
            per_quarter,
            "circumscribed",
            extra_points=(start, target),
        )
        upper, _ = solve(start, target, upper_polygons, tol)
    return ShortestPath(float(lower), waypoints, float(lower), float(upper))


def shortest_path_length(
    start_xy,
    target_xy,
    centers_mm,
    sides_mm,
    clearance_mm: float = 0.0,
    arc_segments: int = 64,
    *,
    heights_mm=None,
) -> float:
    """``shortest_path(...).length_mm``: exact (point robot) or a lower bound."""
    return shortest_path(
        start_xy,
        target_xy,
        centers_mm,
        sides_mm,
        clearance_mm,
        arc_segments,
        heights_mm=heights_mm,
    ).length_mm


def lower_bound_to_goal(
    start_xy,
    target_xy,
    centers_mm,
    sides_mm,
    clearance_mm: float,
    goal_tolerance_mm: float,
    arc_segments: int = 64,
    *,
    heights_mm=None,
) -> float:
    """Lower bound on the distance a run travels before it counts as arrived.

    A rollout stops on entering the goal-tolerance disc, so its last segment
    can be up to ``goal_tolerance_mm`` shorter than the shortest path to the
    target itself: this is :func:`shortest_path_length` minus the tolerance.
    """
    length = shortest_path_length(
        start_xy,
        target_xy,
        centers_mm,
        sides_mm,
        clearance_mm,
        arc_segments,
        heights_mm=heights_mm,
    )
    return length - goal_tolerance_mm
