"""Rectangles and arena walls: sensors, clearance, rollouts, lower bound, CLI.

Rays and clearance are checked against brute force (a ray march, a dense
sampling of the boundary); the lower bound against hand-computed paths; the
square form stays what it was (``heights=None``, the same numbers).
"""

from __future__ import annotations

import json
import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest
from hypothesis import assume, given, settings

import kdiff
from kdiff import cli, sim
from kdiff.analysis import lower_bound as sp
from kdiff.model import sensors
from kdiff.model.robot import Pose, RobotParams
from kdiff.viz import plotting
from kdiff.world import scenario
from kdiff.world.scenario import make_scenario

matplotlib.use("Agg")

MARCH_STEP_MM = 0.01
ARENA = (800.0, 600.0)


def march(origin, angle, centers, widths, heights, max_range):
    """First sample along the ray inside a closed rectangle (independent oracle)."""
    direction = np.array([math.cos(angle), math.sin(angle)])
    t = np.arange(0.0, max_range + MARCH_STEP_MM, MARCH_STEP_MM)
    pts = np.asarray(origin, float) + t[:, None] * direction
    hit = np.zeros(t.shape, bool)
    for c, w, h in zip(centers, widths, heights, strict=True):
        if w > 0:
            hit |= np.all(np.abs(pts - c) <= 0.5 * np.array([w, h]), axis=-1)
    first = np.flatnonzero(hit)
    return min(float(t[first[0]]), max_range) if first.size else max_range


def corner_gap(origin, angle, centers, widths, heights):
    """Smallest distance from a rectangle corner ahead of the ray to its line."""
    u = np.array([math.cos(angle), math.sin(angle)])
    gaps = [np.inf]
    for c, w, h in zip(centers, widths, heights, strict=True):
        if w <= 0:
            continue
        for sx in (-1, 1):
            for sy in (-1, 1):
                rel = c + 0.5 * np.array([sx * w, sy * h]) - origin
                if rel @ u > 0:
                    gaps.append(abs(rel[0] * u[1] - rel[1] * u[0]))
    return min(gaps)


@jax.jit
def _ray(origin, angle, centers, widths, heights, max_range):
    return sensors.ray_distance(
        origin, angle, centers, widths, max_range, heights=heights
    )


@st.composite
def rectangle_cases(draw):
    origin = np.array([draw(st.floats(-100, 100)), draw(st.floats(-100, 100))])
    angle = draw(st.floats(-math.pi, math.pi))
    n = draw(st.integers(1, 3))

    def coord():
        return draw(st.floats(-150, 150))

    centers = np.array([[coord(), coord()] for _ in range(3)])
    widths = np.array([draw(st.floats(2, 120)) if i < n else 0.0 for i in range(3)])
    heights = np.array([draw(st.floats(2, 120)) if i < n else 0.0 for i in range(3)])
    max_range = draw(st.sampled_from([50.0, 300.0]))
    return origin, angle, centers, widths, heights, max_range


@given(rectangle_cases())
@settings(max_examples=120, deadline=None)
def test_ray_distance_to_rectangles_matches_a_brute_force_march(case):
    origin, angle, centers, widths, heights, max_range = case
    assume(corner_gap(origin, angle, centers, widths, heights) > 10 * MARCH_STEP_MM)
    with jax.enable_x64(True):
        got = float(_ray(*map(jnp.asarray, case)))
    want = march(*case)
    assert want - MARCH_STEP_MM - 1e-9 <= got <= want + 1e-9


def test_rays_inside_an_arena_read_the_wall_they_leave_through(x64):
    walls = np.array(scenario.arena_walls(ARENA))
    centers, widths, heights = walls[:, :2], walls[:, 2], walls[:, 3]
    rng = np.random.default_rng(0)
    for _ in range(50):
        origin = rng.uniform((1.0, 1.0), (ARENA[0] - 1, ARENA[1] - 1))
        angle = rng.uniform(-math.pi, math.pi)
        u = np.array([math.cos(angle), math.sin(angle)])
        # Where the ray leaves [0, W] x [0, H], in closed form.
        exits = [
            (bound - o) / d
            for o, d, bound in zip(origin, u, (ARENA[0], ARENA[1]), strict=True)
            if d > 1e-12
        ] + [-o / d for o, d in zip(origin, u, strict=True) if d < -1e-12]
        got = float(
            _ray(
                jnp.asarray(origin),
                jnp.asarray(angle),
                jnp.asarray(centers),
                jnp.asarray(widths),
                jnp.asarray(heights),
                jnp.asarray(2000.0),
            )
        )
        assert got == pytest.approx(min(exits), rel=1e-12, abs=1e-9)


def test_ray_gradients_against_rectangles_and_walls_are_nan_free(x64):
    sc = make_scenario((400, 300), (700, 300), [(500, 300, 100, 30)], arena_mm=ARENA)
    layout = sensors.khepera_ir_layout()

    def total(x, y, a):
        return jnp.sum(
            sensors.read_rays(
                Pose(x, y, a), layout, sc.centers, sc.sides, scenario.heights_of(sc)
            )
        )

    grad = jax.jit(jax.grad(total, argnums=(0, 1, 2)))
    # Along a face, at a corner, and grazing a wall (a ray parallel to it).
    for pose in ((420.0, 300.0, 0.0), (450.0 - 20, 315.0, 0.0), (20.0, 40.0, 0.0)):
        g = grad(*map(jnp.asarray, pose))
        assert all(np.isfinite(float(v)) for v in g)


def test_clearance_to_rectangles_matches_a_dense_boundary_sampling(x64):
    rng = np.random.default_rng(1)
    centers = rng.uniform(-100, 100, (4, 2))
    widths, heights = rng.uniform(5, 120, 4), rng.uniform(5, 120, 4)
    sc = kdiff.Scenario(
        start=jnp.zeros(3),
        target=jnp.zeros(2),
        centers=jnp.asarray(centers),
        sides=jnp.asarray(widths),
        heights=jnp.asarray(heights),
    )
    s = np.linspace(0.0, 1.0, 4001)
    boundary = []
    for c, w, h in zip(centers, widths, heights, strict=True):
        x0, y0, x1, y1 = c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2
        for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1))):
            boundary.append(np.array(a) + s[:, None] * (np.array(b) - np.array(a)))
        for a, b in (((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            boundary.append(np.array(a) + s[:, None] * (np.array(b) - np.array(a)))
    boundary = np.concatenate(boundary)
    radius = 7.0
    params = RobotParams(radius_mm=radius)
    clear = jax.jit(lambda x, y: sim.clearance(Pose(x, y, 0.0), sc, params))
    for p in rng.uniform(-200, 200, (200, 2)):
        inside = np.any(np.all(np.abs(p - centers) < 0.5 * np.c_[widths, heights], 1))
        distance = np.min(np.hypot(*(boundary - p).T))
        got = float(clear(*p)) + radius
        if inside:
            assert got < 0 and -got == pytest.approx(distance, abs=0.05)
        else:
            assert got == pytest.approx(distance, abs=0.05)


def test_a_square_written_as_a_rectangle_runs_bit_for_bit_the_same():
    cfg = kdiff.preset("khepera", max_steps=200)
    square = make_scenario((0, 0), (300, 400), [(100, 100)], robot_radius_mm=35)
    rect = make_scenario((0, 0), (300, 400), [(100, 100, 50, 50)], robot_radius_mm=35)
    assert square.heights is None and rect.heights is None
    forced = kdiff.Scenario(
        square.start, square.target, square.centers, square.sides, square.sides
    )
    run = jax.jit(kdiff.rollout)
    (t0, m0), (t1, m1) = run(cfg, square), run(cfg, forced)
    for a, b in zip(
        jax.tree_util.tree_leaves((t0, m0)),
        jax.tree_util.tree_leaves((t1, m1)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "start, target",
    [
        ((100.0, 550.0, math.pi / 2), (700.0, 550.0)),
        ((60.0, 60.0, -2.5), (700.0, 100.0)),
    ],
)
def test_a_rollout_in_an_arena_never_leaves_it(start, target):
    # Without walls these runs swing the body across the line y = 600 or y = 0.
    cfg = kdiff.preset("khepera", max_steps=400)
    radius = float(cfg.robot.radius_mm)
    run = jax.jit(kdiff.rollout)
    bodies = {}
    for arena in (None, ARENA):
        sc = make_scenario(start, target, [], arena_mm=arena, robot_radius_mm=radius)
        traj, metrics = run(cfg, sc)
        poses = np.asarray(traj.poses)[np.asarray(traj.valid)]
        bodies[arena] = (
            poses[:, 0].min() - radius,
            poses[:, 1].min() - radius,
            poses[:, 0].max() + radius,
            poses[:, 1].max() + radius,
        )
        if arena is not None:
            assert bool(metrics.reached) and not bool(metrics.collided)
            assert float(metrics.min_clearance_mm) > 0
    lo_x, lo_y, hi_x, hi_y = bodies[ARENA]
    assert lo_x > 0 and lo_y > 0 and hi_x < ARENA[0] and hi_y < ARENA[1]
    lo_x, lo_y, hi_x, hi_y = bodies[None]
    assert lo_y < 0 or hi_y > ARENA[1]


def test_a_body_that_touches_a_wall_has_collided():
    cfg = kdiff.preset("khepera", max_steps=50)
    sc = make_scenario((400, 300), (700, 300), [], arena_mm=ARENA)
    params = cfg.robot
    gap = sim.clearance(Pose(40.0, 300.0, 0.0), sc, params)
    assert float(gap) == pytest.approx(5.0)  # 40 mm from the wall, radius 35
    assert bool(scenario.in_contact(sim.clearance(Pose(35.0, 300.0, 0.0), sc, params)))


def test_the_lower_bound_stays_inside_the_arena_around_a_rectangle():
    # A 20 x 260 barrier sunk into the bottom wall of a 400 x 300 arena,
    # x in [190, 210], y in [-10, 250]: the way is over its top corners.
    # Without the walls the way under it is shorter. (A barrier that merely
    # touched the wall would leave the point robot a seam along y = 0: the
    # bound allows contact, module docstring of kdiff.analysis.lower_bound.)
    start, target = (100.0, 100.0), (300.0, 100.0)
    barrier = (200.0, 120.0, 20.0, 260.0)
    sc = make_scenario(start, target, [barrier], arena_mm=(400.0, 300.0))
    over = 2 * math.hypot(90.0, 150.0) + 20.0
    under = 2 * math.hypot(90.0, 110.0) + 20.0
    got = sp.shortest_path(start, target, sc.centers, sc.sides, heights_mm=sc.heights)
    assert got.length_mm == pytest.approx(over, rel=1e-9)
    bare = sp.shortest_path(start, target, [barrier[:2]], [20.0], heights_mm=[260.0])
    assert bare.length_mm == pytest.approx(under, rel=1e-9)
    # The body radius r: around the two rounded corners (centres (190, 250)
    # and (210, 250)): two tangents, two arcs of angle alpha, the 20 mm top.
    r = 10.0
    d = math.hypot(90.0, 150.0)
    alpha = math.atan2(150.0, 90.0) + math.asin(r / d)
    exact = 2 * (math.sqrt(d * d - r * r) + r * alpha) + 20.0
    grown = sp.shortest_path(
        start, target, sc.centers, sc.sides, r, heights_mm=sc.heights
    )
    assert grown.lower_mm <= exact <= grown.upper_mm
    assert grown.length_mm == pytest.approx(exact, rel=1e-3)
    waypoints = grown.waypoints_mm
    assert np.all((waypoints > r - 1e-9) & (waypoints < (400 - r, 300 - r)))


def test_the_lower_bound_is_infinite_when_a_rectangle_closes_the_arena():
    sc = make_scenario(
        (100.0, 100.0),
        (300.0, 100.0),
        [(200.0, 150.0, 20.0, 320.0)],
        arena_mm=(400, 300),
    )
    got = sp.shortest_path(
        (100.0, 100.0), (300.0, 100.0), sc.centers, sc.sides, 0.0, heights_mm=sc.heights
    )
    assert got.length_mm == math.inf


def test_the_lower_bound_in_an_empty_arena_is_the_straight_line_or_the_walls_bend_it():
    sc = make_scenario((100.0, 100.0), (700.0, 500.0), [], arena_mm=ARENA)
    got = sp.shortest_path_length(
        (100.0, 100.0),
        (700.0, 500.0),
        sc.centers,
        sc.sides,
        35.0,
        heights_mm=sc.heights,
    )
    assert got == pytest.approx(math.hypot(600.0, 400.0), rel=1e-9)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(start=(-10, 100)), r"^start \(-10.0, 100.0\) is outside the arena"),
        (dict(target=(700, 650)), r"^target \(700.0, 650.0\) is outside the arena"),
        (dict(start=(20, 100)), r"^start .* touches the wall of the arena"),
        (dict(target=(795, 300)), r"^target .* touches the wall"),
        (dict(start=(350, 300)), r"^start .* inside obstacle\[0\] .*200 x 40 mm"),
        (dict(arena_mm=(800,)), r"^arena_mm must have 2 or 4 numbers"),
        (dict(arena_mm=(800, -5)), r"^arena_mm .* positive y range"),
        (dict(arena_mm=(10, 0, 5, 600)), r"^arena_mm .* positive x range"),
        (dict(arena_mm=(70000, 600)), r"^arena_mm .* beyond the supported"),
        (dict(num_slots=4), r"^num_slots=4 is fewer than 1 obstacles and 4 walls"),
    ],
)
def test_bad_rectangles_and_arenas_are_refused_naming_the_field(kwargs, pattern):
    args = dict(
        start=(100, 100),
        target=(700, 500),
        obstacles=[(350, 300, 200, 40)],
        arena_mm=ARENA,
        robot_radius_mm=35.0,
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=pattern):
        make_scenario(**args)


@pytest.mark.parametrize(
    "obstacle, pattern",
    [
        ((0, 0, 0, 5), r"obstacle\[0\] width must be > 0"),
        ((0, 0, 5, -1), r"obstacle\[0\] height must be > 0"),
        ((0, 0, 5, 5, 5), r"obstacle\[0\] must have 2 or 3 or 4 numbers"),
        ((65000, 0, 2000, 5), r"obstacle\[0\] at .* \(2000 x 5 mm\) reaches"),
    ],
)
def test_bad_rectangles_are_refused_naming_the_obstacle(obstacle, pattern):
    with pytest.raises(ValueError, match=pattern):
        make_scenario((-300, -300), (-300, 300), [obstacle])


def test_walls_close_the_box_and_follow_the_obstacles():
    sc = make_scenario((10, 10), (50, 50), [(30, 80, 4, 6)], arena_mm=(-5, -5, 100, 90))
    assert sc.centers.shape == (5, 2)
    np.testing.assert_allclose(sc.sides[0], 4.0)
    np.testing.assert_allclose(sc.heights[0], 6.0)
    t = scenario.WALL_THICKNESS_MM
    walls = np.c_[
        np.asarray(sc.centers[1:]), np.asarray(sc.sides[1:]), np.asarray(sc.heights[1:])
    ]
    lo = walls[:, :2] - walls[:, 2:] / 2
    hi = walls[:, :2] + walls[:, 2:] / 2
    # The inner faces are the box; bottom and top run over the corners.
    assert hi[0, 1] == -5 and lo[1, 1] == 90 and hi[2, 0] == -5 and lo[3, 0] == 100
    np.testing.assert_allclose(lo[0], (-5 - t, -5 - t))
    np.testing.assert_allclose(hi[1], (100 + t, 90 + t))


def test_stack_gives_every_scenario_heights_when_one_has_rectangles():
    square = make_scenario((0, 0), (300, 0), [(150, 100)])
    rect = make_scenario((0, 0), (300, 0), [(150, 100, 30, 60), (150, -100, 10, 10)])
    batch = scenario.stack([square, rect])
    np.testing.assert_array_equal(batch.heights, [[50.0, 0.0], [60.0, 10.0]])
    assert scenario.stack([square, square]).heights is None


@pytest.mark.slow
def test_the_fast_kernel_reads_rectangles_and_walls_as_the_reference(x64):
    cfg = kdiff.preset("khepera", max_steps=150)
    kw = dict(arena_mm=ARENA, robot_radius_mm=35.0, num_slots=6)
    batch = scenario.stack(
        [
            make_scenario((100, 550, math.pi / 2), (700, 550), [], **kw),
            make_scenario((100, 100), (700, 500), [(350, 300, 200, 40)], **kw),
            make_scenario((60, 300, math.pi), (600, 300), [(300, 300, 30, 220)], **kw),
        ]
    )
    fast_traj, fast = sim.rollout_batch(cfg, batch, fast=True)
    ref_traj, ref = sim.rollout_batch(cfg, batch, fast=False)
    assert np.any(np.asarray(ref_traj.readings) < 50.0)
    for name in sim.Metrics._fields:
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=1e-9)
    # Readings are left out: where one lies beyond the target the kernel
    # records it as ignored (the range), the reference as read.
    for name in ("poses", "wheel_speeds", "avoid_weight", "clearance_mm"):
        a, b = getattr(fast_traj, name), getattr(ref_traj, name)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=name)


def test_simulate_takes_rectangles_and_an_arena_end_to_end(capsys, tmp_path):
    out = tmp_path / "run.csv"
    rc = cli.main(
        [
            "simulate",
            "--preset",
            "khepera",
            "--start",
            "100,550,90",
            "--target",
            "700,550",
            "--obstacle",
            "400,400,60,120",
            "--arena",
            "800,600",
            "--max-steps",
            "600",
            "--json",
            "--trajectory",
            str(out),
        ]
    )
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    result = json.loads(captured.out)
    assert result["reached"] and not result["collided"]
    rows = np.loadtxt(out, delimiter=",", skiprows=1, usecols=(1, 2))
    assert np.all((rows > 35.0) & (rows < (800.0 - 35.0, 600.0 - 35.0)))


@pytest.mark.parametrize(
    "args, option",
    [
        (["--arena", "800"], "--arena"),
        (["--arena", "800,x"], "--arena"),
        (["--arena", "800,0"], "--arena"),
        (["--arena", "800,600", "--start", "900,100"], "--start"),
        (["--arena", "800,600", "--target", "300,600"], "--target"),
        (["--obstacle", "100,100,300,10"], "--start"),
        (["--obstacle", "1,2,3,4,5"], "--obstacle"),
        (["--obstacle", "300,300,0,10"], "--obstacle"),
    ],
)
def test_bad_arena_or_rectangle_exits_2_naming_the_option(capsys, args, option):
    base = {"--start": "100,100", "--target": "500,400"}
    argv = list(args)
    for key, value in base.items():
        if key not in argv:
            argv += [key, value]
    rc = cli.main(["simulate", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"kdiff: error: {option}"), err


def test_plots_draw_rectangles_and_walls():
    sc = make_scenario((100, 100), (700, 500), [(350, 300, 200, 40)], arena_mm=ARENA)
    traj, _ = jax.jit(kdiff.rollout)(kdiff.preset(max_steps=20), sc)
    fig, ax = matplotlib.pyplot.subplots()
    plotting.plot_trajectory(ax, traj, sc)
    boxes = sorted(
        (p.get_width(), p.get_height())
        for p in ax.patches
        if isinstance(p, matplotlib.patches.Rectangle)
    )
    t = scenario.WALL_THICKNESS_MM
    want = [(200.0, 40.0), (t, 600 + 2 * t), (t, 600 + 2 * t)]
    want += [(800 + 2 * t, t), (800 + 2 * t, t)]
    assert boxes == sorted(want)
    matplotlib.pyplot.close(fig)


def test_the_emulator_reads_walls_and_stalls_against_them():
    from kdiff.hardware import emulator
    from kdiff.hardware.clock import ManualClock

    cfg = kdiff.preset("khepera", max_steps=10)
    sc = make_scenario((60.0, 300.0, math.pi), (400, 300), [], arena_mm=ARENA)
    clock = ManualClock()
    emu = emulator.KheperaEmulator(cfg, sc, emulator.EmulatorParams(), clock)
    d, _ = emu.true_distances()
    # Sensors 2 and 3 (front, +-10 deg, beams of +-15 deg) sit on the 35 mm
    # rim facing the wall 60 mm away: they read about 25 mm, not the range.
    assert np.all(d[2:4] < 27.0) and np.all(d[2:4] > 24.0)
    assert emu.handle("D,5,5") == "d"
    clock.sleep(10.0)
    emu.handle("H")
    assert emu.collided and emu.true_pose()[0] > 35.0


def test_emulate_takes_simulates_rectangles_and_arena():
    from kdiff.cli import hardware as hardware_cli

    args = cli.build_parser().parse_args(
        ["emulate", "--pty", "--start", "100,100", "--obstacle", "400,300,200,40"]
        + ["--arena", "800,600"]
    )
    sc = hardware_cli._scenario(args, kdiff.preset("khepera"), None)
    assert sc.centers.shape == (5, 2)
    np.testing.assert_array_equal(sc.heights[0], 40.0)
    np.testing.assert_array_equal(sc.sides[0], 200.0)


def test_the_animation_draws_rays_to_the_walls():
    from kdiff.viz import animation

    cfg = kdiff.preset("paper", "long")
    sc = make_scenario((100.0, 300.0, math.pi), (400, 300), [], arena_mm=ARENA)
    origins, ends, hit = animation.ray_segments(
        cfg, sc, np.array([[100.0, 300.0, math.pi]])
    )
    # The 300 mm front ray meets the left wall 100 mm ahead; the 50 mm side
    # rays see nothing.
    np.testing.assert_allclose(ends[0, 1], (0.0, 300.0), atol=1e-4)
    assert hit[0].tolist() == [False, True, False]
