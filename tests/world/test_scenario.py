"""Tests of scenario construction, validation, padding and random generation."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import kdiff
from kdiff import validate
from kdiff.world import geometry, sampler, scenario
from kdiff.world.scenario import make_scenario


def exterior_distance(point, center, side):
    """Distance from a point to a closed square (0 inside), by clamping."""
    lo, hi = np.asarray(center) - side / 2, np.asarray(center) + side / 2
    return float(np.linalg.norm(np.asarray(point) - np.clip(point, lo, hi)))


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (
            {
                "start": (100.0, 110.0),
                "target": (300.0, 0.0),
                "obstacles": [(100, 100)],
            },
            r"^start \(100\.0, 110\.0\) is inside obstacle\[0\] at "
            r"\(100\.0, 100\.0\)",
        ),
        (
            {
                "start": (0, 0),
                "target": (210.0, 190.0),
                "obstacles": [(0, 300), (200, 200)],
            },
            r"^target \(210\.0, 190\.0\) is inside obstacle\[1\] at "
            r"\(200\.0, 200\.0\)",
        ),
        (
            {"start": (0, 0), "target": (300, 0), "obstacles": [(150, 0, 20)]},
            None,
        ),
        (
            {"start": (float("nan"), 0.0), "target": (300, 0)},
            r"^start\[0\] must be a finite number, got nan",
        ),
        (
            {"start": (0, 0), "target": (300, math.inf)},
            r"^target\[1\] must be a finite number, got inf",
        ),
        (
            {"start": (0, 0), "target": (1, 2, 3)},
            r"^target must have 2 numbers, got 3: \(1, 2, 3\)",
        ),
        (
            {"start": (0,), "target": (1, 2)},
            r"^start must have 2 or 3 numbers, got 1",
        ),
        (
            {"start": "ab", "target": (1, 2)},
            r"^start must be a sequence of 2 or 3 numbers, got 'ab'",
        ),
        (
            {"start": (0, 0), "target": (300, 0), "obstacles": [(150, 50, 0.0)]},
            r"^obstacle\[0\] side must be > 0 mm, got 0\.0",
        ),
        (
            {
                "start": (0, 0),
                "target": (300, 0),
                "obstacles": [(150, 50), (150, 50, -5)],
            },
            r"^obstacle\[1\] side must be > 0 mm, got -5",
        ),
        (
            {"start": (0, 0), "target": (300, 0), "obstacles": [(150, math.nan)]},
            r"^obstacle\[0\]\[1\] must be a finite number, got nan",
        ),
        (
            {"start": (0, 0, 0.5), "target": (300, 0), "heading_rad": 0.5},
            r"either in start or as heading_rad",
        ),
        (
            {"start": (0, 0), "target": (300, 0), "heading_rad": math.nan},
            r"^heading_rad must be a finite number, got nan",
        ),
        (
            {
                "start": (0, 0),
                "target": (300, 0),
                "obstacles": [(150, 50)] * 3,
                "num_slots": 2,
            },
            r"num_slots=2 is fewer than 3 obstacles",
        ),
        (
            {"start": (0, 0), "target": (300, 0), "robot_radius_mm": -1.0},
            r"robot_radius_mm must be in \[0, 65536\] mm, got -1\.0",
        ),
    ],
)
def test_invalid_scenarios_raise_errors_naming_the_field_and_value(kwargs, pattern):
    if pattern is None:  # a control case: valid
        make_scenario(**kwargs)
        return
    with pytest.raises(ValueError, match=pattern):
        make_scenario(**kwargs)


def test_a_start_on_an_obstacle_face_counts_as_inside_for_a_point_robot():
    with pytest.raises(ValueError, match=r"^start \(75\.0, 100\.0\)"):
        make_scenario((75.0, 100.0), (0.0, 0.0), [(100.0, 100.0)])


@pytest.mark.parametrize("label", ["start", "target"])
def test_the_robot_body_must_clear_every_obstacle(label):
    # 20 mm from the left face: fine for a particle, not for a 35 mm body.
    near, far = (55.0, 100.0), (-200.0, 100.0)
    start, target = (near, far) if label == "start" else (far, near)
    make_scenario(start, target, [(100.0, 100.0)])
    make_scenario(start, target, [(100.0, 100.0)], robot_radius_mm=19.5)
    with pytest.raises(ValueError, match=rf"^{label} .*robot radius 35\.0 mm"):
        make_scenario(start, target, [(100.0, 100.0)], robot_radius_mm=35.0)
    # Touching (a 20 mm body 20 mm from the face) is contact, as in the rollout.
    with pytest.raises(ValueError, match=rf"^{label} .*touching counts as inside"):
        make_scenario(start, target, [(100.0, 100.0)], robot_radius_mm=20.0)


@pytest.mark.parametrize(
    "start, target", [((0, 0), (300, 400)), ((50, 50), (-100, 50)), ((0, 0), (0, -10))]
)
def test_default_heading_faces_the_target(start, target):
    sc = make_scenario(start, target)
    want = math.atan2(target[1] - start[1], target[0] - start[0])
    assert float(sc.start[2]) == pytest.approx(want, abs=1e-6)


def test_heading_can_be_given_in_start_or_as_heading_rad():
    a = make_scenario((1, 2, 0.25), (300, 0))
    b = make_scenario((1, 2), (300, 0), heading_rad=0.25)
    np.testing.assert_array_equal(a.start, b.start)
    np.testing.assert_allclose(a.start, [1.0, 2.0, 0.25])


def test_obstacle_defaults_to_the_paper_50_mm_square_and_keeps_given_sides():
    sc = make_scenario((0, 0), (300, 0), [(100, 50), (200, -60, 30)])
    np.testing.assert_array_equal(sc.sides, [50.0, 30.0])
    np.testing.assert_array_equal(sc.centers, [[100, 50], [200, -60]])


@pytest.mark.parametrize(
    "num_obstacles, num_slots", [(0, None), (0, 3), (1, 4), (2, 2)]
)
def test_obstacles_are_padded_with_empty_slots(num_obstacles, num_slots):
    obstacles = [(100.0 * (i + 1), 80.0) for i in range(num_obstacles)]
    sc = make_scenario((0, 0), (500, 0), obstacles, num_slots=num_slots)
    n = max(num_obstacles, 1) if num_slots is None else num_slots
    assert sc.centers.shape == (n, 2) and sc.sides.shape == (n,)
    np.testing.assert_array_equal(sc.sides[num_obstacles:], 0.0)
    np.testing.assert_array_equal(sc.centers[num_obstacles:], 0.0)
    np.testing.assert_array_equal(sc.sides[:num_obstacles], 50.0)


def test_stack_pads_to_the_largest_slot_count_and_keeps_every_scenario():
    scs = [
        make_scenario((0, 0), (300, 0)),
        make_scenario((10, 0, 1.0), (300, 50), [(100, 50), (200, -60, 30)]),
        make_scenario((0, 5), (0, 300), [(60, 100)], num_slots=3),
    ]
    batch = scenario.stack(scs)
    assert batch.start.shape == (3, 3) and batch.target.shape == (3, 2)
    assert batch.centers.shape == (3, 3, 2) and batch.sides.shape == (3, 3)
    for i, sc in enumerate(scs):
        n = sc.sides.shape[0]
        np.testing.assert_array_equal(batch.start[i], sc.start)
        np.testing.assert_array_equal(batch.target[i], sc.target)
        np.testing.assert_array_equal(batch.sides[i, :n], sc.sides)
        np.testing.assert_array_equal(batch.sides[i, n:], 0.0)
        np.testing.assert_array_equal(batch.centers[i, :n], sc.centers)
    # A batch is the same pytree with a leading axis: it vmaps directly.
    first = jax.tree_util.tree_map(lambda x: x[1], batch)
    np.testing.assert_array_equal(first.sides[:2], scs[1].sides)


def test_stack_of_nothing_is_an_error():
    with pytest.raises(ValueError, match="at least one scenario"):
        scenario.stack([])


def test_box_clearance_is_signed_distance_to_the_square():
    def gap(point, center, side, height=None):
        h = None if height is None else jnp.asarray(height)
        return float(
            geometry.box_clearance(jnp.asarray(point), jnp.asarray(center), side, h)
        )

    assert gap((0.0, 0.0), (100.0, 0.0), 50.0) == pytest.approx(75.0)
    assert gap((0.0, 0.0), (100.0, 100.0), 50.0) == pytest.approx(75.0 * math.sqrt(2))
    assert gap((100.0, 110.0), (100.0, 100.0), 50.0) == pytest.approx(-15.0)
    assert gap((0.0, 0.0), (100.0, 0.0), 50.0, 20.0) == pytest.approx(75.0)
    assert gap((0.0, 0.0), (100.0, 0.0), 0.0) == math.inf


@pytest.fixture(scope="module")
def random_batch():
    return sampler.random_scenarios(
        jax.random.key(7), 64, num_obstacles=(1, 3), robot_radius_mm=35.0
    )


def test_random_scenarios_are_deterministic_in_the_key(random_batch):
    again = sampler.random_scenarios(
        jax.random.key(7), 64, num_obstacles=(1, 3), robot_radius_mm=35.0
    )
    for a, b in zip(
        jax.tree_util.tree_leaves(random_batch),
        jax.tree_util.tree_leaves(again),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    other = sampler.random_scenarios(
        jax.random.key(8), 64, num_obstacles=(1, 3), robot_radius_mm=35.0
    )
    assert not np.array_equal(random_batch.start, other.start)


def test_random_scenarios_keep_start_and_target_clear_of_obstacles(random_batch):
    need = 35.0 + 10.0  # robot radius + default margin
    b = random_batch
    assert b.start.shape == (64, 3) and b.target.shape == (64, 2)
    assert b.centers.shape == (64, 3, 2) and b.sides.shape == (64, 3)
    for i in range(64):
        for c, s in zip(np.asarray(b.centers[i]), np.asarray(b.sides[i]), strict=True):
            if s <= 0:
                continue
            assert exterior_distance(b.start[i, :2], c, s) > need
            assert exterior_distance(b.target[i], c, s) > need


def test_random_scenarios_respect_counts_distances_headings_and_sides(
    random_batch, key
):
    b = random_batch
    counts = np.sum(np.asarray(b.sides) > 0, axis=1)
    assert counts.min() >= 1 and counts.max() <= 3 and len(set(counts)) > 1
    assert set(np.unique(b.sides)) <= {0.0, 50.0}
    # Real obstacles fill the first slots; padding follows.
    assert np.all(np.diff((np.asarray(b.sides) > 0).astype(int), axis=1) <= 0)
    length = np.linalg.norm(np.asarray(b.target) - np.asarray(b.start[:, :2]), axis=1)
    assert length.min() >= 200.0
    assert np.all(np.abs(np.asarray(b.start[:, 2])) <= math.pi)
    assert np.all(
        (np.asarray(b.start[:, :2]) >= 0) & (np.asarray(b.start[:, :2]) <= 600)
    )
    small = sampler.random_scenarios(key, 3, num_obstacles=(2, 2))
    np.testing.assert_array_equal(np.sum(np.asarray(small.sides) > 0, axis=1), 2)


def test_random_scenarios_place_obstacles_near_the_straight_path(random_batch):
    b = random_batch
    start, target = np.asarray(b.start[:, :2]), np.asarray(b.target)
    seg = target - start
    for i in range(64):
        for c, s in zip(np.asarray(b.centers[i]), np.asarray(b.sides[i]), strict=True):
            if s <= 0:
                continue
            frac = float((c - start[i]) @ seg[i] / (seg[i] @ seg[i]))
            assert 0.2 - 1e-6 <= frac <= 0.8 + 1e-6


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"num_obstacles": (0, 2)}, "num_obstacles"),
        ({"num_obstacles": (3, 2)}, "num_obstacles"),
        ({"num": 0}, "num must be an int >= 1"),
    ],
)
def test_random_scenarios_reject_bad_arguments_naming_them(key, kwargs, pattern):
    kwargs = {"num": 4, **kwargs}
    with pytest.raises(ValueError, match=pattern):
        sampler.random_scenarios(key, **kwargs)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"start": "12"}, r"^start must be a sequence of 2 or 3 numbers, got '12'"),
        ({"num_slots": 2.5}, r"^num_slots must be an integer, got 2\.5"),
        ({"num_slots": True}, r"^num_slots must be an integer, not a bool"),
        ({"obstacles": None}, r"^obstacles must be a sequence .*got None"),
        ({"obstacles": "100,100"}, r"^obstacles must be a sequence"),
        ({"robot_radius_mm": "5"}, r"^robot_radius_mm must be a number, got '5'"),
        ({"start": (0, True)}, r"^start\[1\] must be a number, not a bool"),
        ({"heading_rad": "north"}, r"^heading_rad must be a number, got 'north'"),
        ({"start": (1e39, 0)}, r"^start\[0\] must be in \[-65536, 65536\] mm"),
        ({"start": (1e8, 1e8)}, r"^start\[0\] must be in \[-65536, 65536\] mm"),
        ({"target": (0, -7e4)}, r"^target\[1\] must be in \[-65536, 65536\] mm"),
        ({"start": (0, 0, 1e300)}, r"^start\[2\] \(heading_rad\) must be in"),
        ({"heading_rad": 2e3}, r"^heading_rad must be in \[-1024, 1024\]"),
        ({"obstacles": [(1e39, 0)]}, r"^obstacle\[0\] at \(1e\+39, 0\.0\).*65536"),
        ({"obstacles": [(65530, 0, 50)]}, r"^obstacle\[0\] .*reaches 65555 mm"),
        ({"obstacles": [(150, 50, 1e-45)]}, r"^obstacle\[0\] side must be in"),
    ],
)
def test_api_inputs_are_rejected_naming_the_field(kwargs, pattern):
    kwargs = {"start": (0, 0), "target": (300, 0), **kwargs}
    with pytest.raises(ValueError, match=pattern):
        make_scenario(**kwargs)


def test_numpy_and_jax_numbers_of_any_width_are_accepted():
    import jax.numpy as jnp

    a = make_scenario(
        np.array([0, 0], np.int16),
        (jnp.float32(300), np.float16(0)),
        [(np.float64(150), np.int8(50), jnp.bfloat16(20))],
        heading_rad=jnp.float32(0.5),
        num_slots=np.int64(2),
        robot_radius_mm=np.float32(5),
    )
    b = make_scenario((0, 0), (300, 0), [(150, 50, 20)], heading_rad=0.5, num_slots=2)
    for x, y in zip(
        jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True
    ):
        np.testing.assert_array_equal(x, y)


def test_the_edge_of_the_coordinate_range_still_resolves_every_step():
    """A rollout shifted to the range's corner takes the same path (float32)."""
    cfg = kdiff.preset(max_steps=20)
    lim = scenario.validate.COORD_LIMIT_MM
    here = make_scenario((0, 0), (300, 400), [(100, 100)])
    shift = np.array([-lim + 400, -lim + 400])
    there = make_scenario(shift, shift + (300, 400), [shift + (100, 100)])
    rollout = jax.jit(kdiff.rollout)
    (_, m0), (_, m1) = rollout(cfg, here), rollout(cfg, there)
    assert int(m1.steps) == int(m0.steps) == 20
    assert float(m1.path_length_mm) == pytest.approx(float(m0.path_length_mm), rel=0.03)


def _rollout_collides_at_start(sc, radius):
    cfg = kdiff.preset("khepera" if radius else "paper", max_steps=1)
    _, m = _jit_rollout(cfg, sc)
    return bool(m.collided) and int(m.steps) == 0


_jit_rollout = jax.jit(kdiff.rollout)


def test_the_touching_khepera_start_of_the_issue_is_rejected():
    with pytest.raises(
        ValueError, match=r"^start \(40\.0, 100\.0\) is inside obstacle"
    ):
        make_scenario((40, 100), (-200, 100), [(100, 100)], robot_radius_mm=35.0)
    make_scenario((39.99, 100), (-200, 100), [(100, 100)], robot_radius_mm=35.0)


@pytest.mark.parametrize("radius", [0.0, 35.0])
@given(
    offset=st.floats(-1e-3, 1e-3),
    corner=st.booleans(),
)
@settings(max_examples=40, deadline=None, derandomize=True)
def test_a_start_is_accepted_exactly_when_the_rollout_does_not_collide_there(
    radius, offset, corner
):
    # The start sits at distance ``radius + offset`` from the face (or the
    # corner) of a square at (100, 100): float32 decides near offset 0.
    d = radius + offset
    if corner:
        x = 75.0 - d / math.sqrt(2)
        start = (x, x + 50.0)
    else:
        start = (75.0 - d, 100.0)
    target = (-200.0, 100.0)
    try:
        make_scenario(start, target, [(100.0, 100.0)], robot_radius_mm=radius)
        accepted = True
    except ValueError as e:
        assert str(e).startswith("start")
        accepted = False
    raw = scenario.Scenario(
        start=jax.numpy.array([start[0], start[1], 0.0]),
        target=jax.numpy.array(target),
        centers=jax.numpy.array([[100.0, 100.0]]),
        sides=jax.numpy.array([50.0]),
    )
    assert accepted != _rollout_collides_at_start(raw, radius)


@pytest.mark.parametrize(
    "field, value, pattern",
    [
        ("start", np.zeros(2, np.float32), r"Scenario\.start must have shape \(3,\)"),
        ("target", np.zeros((1, 2), np.float32), r"Scenario\.target must have shape"),
        ("centers", np.zeros((1, 3), np.float32), r"Scenario\.centers must have"),
        ("sides", np.zeros((2, 1), np.float32), r"Scenario\.sides must have shape"),
        ("start", np.zeros(3, np.int32), r"Scenario\.start must be a floating"),
        ("target", [300.0, 0.0], r"Scenario\.target must be an array"),
    ],
)
def test_a_raw_scenario_with_wrong_shapes_is_refused_by_the_rollout(
    field, value, pattern
):
    sc = dataclasses.replace(make_scenario((0, 0), (300, 0)), **{field: value})
    with pytest.raises(ValueError, match=pattern):
        kdiff.rollout(kdiff.preset(max_steps=2), sc)


def test_a_batch_passed_without_vmap_is_refused_by_the_rollout():
    batch = scenario.stack([make_scenario((0, 0), (300, 0))] * 2)
    with pytest.raises(ValueError, match=r"vmap over a batch"):
        kdiff.rollout(kdiff.preset(max_steps=2), batch)


def test_more_obstacles_than_slots_are_refused_and_the_limit_is_accepted():
    far = [(1000.0 + 60 * (i % 64), 1000.0 + 60 * (i // 64)) for i in range(4097)]
    limit = validate.MAX_SLOTS
    sc = make_scenario((0, 0), (300, 0), far[:limit])
    assert sc.sides.shape == (limit,)
    with pytest.raises(ValueError, match=r"^obstacles: 4097 obstacles need more"):
        make_scenario((0, 0), (300, 0), far)
    with pytest.raises(ValueError, match=r"^obstacles: 4093 obstacles and 4 walls"):
        make_scenario((10, 10), (300, 10), far[: limit - 3], arena_mm=(9000, 9000))


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"num_obstacles": (1, 4097)}, r"num_obstacles\[1\] must be an int <= 4096"),
        ({"num_obstacles": (True, 2)}, r"num_obstacles\[0\] must be an integer"),
        ({"num_obstacles": 3}, r"num_obstacles must be \(lo, hi\)"),
        ({"arena_mm": -500}, r"arena_mm must be in \(0, 65536\] mm"),
        ({"arena_mm": 1e39}, r"arena_mm must be in"),
        ({"min_distance_mm": -1}, "min_distance_mm must be in"),
        ({"lateral_std_mm": float("nan")}, "lateral_std_mm must be a finite"),
        ({"side_mm": 0}, "side_mm must be in"),
        ({"num": 2.5}, "num must be an integer"),
    ],
)
def test_random_scenarios_range_check_every_argument(key, kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        sampler.random_scenarios(key, **{"num": 4, **kwargs})
