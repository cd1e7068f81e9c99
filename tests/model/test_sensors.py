"""Tests of the IR ray sensors (kdiff.model.sensors) against a brute-force ray march."""

from __future__ import annotations

import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings

from kdiff.model import sensors
from kdiff.model.robot import Pose

pytestmark = pytest.mark.usefixtures("x64_module")

MARCH_STEP_MM = 0.01
NUM_SLOTS = 3
BOX = (np.array([[100.0, 100.0]]), np.array([50.0]))  # spans [75, 125]^2


def march(origin, angle, centers, sides, max_range, direction=None):
    """Independent oracle: first sample along the ray inside a closed square."""
    if direction is None:
        direction = (math.cos(angle), math.sin(angle))
    t = np.arange(0.0, max_range + MARCH_STEP_MM, MARCH_STEP_MM)
    pts = np.asarray(origin, float) + t[:, None] * np.asarray(direction, float)
    hit = np.zeros(t.shape, bool)
    for c, s in zip(np.asarray(centers), np.asarray(sides), strict=True):
        if s > 0:
            hit |= np.all(np.abs(pts - c) <= 0.5 * s, axis=-1)
    first = np.flatnonzero(hit)
    return min(float(t[first[0]]), max_range) if first.size else max_range


@jax.jit
def _ray(origin, angle, centers, sides, max_range):
    return sensors.ray_distance(origin, angle, centers, sides, max_range)


_ray_grad = jax.jit(jax.grad(sensors.ray_distance, argnums=(0, 1)))
_box = jax.jit(jax.value_and_grad(sensors.ray_box_distance))
read_rays = jax.jit(sensors.read_rays)
read_inputs = jax.jit(sensors.read_inputs)


def ray(origin, angle, centers, sides, max_range):
    return float(_ray(*map(jnp.asarray, (origin, angle, centers, sides, max_range))))


def ray_grad(origin, angle, centers, sides, max_range):
    args = map(jnp.asarray, (origin, angle, centers, sides, max_range))
    d_origin, d_angle = _ray_grad(*args)
    return np.asarray(d_origin), float(d_angle)


def corner_gap(origin, angle, centers, sides):
    """Smallest distance from a square corner ahead of the ray to its line."""
    u = np.array([math.cos(angle), math.sin(angle)])
    gaps = [np.inf]
    for c, s in zip(centers, sides, strict=True):
        if s <= 0:
            continue
        for sx in (-1, 1):
            for sy in (-1, 1):
                rel = c + 0.5 * s * np.array([sx, sy]) - origin
                if rel @ u > 0:
                    gaps.append(abs(rel[0] * u[1] - rel[1] * u[0]))
    return min(gaps)


@st.composite
def ray_cases(draw):
    origin = np.array([draw(st.floats(-100, 100)), draw(st.floats(-100, 100))])
    angle = draw(st.floats(-math.pi, math.pi))
    n = draw(st.integers(0, NUM_SLOTS))
    centers = np.array(
        [[draw(st.floats(-150, 150)), draw(st.floats(-150, 150))] for _ in range(3)]
    )
    sides = np.array([draw(st.floats(5, 80)) if i < n else 0.0 for i in range(3)])
    max_range = draw(st.sampled_from([50.0, 120.0, 300.0]))
    return origin, angle, centers, sides, max_range


@given(ray_cases())
@settings(max_examples=150, deadline=None)
def test_ray_distance_matches_a_brute_force_march_for_random_poses(case):
    origin, angle, centers, sides, max_range = case
    # A ray clipping a corner by less than the march step is invisible to it.
    assume(corner_gap(origin, angle, centers, sides) > 10 * MARCH_STEP_MM)
    got = ray(*case)
    want = march(*case)
    assert 0.0 <= got <= max_range
    assert want - MARCH_STEP_MM - 1e-9 <= got <= want + 1e-9


@pytest.mark.parametrize(
    "name, origin, angle, want",
    [
        ("along +x into the left face", (0.0, 100.0), 0.0, 75.0),
        ("along +y into the bottom face", (100.0, 0.0), math.pi / 2, 75.0),
        ("along -x into the right face", (200.0, 90.0), math.pi, 75.0),
        ("along -y into the top face", (110.0, 250.0), -math.pi / 2, 125.0),
        ("at a corner diagonally", (0.0, 0.0), math.pi / 4, 75.0 * math.sqrt(2)),
        ("grazing the bottom face", (0.0, 75.0), 0.0, 75.0),
        ("grazing the top face", (0.0, 125.0), 0.0, 75.0),
        ("from a corner, pointing away", (75.0, 75.0), -3 * math.pi / 4, 0.0),
        ("from a corner, along its face", (125.0, 125.0), 0.0, 0.0),
        ("missing", (0.0, 0.0), -math.pi / 2, 300.0),
        ("just above the top face", (0.0, 125.001), 0.0, 300.0),
        ("from inside the box", (110.0, 90.0), 1.0, 0.0),
    ],
)
def test_ray_distance_at_edge_cases_matches_the_march(name, origin, angle, want):
    centers, sides = BOX
    got = ray(origin, angle, centers, sides, 300.0)
    assert got == pytest.approx(want, abs=1e-9), name
    assert want - MARCH_STEP_MM - 1e-9 <= march(origin, angle, centers, sides, 300.0)
    assert march(origin, angle, centers, sides, 300.0) <= want + MARCH_STEP_MM


@pytest.mark.parametrize(
    "origin, direction, want",
    [
        ((100.0, 0.0), (0.0, 1.0), 75.0),
        ((75.0, 0.0), (0.0, 1.0), 75.0),
        ((125.0, 0.0), (0.0, 1.0), 75.0),
        ((126.0, 0.0), (0.0, 1.0), None),
        ((300.0, 125.0), (-1.0, 0.0), 175.0),
        ((300.0, 75.0), (-1.0, 0.0), 175.0),
        ((300.0, 74.0), (-1.0, 0.0), None),
        ((110.0, 300.0), (0.0, -1.0), 175.0),
    ],
)
def test_axis_aligned_direction_handles_exactly_zero_components(
    origin, direction, want
):
    # cos(pi/2) is 6e-17, not 0: only a direct call tests a zero component.
    centers, sides = BOX
    direction = jnp.array(direction)
    got, grad = _box(jnp.asarray(origin), direction, centers[0], sides[0])
    got = float(got)
    oracle = march(origin, None, centers, sides, 300.0, direction=direction)
    if want is None:
        assert got == math.inf and oracle == 300.0
    else:
        assert got == want and oracle == pytest.approx(want, abs=MARCH_STEP_MM)
    assert np.all(np.isfinite(grad))


def test_grazing_reads_the_same_on_opposite_faces_by_symmetry():
    centers, sides = BOX
    readings = [
        ray((0.0, 75.0), 0.0, centers, sides, 300.0),
        ray((0.0, 125.0), 0.0, centers, sides, 300.0),
        ray((75.0, 0.0), math.pi / 2, centers, sides, 300.0),
        ray((125.0, 0.0), math.pi / 2, centers, sides, 300.0),
    ]
    assert readings == pytest.approx([75.0] * 4, abs=1e-9)


def test_ray_distance_is_the_range_when_the_box_is_beyond_it():
    centers, sides = BOX
    assert ray((0.0, 100.0), 0.0, centers, sides, 50.0) == 50.0
    assert ray((0.0, 100.0), 0.0, centers, sides, 75.5) == pytest.approx(75.0)


def test_padded_slots_with_side_zero_or_negative_are_ignored():
    centers = np.array([[40.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
    sides = np.array([0.0, -5.0, 20.0])
    assert ray((0.0, 0.0), 0.0, centers, sides, 300.0) == pytest.approx(90.0)
    assert ray((0.0, 0.0), 0.0, centers, np.zeros(3), 300.0) == 300.0


@given(st.permutations(range(3)))
@settings(max_examples=6, deadline=None)
def test_the_nearest_of_several_obstacles_wins_in_any_slot_order(order):
    centers = np.array([[200.0, 0.0], [80.0, 5.0], [140.0, -8.0]])[list(order)]
    sides = np.array([50.0, 30.0, 40.0])[list(order)]
    assert ray((0.0, 0.0), 0.0, centers, sides, 300.0) == pytest.approx(65.0)


EDGE_CASES = {
    "parallel to an edge, angle 0": ((0.0, 100.0), 0.0),
    "parallel to an edge, angle pi/2": ((100.0, 0.0), math.pi / 2),
    "grazing the bottom face": ((0.0, 75.0), 0.0),
    "grazing the top face": ((0.0, 125.0), 0.0),
    "grazing a side face at pi/2": ((125.0, 0.0), math.pi / 2),
    "through a corner": ((0.0, 0.0), math.pi / 4),
    "from a corner": ((75.0, 75.0), -3 * math.pi / 4),
    "missing": ((0.0, 0.0), -math.pi / 2),
    "beyond range": ((-400.0, 100.0), 0.0),
    "inside the box": ((110.0, 90.0), 1.0),
}


@pytest.mark.parametrize("name", EDGE_CASES)
def test_ray_distance_gradients_are_nan_free_at_edge_cases(name):
    origin, angle = EDGE_CASES[name]
    centers = np.array([[100.0, 100.0], [0.0, 0.0]])
    sides = np.array([50.0, 0.0])  # the second slot is padding at the origin
    d_origin, d_angle = ray_grad(origin, angle, centers, sides, 300.0)
    assert np.all(np.isfinite(d_origin)) and math.isfinite(d_angle)


@given(
    oy=st.floats(80.0, 120.0),
    ox=st.floats(-100.0, 50.0),
    angle=st.floats(-0.05, 0.05),
)
@settings(max_examples=40, deadline=None)
def test_ray_distance_gradient_on_a_face_is_the_analytic_one(ox, oy, angle):
    # Hitting the face x = 75: d = (75 - ox) / cos(a).
    assume(75.0 <= oy + (75.0 - ox) * math.tan(angle) <= 125.0)
    centers, sides = BOX
    d = (75.0 - ox) / math.cos(angle)
    assert ray((ox, oy), angle, centers, sides, 300.0) == pytest.approx(d, rel=1e-12)
    d_origin, d_angle = ray_grad((ox, oy), angle, centers, sides, 300.0)
    np.testing.assert_allclose(d_origin, [-1.0 / math.cos(angle), 0.0], atol=1e-12)
    assert d_angle == pytest.approx(d * math.tan(angle), abs=1e-9)


def test_reading_clipped_at_the_range_has_zero_gradient():
    centers, sides = BOX
    d_origin, d_angle = ray_grad((-400.0, 100.0), 0.0, centers, sides, 300.0)
    assert np.all(d_origin == 0.0) and d_angle == 0.0


# --- the paper's eq. (2)-(7) -------------------------------------------------

OFFSETS = (sensors.PAPER_SENSOR_OFFSET_RAD, 0.0, -sensors.PAPER_SENSOR_OFFSET_RAD)


@given(
    x=st.floats(-300, 300),
    y=st.floats(-300, 300),
    heading=st.floats(-math.pi, math.pi),
    offset=st.sampled_from(OFFSETS),
    distance=st.floats(1.0, 300.0),
)
@settings(max_examples=60, deadline=None)
def test_printed_paper_form_is_the_hit_abscissa_and_corrects_to_the_distance(
    x, y, heading, offset, distance
):
    theta = heading + offset
    # tan is singular or zero along the axes: the printed form is undefined there.
    assume(abs(math.cos(theta)) > 0.1 and abs(math.sin(theta)) > 0.1)
    pose = Pose(jnp.asarray(x), jnp.asarray(y), jnp.asarray(heading))
    hit_x = x + distance * math.cos(theta)
    hit_y = y + distance * math.sin(theta)
    printed = float(sensors.paper_sensor_form(pose, jnp.asarray(hit_y), offset))
    assert printed == pytest.approx(hit_x, abs=1e-9)
    corrected = float(
        sensors.distance_from_paper_form(pose, jnp.asarray(printed), offset)
    )
    assert corrected == pytest.approx(distance, abs=1e-8)


@pytest.mark.parametrize("offset", OFFSETS)
def test_paper_form_recovers_the_ray_reading_of_a_real_obstacle(offset):
    heading = 0.9 - offset  # every sensor points at 0.9 rad
    pose = Pose(jnp.asarray(60.0), jnp.asarray(40.0), jnp.asarray(heading))
    centers, sides = np.array([[130.0, 150.0]]), np.array([50.0])
    d = ray((60.0, 40.0), 0.9, centers, sides, 300.0)
    assert d < 300.0
    hit_y = 40.0 + d * math.sin(0.9)
    printed = float(sensors.paper_sensor_form(pose, jnp.asarray(hit_y), offset))
    # Read literally, the printed expression is not the distance ...
    assert abs(printed - d) > 10.0
    # ... but (X_i - X_R) / cos(theta) is.
    corrected = sensors.distance_from_paper_form(pose, jnp.asarray(printed), offset)
    assert float(corrected) == pytest.approx(d, rel=1e-10)


# --- layouts -----------------------------------------------------------------


def test_three_ray_layout_points_left_front_right_at_30_degrees():
    layout = sensors.three_ray_layout()
    np.testing.assert_allclose(layout.angles_rad, [math.pi / 6, 0.0, -math.pi / 6])
    np.testing.assert_array_equal(layout.ranges_mm, [50.0, 50.0, 50.0])
    assert layout.name == "paper" and layout.groups == ((0,), (1,), (2,))


def test_long_layout_has_a_300_mm_front_ray():
    layout = sensors.three_ray_layout(front_range_mm=300.0)
    np.testing.assert_array_equal(layout.ranges_mm, [50.0, 300.0, 50.0])
    np.testing.assert_array_equal(sensors.input_ranges(layout), [50.0, 300.0, 50.0])
    assert layout.name == "long"


def test_three_ray_layout_reads_each_direction_from_the_centre():
    layout = sensors.three_ray_layout(front_range_mm=300.0)
    pose = Pose(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0))
    # One box straight ahead, one on each 30-degree ray.
    c30, s30 = math.cos(math.pi / 6), math.sin(math.pi / 6)
    centers = jnp.array(
        [[150.0, 0.0], [40 * c30 + 5, 40 * s30], [30 * c30 + 5, -30 * s30]]
    )
    sides = jnp.array([20.0, 10.0, 10.0])
    got = np.asarray(read_inputs(pose, layout, centers, sides))
    want = [
        march((0, 0), math.pi / 6, centers, sides, 50.0),
        march((0, 0), 0.0, centers, sides, 300.0),
        march((0, 0), -math.pi / 6, centers, sides, 50.0),
    ]
    np.testing.assert_allclose(got, want, atol=MARCH_STEP_MM)
    assert got[1] == pytest.approx(140.0)


@pytest.mark.parametrize("long_front", [None, 300.0])
def test_khepera_layout_groups_two_ir_sensors_per_input(long_front):
    layout = sensors.khepera_ir_layout(long_front_range_mm=long_front)
    beams = 3
    n_rays = 8 * beams + (long_front is not None)
    assert layout.angles_rad.shape == layout.ranges_mm.shape == (n_rays,)
    left, front, right = layout.groups
    assert left == tuple(range(0, 6)) and right == tuple(range(12, 18))
    assert front[:6] == tuple(range(6, 12))
    angles = np.rad2deg(np.asarray(layout.angles_rad))
    np.testing.assert_allclose(angles[list(left)], [90] * 3 + [45] * 3)
    np.testing.assert_allclose(angles[list(right)], [-45] * 3 + [-90] * 3)
    offsets = np.rad2deg(np.asarray(layout.beam_offsets_rad))
    np.testing.assert_allclose(offsets[:3], [-15.0, 0.0, 15.0])
    # The rear sensors (170 and -170 deg) feed no input.
    assert not set(range(18, 24)) & set(left + front + right)
    if long_front is None:
        assert front == tuple(range(6, 12)) and layout.name == "ir8"
        np.testing.assert_array_equal(sensors.input_ranges(layout), [50.0] * 3)
    else:
        assert front == tuple(range(6, 12)) + (24,) and layout.name == "ir8+long"
        assert float(layout.ranges_mm[24]) == 300.0
        assert float(layout.angles_rad[24]) == 0.0
        np.testing.assert_array_equal(sensors.input_ranges(layout), [50.0, 300.0, 50.0])


def test_a_short_ray_that_sees_nothing_does_not_mask_the_long_ray_in_its_group():
    layout = sensors.khepera_ir_layout(long_front_range_mm=300.0)
    pose = Pose(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0))
    centers, sides = jnp.array([[200.0, 0.0]]), jnp.array([50.0])
    raw = np.asarray(read_rays(pose, layout, centers, sides))
    assert np.all(raw[6:12] == 50.0)  # the short front rays see nothing
    inputs = np.asarray(read_inputs(pose, layout, centers, sides))
    # The long ray starts on the 35 mm rim and hits the face at x = 175.
    np.testing.assert_allclose(inputs, [50.0, 140.0, 50.0])


def test_a_short_ray_that_sees_something_closer_wins_in_its_group():
    layout = sensors.khepera_ir_layout(long_front_range_mm=300.0)
    pose = Pose(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0))
    centers, sides = jnp.array([[80.0, 0.0]]), jnp.array([50.0])
    inputs = np.asarray(read_inputs(pose, layout, centers, sides))
    assert inputs[1] == pytest.approx(20.0)  # face at 55, rim at 35


@pytest.mark.parametrize(
    "layout",
    [sensors.khepera_ir_layout(), sensors.three_ray_layout(mount_radius_mm=35.0)],
    ids=["ir8", "three"],
)
def test_mount_radius_puts_every_ray_origin_on_the_rim(layout):
    pose = Pose(jnp.asarray(12.0), jnp.asarray(-4.0), jnp.asarray(0.4))
    origins, directions = sensors.ray_origins(pose, layout)
    rel = np.asarray(origins) - [12.0, -4.0]
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 35.0, rtol=1e-6)
    mount = 0.4 + np.asarray(layout.angles_rad)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (bearing - mount))), 0.0, atol=1e-6)
    offsets = 0.0 if layout.beam_offsets_rad is None else layout.beam_offsets_rad
    pointing = mount + np.asarray(offsets)
    np.testing.assert_allclose(
        directions, np.stack([np.cos(pointing), np.sin(pointing)], -1), atol=1e-6
    )


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"front_range_mm": 0.0}, "front_range_mm"),
        ({"side_range_mm": math.nan}, "side_range_mm"),
        ({"mount_radius_mm": -1.0}, "mount_radius_mm"),
    ],
)
def test_three_ray_layout_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        sensors.three_ray_layout(**kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"range_mm": -5.0}, "range_mm"),
        ({"long_front_range_mm": math.inf}, "long_front_range_mm"),
        ({"rays_per_beam": 0}, "rays_per_beam"),
    ],
)
def test_khepera_layout_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        sensors.khepera_ir_layout(**kwargs)
