"""The visibility graph behind :mod:`kdiff.analysis.lower_bound`: polygons, edges,
Dijkstra.

Method. The shortest path among polygonal obstacles is a polyline that bends
only at convex obstacle vertices and is locally tangent to the obstacle at
each bend, so Dijkstra on the visibility graph (start, target and all usable
vertices; an edge wherever the segment misses every obstacle interior) finds
it exactly. For the point robot (clearance 0) the obstacles are the squares
themselves and the answer is exact. For clearance ``r > 0`` each quarter-circle
corner arc of a rounded square is replaced by a polygon, twice:

* *inscribed* (vertices on the arc): the polygon is contained in the rounded
  square, so the free space only grows and the shortest path can only get
  shorter: ``lower_mm <= exact``;
* *circumscribed* (edges tangent to the arc): the polygon contains the rounded
  square, so the free space only shrinks and ``exact <= upper_mm``.

``length_mm`` is the lower value, so it stays a valid lower bound. With
``n = arc_segments`` per full circle a polygon edge deviates from the arc by
at most ``r (1 - cos(pi / n))`` (inscribed) or ``r (1 / cos(pi / n) - 1)``
(circumscribed), about ``1.2e-3 r`` for ``n = 64``, and the two lengths
agree to about ``1e-4`` relative or better (a polygon path around an arc of
angle ``phi`` differs from the arc by ``O(r phi / n^2)``). The waypoints
returned are those of the lower (inscribed) path; for ``r > 0`` they lie on the
corner arcs or at the ends of the flat edges.

Robustness. Every interior test uses the obstacles shrunk by ``tol = 1e-9 L``
(``L`` is the scene's coordinate scale), so grazing contacts, runs along an
edge and vertices shared by touching squares are accepted instead of being
lost to rounding; shrinking obstacles can only shorten paths, which keeps the
lower bound a lower bound. A vertex strictly inside another obstacle is never
usable (any segment to it enters that obstacle), so overlapping obstacles
work: only convex vertices of the union are ever bent around. Two squares
that merely touch leave a zero-width seam that the point robot may slide
along, as the contact rule implies.

Plain NumPy, not differentiable; it is an oracle for tests and reported
results, not part of the simulated model. Its cost: :func:`solve`.
"""

from __future__ import annotations

import heapq
import math
from typing import NamedTuple

import numpy as np

REL_TOL = 1e-9
"""Relative tolerance of every interior test (times the scene's scale)."""
# Rows of the node-pair matrix processed at once; bounds temporary memory.
_ROW_CHUNK = 256
# Edge-obstacle-half-plane triples per collision-test chunk.
_COLLISION_CHUNK = 1 << 21


class _Graph(NamedTuple):
    """Obstacle polygons flattened into graph vertices and half-planes."""

    vertices: np.ndarray  # shape=(V, 2), usable polygon vertices.
    prev_dir: np.ndarray  # shape=(V, 2), unit vector to the previous vertex.
    next_dir: np.ndarray  # shape=(V, 2), unit vector to the next vertex.
    normals: np.ndarray  # shape=(N, M, 2), outward unit normals, zero-padded.
    offsets: np.ndarray  # shape=(N, M), interior is normals @ x < offsets.
    box_lo: np.ndarray  # shape=(N, 2), bounding box of each obstacle.
    box_hi: np.ndarray  # shape=(N, 2).


def _unit(angle_rad) -> np.ndarray:
    return np.stack([np.cos(angle_rad), np.sin(angle_rad)], axis=-1)


# Square corners in counter-clockwise order, as sign pairs, with the angle at
# which each corner's quarter arc starts (it spans a further pi / 2).
_CORNER_SIGNS = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
_ARC_START_RAD = np.array([-0.5, 0.0, 0.5, 1.0]) * np.pi


def grown_polygons(centers, half, clearance, per_quarter, mode, extra_points):
    """Counter-clockwise vertex arrays of the (approximated) grown obstacles.

    ``mode`` is ``"inscribed"`` or ``"circumscribed"``. For the circumscribed
    polygon an extra tangent is added at the direction of every point of
    ``extra_points`` (start and target) that lies between a corner arc and
    its tangent polygon, so that those points stay outside it.
    """
    polygons = []
    step_rad = 0.5 * np.pi / per_quarter
    for center, half_xy in zip(centers, half, strict=True):
        corners = center + half_xy * _CORNER_SIGNS
        if clearance == 0.0:
            polygons.append(corners)
            continue
        chains = []
        for corner, start_rad in zip(corners, _ARC_START_RAD, strict=True):
            angles = start_rad + step_rad * np.arange(per_quarter + 1)
            if mode == "inscribed":
                chains.append(corner + clearance * _unit(angles))
                continue
            vertex_radius = clearance / math.cos(0.5 * step_rad)
            for point in extra_points:
                offset = point - corner
                angle = math.atan2(offset[1], offset[0])
                angle = start_rad + (angle - start_rad) % (2.0 * np.pi)
                if angle < start_rad + 0.5 * np.pi and np.hypot(*offset) < (
                    vertex_radius
                ):
                    angles = np.sort(np.append(angles, angle))
            half_rad = 0.5 * np.diff(angles)
            radius = clearance / np.cos(half_rad)
            chains.append(corner + radius[:, None] * _unit(angles[:-1] + half_rad))
        polygons.append(np.concatenate(chains))
    return polygons


def _build_graph(polygons, tol) -> _Graph:
    """Vertices, their polygon neighbours, and the padded half-plane arrays."""
    # Drop (near-)duplicate vertices, so that neighbours are distinct; an
    # obstacle smaller than ``tol`` has no interior and is dropped entirely.
    cleaned = []
    for polygon in polygons:
        edges = np.roll(polygon, -1, axis=0) - polygon
        polygon = polygon[np.hypot(*edges.T) > tol]
        if len(polygon) >= 3:
            cleaned.append(polygon)
    width = max((len(p) for p in cleaned), default=1)
    normals = np.zeros((len(cleaned), width, 2))
    offsets = np.ones((len(cleaned), width))  # Padding: 0 < 1, never violated.
    vertices, prev_dir, next_dir = [], [], []
    for i, polygon in enumerate(cleaned):
        to_next = np.roll(polygon, -1, axis=0) - polygon
        to_prev = np.roll(polygon, 1, axis=0) - polygon
        next_dir.append(to_next / np.hypot(*to_next.T)[:, None])
        prev_dir.append(to_prev / np.hypot(*to_prev.T)[:, None])
        outward = np.stack([next_dir[-1][:, 1], -next_dir[-1][:, 0]], axis=1)
        normals[i, : len(polygon)] = outward
        offsets[i, : len(polygon)] = np.sum(outward * polygon, axis=1)
        vertices.append(polygon)
    if not vertices:
        empty = np.zeros((0, 2))
        return _Graph(empty, empty, empty, normals, offsets, empty, empty)
    box_lo = np.array([v.min(axis=0) for v in vertices])
    box_hi = np.array([v.max(axis=0) for v in vertices])
    vertices = np.concatenate(vertices)
    graph = _Graph(
        vertices,
        np.concatenate(prev_dir),
        np.concatenate(next_dir),
        normals,
        offsets,
        box_lo,
        box_hi,
    )
    usable = ~_blocked(vertices, vertices, graph, tol)
    return graph._replace(
        vertices=vertices[usable],
        prev_dir=graph.prev_dir[usable],
        next_dir=graph.next_dir[usable],
    )


def _blocked(p, q, graph: _Graph, tol) -> np.ndarray:
    """Whether each segment ``p[e] -> q[e]`` enters a shrunk obstacle interior.

    Cyrus-Beck clipping against each convex obstacle with strict inequalities:
    the segment ``p + t d``, ``t in [0, 1]``, meets the open polygon iff some
    ``t`` satisfies ``n_m . d t < b_m - n_m . p`` for every half-plane ``m``.
    A segment of length zero (``p == q``) is blocked iff the point is strictly
    inside. The obstacles' flat edges are axis-aligned, so only pairs whose
    bounding boxes overlap (both shrunk by ``tol``) need clipping.
    """
    blocked = np.zeros(len(p), dtype=bool)
    if not len(graph.normals) or not len(p):
        return blocked
    seg_lo, seg_hi = np.minimum(p, q), np.maximum(p, q)
    overlap = np.all(
        (seg_hi[:, None] > graph.box_lo[None] + tol)
        & (seg_lo[:, None] < graph.box_hi[None] - tol),
        axis=2,
    )
    edge_index, obstacle_index = np.nonzero(overlap)
    rows = max(1, _COLLISION_CHUNK // graph.normals.shape[1])
    for lo in range(0, len(edge_index), rows):
        e, n = edge_index[lo : lo + rows], obstacle_index[lo : lo + rows]
        normals = graph.normals[n]  # shape=(K, M, 2)
        start, direction = p[e, None], q[e, None] - p[e, None]  # shape=(K, 1, 2)
        rate = np.sum(normals * direction, axis=2)
        slack = graph.offsets[n] - np.sum(normals * start, axis=2) - tol
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = slack / rate
        t_low = np.max(np.where(rate < 0.0, ratio, 0.0), axis=1)
        t_high = np.min(np.where(rate > 0.0, ratio, 1.0), axis=1)
        parallel_outside = np.any((rate == 0.0) & (slack <= 0.0), axis=1)
        hits = (t_low < t_high) & ~parallel_outside
        blocked[e[hits]] = True
    return blocked


def _candidate_edges(nodes, prev_dir, next_dir):
    """Node pairs ``i < j`` whose line is locally tangent at both polygon ends.

    A shortest path only bends at a vertex around which the obstacle lies on
    one side of both path segments, so a segment whose line has the vertex's
    two polygon neighbours strictly on opposite sides is never used. Nodes 0
    and 1 (start and target) have no neighbours and are always kept.
    """
    count = len(nodes)
    has_dirs = np.zeros(count, dtype=bool)
    has_dirs[2:] = True
    prev_dir = np.concatenate([np.zeros((2, 2)), prev_dir])
    next_dir = np.concatenate([np.zeros((2, 2)), next_dir])
    pairs = []
    for lo in range(0, count, _ROW_CHUNK):
        rows = np.arange(lo, min(lo + _ROW_CHUNK, count))
        offset = nodes[None, :] - nodes[rows, None]  # shape=(R, V, 2)
        length = np.hypot(offset[..., 0], offset[..., 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            direction = offset / length[..., None]
        near = _splits_neighbours(direction, prev_dir[rows, None], next_dir[rows, None])
        near &= has_dirs[rows, None]
        far = _splits_neighbours(direction, prev_dir[None, :], next_dir[None, :])
        far &= has_dirs[None, :]
        keep = ~near & ~far & (np.arange(count)[None, :] > rows[:, None])
        i, j = np.nonzero(keep)
        pairs.append(np.stack([rows[i], j], axis=1))
    return np.concatenate(pairs)


def _splits_neighbours(direction, prev_dir, next_dir):
    """Whether a vertex's two neighbours lie strictly on both sides of a line."""
    a = _cross(direction, prev_dir)
    b = _cross(direction, next_dir)
    return ((a > REL_TOL) & (b < -REL_TOL)) | ((a < -REL_TOL) & (b > REL_TOL))


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dijkstra(count, edges, weights):
    """Shortest path from node 0 to node 1; returns (length, node list)."""
    adjacency = [[] for _ in range(count)]
    for (i, j), w in zip(edges.tolist(), weights.tolist(), strict=True):
        adjacency[i].append((j, w))
        adjacency[j].append((i, w))
    distance = [math.inf] * count
    parent = [-1] * count
    distance[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, node = heapq.heappop(heap)
        if d > distance[node]:
            continue
        if node == 1:
            break
        for other, w in adjacency[node]:
            if d + w < distance[other]:
                distance[other] = d + w
                parent[other] = node
                heapq.heappush(heap, (d + w, other))
    if math.isinf(distance[1]):
        return math.inf, []
    path = [1]
    while path[-1] != 0:
        path.append(parent[path[-1]])
    return distance[1], path[::-1]


def solve(start, target, polygons, tol):
    """Shortest path from ``start`` to ``target`` around convex polygons.

    Complexity. With ``N`` obstacles, ``n = arc_segments`` per full circle and
    ``V = 4 N (n / 4 + 1)`` graph vertices (``4 N`` for the point robot), the
    tangency pruning costs ``O(V^2)``, which leaves ``E = O(N^2 + V)``
    candidate edges; testing them against every obstacle's ``O(n)`` half-planes
    costs ``O(E N n)`` (only pairs with overlapping bounding boxes are clipped)
    and Dijkstra ``O(E log V)``.

    Args:
        start: shape ``(2,)``, mm.
        target: shape ``(2,)``, mm.
        polygons: counter-clockwise vertex arrays (:func:`grown_polygons`).
        tol: the absolute tolerance, ``REL_TOL`` times the scene's scale.

    Returns:
        ``(length_mm, waypoints_mm)``; ``(inf, (0, 2) array)`` if the target
        cannot be reached.
    """
    graph = _build_graph(polygons, tol)
    nodes = np.concatenate([start[None], target[None], graph.vertices])
    edges = _candidate_edges(nodes, graph.prev_dir, graph.next_dir)
    free = ~_blocked(nodes[edges[:, 0]], nodes[edges[:, 1]], graph, tol)
    edges = edges[free]
    weights = np.hypot(*(nodes[edges[:, 1]] - nodes[edges[:, 0]]).T)
    length, path = _dijkstra(len(nodes), edges, weights)
    if not path:
        return math.inf, np.zeros((0, 2))
    waypoints = nodes[path]
    # Vertices that coincide with the previous point or the target (touching
    # squares, a target on a corner) add nothing to the path.
    step = np.hypot(*np.diff(waypoints, axis=0).T)
    to_target = np.hypot(*(waypoints - target).T)
    keep = np.concatenate([[True], (step[:-1] > tol) & (to_target[1:-1] > tol), [True]])
    return length, waypoints[keep]
