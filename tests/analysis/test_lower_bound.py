"""Tests for the shortest-path oracle: closed forms, brute force, properties."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from kdiff.analysis.lower_bound import ShortestPath, shortest_path, shortest_path_length

NO_CENTERS = np.zeros((0, 2))
NO_SIDES = np.zeros(0)


def _polyline_length(points):
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


def _around_circle_mm(corner_to_start, clearance):
    """Tangent from a point to a corner circle plus the arc up to horizontal.

    The circle of radius ``clearance`` sits at offset ``corner_to_start =
    (dx, dy)`` (both > 0) up and to the right of the point; the path leaves
    the point on the upper tangent and follows the arc until its heading is
    horizontal, i.e. the arc angle equals the tangent's heading.
    """
    dx, dy = corner_to_start
    distance = math.hypot(dx, dy)
    heading_rad = math.atan2(dy, dx) + math.asin(clearance / distance)
    return math.sqrt(distance**2 - clearance**2) + clearance * heading_rad


def _segment_enters_open_square(p, q, center, side, shrink=1e-7):
    """Separating-axis test of a segment against an open (shrunk) square."""
    half = 0.5 * side - shrink
    lo, hi = np.asarray(center) - half, np.asarray(center) + half
    for axis in range(2):
        if max(p[axis], q[axis]) <= lo[axis] or min(p[axis], q[axis]) >= hi[axis]:
            return False
    normal = np.array([p[1] - q[1], q[0] - p[0]])
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    side_of = (corners - p) @ normal
    return not (np.all(side_of <= 0.0) or np.all(side_of >= 0.0)) or not normal.any()


def _brute_force_point_robot_mm(start, target, centers, sides):
    """All-pairs (Floyd-Warshall) shortest path over every square corner.

    No tangency pruning and an independent segment test, so any vertex
    sequence of any length is considered.
    """
    squares = [(c, s) for c, s in zip(centers, sides, strict=True) if s > 0]
    corners = [
        np.asarray(c) + 0.5 * s * np.array(sign)
        for c, s in squares
        for sign in itertools.product((-1.0, 1.0), repeat=2)
    ]
    nodes = [np.asarray(start, float), np.asarray(target, float), *corners]
    count = len(nodes)
    distance = np.full((count, count), np.inf)
    for i, j in itertools.product(range(count), repeat=2):
        p, q = nodes[i], nodes[j]
        if not any(_segment_enters_open_square(p, q, c, s) for c, s in squares):
            distance[i, j] = np.hypot(*(q - p))
    for k in range(count):
        distance = np.minimum(distance, distance[:, k, None] + distance[None, k, :])
    return distance[0, 1]


def _segment_square_distance_mm(p, q, center, side):
    """Euclidean distance between a segment and a closed square."""
    if _segment_enters_open_square(p, q, center, side, shrink=0.0):
        return 0.0
    half = 0.5 * side

    def point_to_square(x):
        return float(np.hypot(*np.maximum(np.abs(x - center) - half, 0.0)))

    def point_to_segment(x):
        d = q - p
        t = 0.0 if not d.any() else np.clip((x - p) @ d / (d @ d), 0.0, 1.0)
        return float(np.hypot(*(p + t * d - x)))

    corners = [center + half * np.array(s) for s in itertools.product((-1, 1), (-1, 1))]
    return min(
        point_to_square(p),
        point_to_square(q),
        *(point_to_segment(c) for c in corners),
    )


def _signed_distance_to_square_mm(point, center, side):
    excess = np.abs(np.asarray(point, float) - center) - 0.5 * side
    outside = np.hypot(*np.maximum(excess, 0.0))
    return outside if outside > 0 else float(excess.max())


coordinates = st.integers(min_value=-50, max_value=350).map(float)
squares = st.lists(
    st.tuples(
        st.integers(0, 300).map(float),
        st.integers(0, 300).map(float),
        st.integers(-20, 120).map(float),
    ),
    min_size=0,
    max_size=4,
)


def _scene(obstacles):
    centers = np.array([o[:2] for o in obstacles]).reshape(-1, 2)
    sides = np.array([o[2] for o in obstacles])
    return centers, sides


def _is_free(point, centers, sides, clearance):
    return all(
        _signed_distance_to_square_mm(point, c, s) >= clearance
        for c, s in zip(centers, sides, strict=True)
        if s > 0
    )


def test_path_without_obstacles_is_the_straight_line():
    result = shortest_path((10.0, -5.0), (130.0, 45.0), NO_CENTERS, NO_SIDES)
    assert isinstance(result, ShortestPath)
    assert result.length_mm == pytest.approx(130.0, abs=1e-12)
    np.testing.assert_allclose(result.waypoints_mm, [[10.0, -5.0], [130.0, 45.0]])
    assert result.lower_mm == result.upper_mm == result.length_mm


@pytest.mark.parametrize("clearance_mm", [0.0, 10.0])
def test_obstacle_off_the_line_leaves_the_straight_line(clearance_mm):
    result = shortest_path(
        (0.0, 0.0), (200.0, 0.0), [[100.0, 60.0]], [50.0], clearance_mm
    )
    assert result.length_mm == pytest.approx(200.0, abs=1e-9)
    assert result.upper_mm == pytest.approx(200.0, abs=1e-9)
    assert len(result.waypoints_mm) == 2


def test_point_robot_goes_around_a_square_via_two_corners():
    result = shortest_path((0.0, 0.0), (200.0, 0.0), [[100.0, 0.0]], [50.0])
    expected_mm = 2.0 * math.sqrt(75.0**2 + 25.0**2) + 50.0
    assert result.length_mm == pytest.approx(expected_mm, abs=1e-9)
    assert result.lower_mm == result.upper_mm == result.length_mm
    inner = result.waypoints_mm[1:-1]
    np.testing.assert_allclose(np.abs(inner), [[75.0, 25.0], [125.0, 25.0]])
    assert np.all(np.sign(inner[:, 1]) == np.sign(inner[0, 1]))


def test_line_cutting_a_square_by_a_hundredth_of_a_millimetre_is_blocked():
    # The line y = 24.99 enters [75, 125] x [-25, 25] just below its top edge.
    result = shortest_path((0.0, 24.99), (200.0, 24.99), [[100.0, 0.0]], [50.0])
    expected_mm = 2.0 * math.sqrt(75.0**2 + 0.01**2) + 50.0
    assert expected_mm - 200.0 > 1e-6
    assert result.length_mm == pytest.approx(expected_mm, abs=1e-10)


def test_point_robot_paper_scene_bends_at_the_corner_nearest_the_line():
    # Start (0, 0), target (300, 400), square [75, 125]^2. The line y = 4x/3
    # crosses the square (it holds (90, 120)). Bending at the top-left corner
    # (75, 125): sqrt(75^2 + 125^2) + sqrt(225^2 + 275^2) = 501.09 mm; at the
    # bottom-right corner (125, 75): sqrt(125^2 + 75^2) + sqrt(175^2 + 325^2)
    # = 514.89 mm. Both legs of either path only touch the square at a corner.
    result = shortest_path((0.0, 0.0), (300.0, 400.0), [[100.0, 100.0]], [50.0])
    top_left_mm = math.sqrt(75.0**2 + 125.0**2) + math.sqrt(225.0**2 + 275.0**2)
    bottom_right_mm = math.sqrt(125.0**2 + 75.0**2) + math.sqrt(175.0**2 + 325.0**2)
    assert top_left_mm < bottom_right_mm
    assert result.length_mm == pytest.approx(top_left_mm, abs=1e-9)
    np.testing.assert_allclose(
        result.waypoints_mm, [[0.0, 0.0], [75.0, 125.0], [300.0, 400.0]]
    )


def test_rounded_square_closed_form_lies_inside_the_bracket():
    # Corner circles of radius 10 at (75, +-25) and (125, +-25): tangent from
    # the start, arc to the top (75, 35), the 50 mm flat top, and the mirror
    # image down to the target.
    clearance_mm = 10.0
    exact_mm = 2.0 * _around_circle_mm((75.0, 25.0), clearance_mm) + 50.0
    result = shortest_path(
        (0.0, 0.0), (200.0, 0.0), [[100.0, 0.0]], [50.0], clearance_mm
    )
    assert result.lower_mm <= exact_mm <= result.upper_mm
    assert result.length_mm == result.lower_mm
    assert result.upper_mm - result.lower_mm < 1e-3 * exact_mm
    # The path is longer than the point robot's around the same square.
    assert exact_mm > 2.0 * math.sqrt(75.0**2 + 25.0**2) + 50.0


def test_rounded_squares_in_series_closed_form_lies_inside_the_bracket():
    # Both squares are passed on the same side along the line y = 35 (their
    # grown tops), so the path is the single-square one plus 200 mm of flat.
    clearance_mm = 10.0
    exact_mm = 2.0 * _around_circle_mm((75.0, 25.0), clearance_mm) + 250.0
    result = shortest_path(
        (0.0, 0.0),
        (400.0, 0.0),
        [[100.0, 0.0], [300.0, 0.0]],
        [50.0, 50.0],
        clearance_mm,
    )
    assert result.lower_mm <= exact_mm <= result.upper_mm
    assert result.upper_mm - result.lower_mm < 1e-3 * exact_mm


def test_bracket_tightens_as_arc_segments_grow():
    args = ((0.0, 0.0), (200.0, 0.0), [[100.0, 0.0]], [50.0], 10.0)
    exact_mm = 2.0 * _around_circle_mm((75.0, 25.0), 10.0) + 50.0
    coarse = shortest_path(*args, arc_segments=8)
    fine = shortest_path(*args, arc_segments=64)
    assert coarse.lower_mm <= fine.lower_mm <= exact_mm
    assert exact_mm <= fine.upper_mm <= coarse.upper_mm
    assert fine.upper_mm - fine.lower_mm < coarse.upper_mm - coarse.lower_mm


def test_clearance_closes_a_gap_the_point_robot_passes_through():
    # Squares [75, 125] x [15, 65] and its mirror: a 30 mm gap around y = 0.
    centers, sides = [[100.0, 40.0], [100.0, -40.0]], [50.0, 50.0]
    start, target = (0.0, 0.0), (200.0, 0.0)
    for clearance_mm in (0.0, 10.0, 15.0):  # 15 mm: both grown edges touch y = 0.
        result = shortest_path(start, target, centers, sides, clearance_mm)
        assert result.lower_mm == pytest.approx(200.0, abs=1e-9)
        assert result.upper_mm == pytest.approx(200.0, abs=1e-9)
    closed = shortest_path(start, target, centers, sides, 20.0)
    exact_mm = 2.0 * _around_circle_mm((75.0, 65.0), 20.0) + 50.0
    assert closed.lower_mm <= exact_mm <= closed.upper_mm
    assert closed.upper_mm - closed.lower_mm < 1e-3 * exact_mm


def test_overlapping_squares_are_passed_as_their_union():
    # [75, 125] x [-25, 25] and [95, 145] x [-25, 25]: a 70 mm long rectangle.
    result = shortest_path(
        (0.0, 0.0), (220.0, 0.0), [[100.0, 0.0], [120.0, 0.0]], [50.0, 50.0]
    )
    expected_mm = 2.0 * math.sqrt(75.0**2 + 25.0**2) + 70.0
    assert result.length_mm == pytest.approx(expected_mm, abs=1e-9)


def test_vertex_inside_another_square_is_not_a_shortcut():
    # The small square [85, 115] x [5, 35] has its corners (85, 5) and
    # (115, 5) inside the big one; the path goes below the big square.
    result = shortest_path(
        (0.0, 0.0), (200.0, 0.0), [[100.0, 0.0], [100.0, 20.0]], [50.0, 30.0]
    )
    assert result.length_mm == pytest.approx(
        2.0 * math.sqrt(75.0**2 + 25.0**2) + 50.0, abs=1e-9
    )
    np.testing.assert_allclose(result.waypoints_mm[1:-1], [[75, -25], [125, -25]])


def test_point_robot_may_slide_along_the_seam_of_touching_squares():
    result = shortest_path(
        (0.0, 0.0), (200.0, 0.0), [[100.0, 25.0], [100.0, -25.0]], [50.0, 50.0]
    )
    assert result.length_mm == pytest.approx(200.0, abs=1e-9)


def test_target_on_an_obstacle_boundary_is_reachable():
    assert shortest_path_length(
        (0.0, 0.0), (75.0, 0.0), [[100.0, 0.0]], [50.0]
    ) == pytest.approx(75.0, abs=1e-9)
    rounded = shortest_path((0.0, 0.0), (65.0, 0.0), [[100.0, 0.0]], [50.0], 10.0)
    assert rounded.lower_mm == pytest.approx(65.0, abs=1e-9)
    assert rounded.upper_mm == pytest.approx(65.0, abs=1e-9)


def test_points_between_arc_and_tangent_polygon_keep_a_finite_upper_bound():
    # 10.005 mm from a corner of the 10 mm rounded square, in the direction of
    # a vertex of its 64-gon circumscribed polygon (radius 10 / cos(pi / 64)
    # = 10.012 mm): outside the rounded square, inside the polygon.
    radius_mm, angle_rad = 10.005, math.pi / 4 + math.pi / 64
    start = (
        125.0 + radius_mm * math.cos(angle_rad),
        25.0 + radius_mm * math.sin(angle_rad),
    )
    target = (
        75.0 - radius_mm * math.cos(angle_rad),
        25.0 + radius_mm * math.sin(angle_rad),
    )
    result = shortest_path(start, target, [[100.0, 0.0]], [50.0], 10.0)
    assert math.isfinite(result.upper_mm)
    # Over the top: tangent to the corner circle (it touches at angle
    # angle_rad + acos(r / radius)), arc up to pi / 2, the flat, and mirrored.
    touch_rad = angle_rad + math.acos(10.0 / radius_mm)
    exact_mm = 50.0 + 2.0 * (
        math.sqrt(radius_mm**2 - 10.0**2) + 10.0 * (math.pi / 2 - touch_rad)
    )
    assert result.lower_mm <= exact_mm <= result.upper_mm
    assert result.upper_mm - result.lower_mm < 1e-3 * exact_mm


@pytest.mark.parametrize("clearance_mm", [0.0, 5.0])
def test_enclosed_start_has_infinite_length_and_no_waypoints(clearance_mm):
    # Eight overlapping 60 mm squares on a 50 mm grid wall in [-20, 20]^2.
    centers = [(x, y) for x in (-50, 0, 50) for y in (-50, 0, 50) if (x, y) != (0, 0)]
    result = shortest_path((0.0, 0.0), (200.0, 0.0), centers, [60.0] * 8, clearance_mm)
    assert math.isinf(result.length_mm)
    assert math.isinf(result.upper_mm)
    assert result.waypoints_mm.shape == (0, 2)


@pytest.mark.parametrize("clearance_mm", [0.0, 10.0])
def test_padding_slots_are_ignored(clearance_mm):
    # Taken at face value, the padding at (50, 0) and (160, 0) would block.
    with_padding = shortest_path(
        (0.0, 0.0),
        (200.0, 0.0),
        [[100.0, 0.0], [50.0, 0.0], [160.0, 0.0]],
        [50.0, 0.0, -30.0],
        clearance_mm,
    )
    without = shortest_path(
        (0.0, 0.0), (200.0, 0.0), [[100.0, 0.0]], [50.0], clearance_mm
    )
    assert with_padding.lower_mm == without.lower_mm
    assert with_padding.upper_mm == without.upper_mm


def test_reversing_start_and_target_gives_the_same_length():
    centers = [[100.0, 20.0], [180.0, -30.0], [150.0, 60.0]]
    sides = [50.0, 70.0, 40.0]
    for clearance_mm in (0.0, 8.0):
        forward = shortest_path((0.0, 0.0), (300.0, 10.0), centers, sides, clearance_mm)
        back = shortest_path((300.0, 10.0), (0.0, 0.0), centers, sides, clearance_mm)
        assert back.lower_mm == pytest.approx(forward.lower_mm, rel=1e-12)
        assert back.upper_mm == pytest.approx(forward.upper_mm, rel=1e-12)
        assert forward.lower_mm > math.hypot(300.0, 10.0)


@settings(max_examples=60, deadline=None)
@given(
    start=st.tuples(coordinates, coordinates),
    target=st.tuples(coordinates, coordinates),
    obstacles=squares,
)
def test_point_robot_matches_brute_force_over_all_corner_sequences(
    start, target, obstacles
):
    centers, sides = _scene(obstacles)
    assume(_is_free(start, centers, sides, 0.0))
    assume(_is_free(target, centers, sides, 0.0))
    result = shortest_path(start, target, centers, sides)
    expected_mm = _brute_force_point_robot_mm(start, target, centers, sides)
    if math.isinf(expected_mm):
        assert math.isinf(result.length_mm)
        return
    assert result.length_mm == pytest.approx(expected_mm, rel=1e-9, abs=1e-9)
    assert result.lower_mm == result.upper_mm == result.length_mm
    waypoints = result.waypoints_mm
    np.testing.assert_allclose(waypoints[[0, -1]], [start, target])
    assert _polyline_length(waypoints) == pytest.approx(result.length_mm, rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    start=st.tuples(coordinates, coordinates),
    target=st.tuples(coordinates, coordinates),
    obstacles=squares,
    clearance_mm=st.sampled_from([0.0, 3.0, 12.5]),
)
def test_bound_is_symmetric_at_least_euclidean_and_brackets_consistently(
    start, target, obstacles, clearance_mm
):
    centers, sides = _scene(obstacles)
    assume(_is_free(start, centers, sides, clearance_mm))
    assume(_is_free(target, centers, sides, clearance_mm))
    fine = shortest_path(start, target, centers, sides, clearance_mm)
    coarse = shortest_path(start, target, centers, sides, clearance_mm, 8)
    back = shortest_path(target, start, centers, sides, clearance_mm)
    assert back.lower_mm == pytest.approx(fine.lower_mm, rel=1e-9, abs=1e-9)
    euclid_mm = math.dist(start, target)
    assert fine.length_mm == fine.lower_mm
    assert fine.lower_mm >= euclid_mm - 1e-9
    # Nested inscribed polygons, and every bound brackets the same exact value.
    assert coarse.lower_mm <= fine.lower_mm + 1e-9
    assert max(coarse.lower_mm, fine.lower_mm) <= min(coarse.upper_mm, fine.upper_mm)
    if math.isfinite(fine.length_mm):
        assert fine.upper_mm <= fine.lower_mm * (1 + 1e-3) + 1e-9
        _assert_path_keeps_clearance(fine.waypoints_mm, centers, sides, clearance_mm)


def _assert_path_keeps_clearance(waypoints, centers, sides, clearance_mm):
    # Inscribed-polygon chords may cut into a corner arc by at most its
    # sagitta, r (1 - cos(pi / 64)).
    allowed_mm = clearance_mm * math.cos(math.pi / 64) - 1e-6
    for p, q in itertools.pairwise(waypoints):
        for c, s in zip(centers, sides, strict=True):
            if s > 0:
                assert _segment_square_distance_mm(p, q, c, s) >= allowed_mm


@settings(max_examples=40, deadline=None)
@given(
    start=st.tuples(coordinates, coordinates),
    direction_rad=st.floats(0.0, 2.0 * math.pi),
    length_mm=st.floats(0.0, 300.0),
    obstacles=st.lists(
        st.tuples(
            st.floats(-300.0, 300.0),
            st.floats(-300.0, 300.0),
            st.floats(1.0, 80.0),
        ),
        max_size=4,
    ),
    clearance_mm=st.sampled_from([0.0, 3.0, 12.5]),
)
def test_bound_equals_the_euclidean_distance_when_unobstructed(
    start, direction_rad, length_mm, obstacles, clearance_mm
):
    start = np.array(start)
    heading = np.array([math.cos(direction_rad), math.sin(direction_rad)])
    target = start + length_mm * heading
    normal = np.array([-heading[1], heading[0]])
    # Obstacles placed relative to the start, all at least their circumradius
    # plus the clearance (and 1 mm) to one side of the line through the path.
    centers = np.zeros((len(obstacles), 2))
    for i, (along, off, side) in enumerate(obstacles):
        clear = side / math.sqrt(2.0) + clearance_mm + 1.0 + abs(off)
        centers[i] = start + along * heading + math.copysign(clear, off) * normal
    sides = np.array([o[2] for o in obstacles])
    result = shortest_path(start, target, centers, sides, clearance_mm)
    assert result.lower_mm == pytest.approx(length_mm, rel=1e-9, abs=1e-9)
    assert result.upper_mm == pytest.approx(length_mm, rel=1e-9, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    start=st.tuples(coordinates, coordinates),
    target=st.tuples(coordinates, coordinates),
    obstacles=squares,
    clearance_mm=st.sampled_from([3.0, 12.5]),
)
def test_rounded_bound_lies_between_point_robot_bounds_for_enclosing_squares(
    start, target, obstacles, clearance_mm
):
    # The rounded square contains the square of side s + sqrt(2) r (its
    # corners are the arcs' midpoints, vertices of the inscribed polygon) and
    # lies inside the square of side s + 2 r.
    centers, sides = _scene(obstacles)
    grown = np.where(sides > 0, sides + 2.0 * clearance_mm, sides)
    assume(_is_free(start, centers, grown, 0.0))
    assume(_is_free(target, centers, grown, 0.0))
    shrunk = np.where(sides > 0, sides + math.sqrt(2.0) * clearance_mm, sides)
    inner_mm = shortest_path_length(start, target, centers, shrunk)
    outer_mm = shortest_path_length(start, target, centers, grown)
    result = shortest_path(start, target, centers, sides, clearance_mm)
    assert inner_mm - 1e-9 <= result.lower_mm
    assert result.upper_mm <= outer_mm + 1e-9


BASE = dict(
    start_xy=(0.0, 0.0),
    target_xy=(200.0, 0.0),
    centers_mm=[[100.0, 0.0]],
    sides_mm=[50.0],
)


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"start_xy": (0.0, 0.0, 0.0)}, "start_xy"),
        ({"start_xy": (math.nan, 0.0)}, "start_xy"),
        ({"start_xy": (100.0, 10.0)}, "start_xy"),
        ({"start_xy": "origin"}, "start_xy"),
        ({"target_xy": (math.inf, 0.0)}, "target_xy"),
        ({"target_xy": [[200.0, 0.0]]}, "target_xy"),
        ({"target_xy": (70.0, 0.0), "clearance_mm": 10.0}, "target_xy"),
        ({"centers_mm": [[100.0, 0.0, 1.0]]}, "centers_mm"),
        ({"centers_mm": [100.0, 0.0]}, "centers_mm"),
        ({"centers_mm": [[math.nan, 0.0]]}, "centers_mm"),
        ({"sides_mm": [50.0, 20.0]}, "sides_mm"),
        ({"sides_mm": [math.inf]}, "sides_mm"),
        ({"clearance_mm": -1.0}, "clearance_mm"),
        ({"clearance_mm": math.nan}, "clearance_mm"),
        ({"arc_segments": 2}, "arc_segments"),
        ({"arc_segments": 16.0}, "arc_segments"),
    ],
)
def test_invalid_input_raises_a_value_error_naming_the_field(override, field):
    with pytest.raises(ValueError, match=field):
        shortest_path(**{**BASE, **override})


def test_start_inside_a_grown_obstacle_but_outside_the_square_is_rejected():
    with pytest.raises(ValueError, match="start_xy .* strictly inside obstacle 0"):
        shortest_path((130.0, 0.0), (200.0, 0.0), [[100.0, 0.0]], [50.0], 10.0)
