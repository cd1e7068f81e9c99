"""The batch-minor kernel (kdiff.sim.kernel) agrees with the reference rollout.

The oracle is ``jax.vmap(kdiff.sim.rollout)``, reached through the entry
points with ``fast=False``. The kernel reorders float sums in the rule base
(module docstring of kdiff.sim.kernel), so agreement is to rounding: in float64
every metric within a relative 1e-9 and every discrete field equal; in float32
over a short horizon, within ``F32_ULPS`` ulps of the metric's magnitude.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import sim
from kdiff.model.controllers import Conclusions
from kdiff.sim import kernel as batched
from kdiff.world.sampler import random_scenarios
from kdiff.world.scenario import make_scenario, stack

ALL_CASES = [
    (name, sensor, gate)
    for name in ("paper", "khepera")
    for sensor in ("short", "long")
    for gate in ("hard", "smooth", "straight_through")
]
# Each preset, sensor and gate at least once (a pairwise cover: the suite runs
# on 2 shared cores, and each case compiles two rollouts).
CASES = [
    ("paper", "short", "hard"),
    ("paper", "long", "smooth"),
    ("khepera", "short", "smooth"),
    ("khepera", "long", "hard"),
]
F32_CASES = [("paper", "short", "hard"), ("khepera", "long", "smooth")]
F32_ULPS = 4096


def _scenarios(name: str, num: int, seed: int = 0):
    radius = kdiff.config.KHEPERA_RADIUS_MM if name == "khepera" else 0.0
    rand = random_scenarios(
        jax.random.key(seed), num, num_obstacles=(1, 3), robot_radius_mm=radius
    )
    pad = 3
    edges = [
        # Heading exactly at the target, box straight ahead.
        make_scenario((0.0, 0.0), (300.0, 0.0), [(150.0, 0.0)]),
        # Start at the goal tolerance's edge: reached at step 0.
        make_scenario((0.0, 0.0), (1.0, 0.0), [(200.0, 200.0)]),
        # No obstacle in any slot (padding only).
        make_scenario((0.0, 0.0, 1.0), (-200.0, 150.0), num_slots=1),
    ]
    edges = [
        dataclasses.replace(
            e,
            centers=jnp.pad(e.centers, ((0, pad - e.centers.shape[0]), (0, 0))),
            sides=jnp.pad(e.sides, (0, pad - e.sides.shape[0])),
        )
        for e in edges
    ]
    edge = stack(edges)
    return jax.tree_util.tree_map(
        lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), rand, edge
    )


def _assert_metrics_agree(fast, ref, rtol=None, ulps=None, atol=None):
    for field in sim.Metrics._fields:
        a, b = np.asarray(getattr(fast, field)), np.asarray(getattr(ref, field))
        if a.dtype.kind in "bi":
            np.testing.assert_array_equal(a, b, err_msg=field)
            continue
        np.testing.assert_array_equal(np.isinf(a), np.isinf(b), err_msg=field)
        fin = np.isfinite(b)
        if atol is not None:
            np.testing.assert_allclose(a[fin], b[fin], atol=atol, err_msg=field)
        elif rtol is not None:
            np.testing.assert_allclose(
                a[fin], b[fin], rtol=rtol, atol=1e-9, err_msg=field
            )
        else:
            bound = ulps * np.finfo(a.dtype).eps * np.maximum(np.abs(b[fin]), 1.0)
            assert np.all(np.abs(a[fin] - b[fin]) <= bound), field


@pytest.mark.parametrize("name,sensor,gate", ALL_CASES)
def test_fast_kernel_is_used_for_the_presets(name, sensor, gate):
    assert batched.supports(kdiff.preset(name, sensor, gate=gate))


@pytest.mark.parametrize("name,sensor,gate", CASES)
@pytest.mark.slow
def test_fast_rollouts_equal_reference_in_float64(name, sensor, gate, x64):
    cfg = kdiff.preset(name, sensor, gate=gate, max_steps=100)
    sc = _scenarios(name, 8)
    fast_traj, fast = sim.rollout_batch(cfg, sc, fast=True)
    ref_traj, ref = sim.rollout_batch(cfg, sc, fast=False)
    _assert_metrics_agree(fast, ref, rtol=1e-9)
    for field in sim.Trajectory._fields:
        a, b = getattr(fast_traj, field), getattr(ref_traj, field)
        assert a.shape == b.shape, field
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=field)


@pytest.mark.slow
def test_fast_event_options_equal_reference_in_float64(x64):
    # The straight-through gate and the time of impact at arrival
    # (kdiff.model.controllers, kdiff.sim): values and gradients.
    cfg = kdiff.preset("khepera", "short", gate="straight_through", max_steps=120)
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, time_of_impact=True)
    )
    assert batched.supports(cfg)
    # One obstacle slot: the options live in the switch and the arrival, and
    # each slot multiplies the 18 rays' backward pass the test compiles twice.
    rand = random_scenarios(
        jax.random.key(2),
        5,
        num_obstacles=(1, 1),
        robot_radius_mm=kdiff.config.KHEPERA_RADIUS_MM,
    )
    # A short run past a box on the left: the side sensors see it, then the
    # robot arrives (random tasks are too long to arrive within 120 steps).
    near = make_scenario((0.0, 0.0), (120.0, 0.0), [(60.0, 75.0)])
    sc = stack(
        [jax.tree_util.tree_map(lambda x, i=i: x[i], rand) for i in range(5)] + [near]
    )
    ref_traj, ref = sim.rollout_batch(cfg, sc, fast=False)
    _assert_metrics_agree(sim.metrics_batch(cfg, sc, fast=True), ref, rtol=1e-9)
    # Both events happen: an arrival, and the avoidance controller acting.
    assert np.any(ref.reached)
    assert np.any((ref_traj.avoid_weight > 0) & ref_traj.valid)

    def loss(avoid, fast):
        m = sim.metrics_batch(cfg, sc, Conclusions(avoid=avoid[None]), fast=fast)
        return jnp.mean(m.path_length_mm + m.final_distance_mm)

    base = cfg.controller.avoid.conclusions
    g_fast = jax.jit(jax.grad(loss), static_argnums=1)(base, True)
    g_ref = jax.jit(jax.grad(loss), static_argnums=1)(base, False)
    assert np.any(g_ref != 0)
    np.testing.assert_allclose(g_fast, g_ref, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("name,sensor,gate", F32_CASES)
def test_fast_metrics_are_within_ulps_of_reference_in_float32(name, sensor, gate):
    cfg = kdiff.preset(name, sensor, gate=gate, max_steps=60)
    sc = _scenarios(name, 8, seed=1)
    fast = sim.metrics_batch(cfg, sc, fast=True)
    ref = sim.metrics_batch(cfg, sc, fast=False)
    _assert_metrics_agree(fast, ref, ulps=F32_ULPS)


def test_a_ray_grazing_a_face_reads_the_same(x64):
    # Along the face the reading is decided by the slab test's ties; over a
    # few steps (before rounding turns the robot off the face) it must agree.
    cfg = kdiff.preset("paper", "long", max_steps=3)
    radius = cfg.robot.radius_mm
    sc = stack(
        [
            make_scenario((0.0, 0.0, 0.0), (300.0, 0.0), [(100.0, 25.0 + radius)]),
            make_scenario((0.0, 0.0, 0.0), (300.0, 0.0), [(100.0, -25.0 - radius)]),
        ]
    )
    fast_traj, fast_m = sim.rollout_batch(cfg, sc, fast=True)
    ref_traj, ref_m = sim.rollout_batch(cfg, sc, fast=False)
    assert np.any(ref_traj.readings < 300.0)
    np.testing.assert_allclose(fast_traj.readings, ref_traj.readings, rtol=1e-12)
    _assert_metrics_agree(fast_m, ref_m, rtol=1e-9)


@pytest.mark.slow
def test_a_population_of_conclusions_runs_on_every_scenario(x64):
    cfg = kdiff.preset("paper", "long", max_steps=50)
    sc = _scenarios("paper", 2)
    base = cfg.controller.avoid.conclusions
    pop = base[None] * jnp.array([1.0, 0.7, 1.3])[:, None, None]
    goal = (
        cfg.controller.goal.conclusions[None]
        * jnp.array([1.0, 1.2, 0.8])[:, None, None]
    )
    both = Conclusions(avoid=pop, goal=goal)
    fast = sim.metrics_batch(cfg, sc, both, fast=True)
    ref = sim.metrics_batch(cfg, sc, both, fast=False)
    assert fast.path_length_mm.shape == (3, sc.start.shape[0])
    _assert_metrics_agree(fast, ref, rtol=1e-9)
    fast = sim.metrics_batch(cfg, sc, Conclusions(avoid=pop), fast=True)
    own = sim.metrics_batch(cfg, sc)
    np.testing.assert_allclose(fast.path_length_mm[0], own.path_length_mm, rtol=1e-12)


@pytest.mark.parametrize("gate", ["hard", "smooth"])
@pytest.mark.slow
def test_fast_gradients_equal_reference_gradients(gate, x64):
    cfg = kdiff.preset("paper", "long", gate=gate, max_steps=40)
    sc = _scenarios("paper", 2)

    def loss(avoid, fast):
        m = sim.metrics_batch(cfg, sc, Conclusions(avoid=avoid[None]), fast=fast)
        return jnp.mean(m.path_length_mm + m.final_distance_mm)

    base = cfg.controller.avoid.conclusions
    g_fast = jax.jit(jax.grad(loss), static_argnums=1)(base, True)
    g_ref = jax.jit(jax.grad(loss), static_argnums=1)(base, False)
    assert np.all(np.isfinite(g_fast))
    assert np.any(g_ref != 0)
    np.testing.assert_allclose(g_fast, g_ref, rtol=1e-7, atol=1e-10)


@pytest.mark.slow
def test_one_set_of_conclusions_runs_as_the_kernels_shared_tables(x64):
    # A population of one takes the kernel's (rules, outputs) tables, whose
    # reverse rule sums the table's cotangent over the batch every step; the
    # same set repeated per robot takes the (rules, outputs, B) path.
    cfg = kdiff.preset("paper", "long", max_steps=40)
    sc = _scenarios("paper", 3)  # 3 random and 3 edge cases
    batch = sc.start.shape[0]
    ctrl = cfg.controller
    tables = (ctrl.avoid.conclusions * 1.1, ctrl.goal.conclusions * 0.9)

    def loss(tables, shared):
        avoid, goal = tables
        if not shared:  # one copy per robot
            avoid, goal = (jnp.broadcast_to(t, (batch,) + t.shape) for t in tables)
        m = batched.rollout(cfg, sc, avoid, goal=goal)[1]
        return jnp.mean(m.path_length_mm + m.final_distance_mm), m

    grad = jax.jit(jax.grad(loss, has_aux=True), static_argnums=1)
    (g_shared, m_shared), (g_robot, m_robot) = grad(tables, True), grad(tables, False)
    _assert_metrics_agree(m_shared, m_robot, rtol=1e-12)
    for a, b in zip(g_shared, g_robot, strict=True):
        assert np.any(b != 0)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    via_sim = sim.metrics_batch(
        cfg, sc, Conclusions(avoid=tables[0][None], goal=tables[1][None])
    )
    assert via_sim.path_length_mm.shape == (1, batch)
    np.testing.assert_allclose(
        via_sim.path_length_mm[0], m_shared.path_length_mm, rtol=1e-12
    )


def test_padded_size_gives_an_odd_number_of_whole_cache_lines():
    assert batched.padded_size(4096, 4) == 4112  # 256 lines -> 257
    assert batched.padded_size(4080, 4) == 4080  # 255 lines: kept
    assert batched.padded_size(4096, 8) == 4104
    assert batched.padded_size(1000, 4) == 1008  # 62.5 lines -> 63
    assert batched.padded_size(1025, 4) == 1040  # 64.06 lines -> 65
    assert batched.padded_size(batched.PAD_FROM - 1, 4) == batched.PAD_FROM - 1
    for batch in range(batched.PAD_FROM, 3000, 37):
        for itemsize in (4, 8):
            size = batched.padded_size(batch, itemsize)
            per_line = 64 // itemsize
            assert batch <= size < batch + 2 * per_line
            assert size % per_line == 0 and (size // per_line) % 2 == 1


def test_an_odd_batch_is_padded_and_returns_its_own_robots(monkeypatch):
    """1025 robots run as 1040 (a whole number of cache lines: an odd batch
    ran 3x slower). On the paper preset the metrics are the unpadded run's
    bit for bit (khepera: a few ulps on a few robots, the tail an odd
    batch ran outside the vectorised loops)."""
    cfg = kdiff.preset("paper", max_steps=40)
    sc = _scenarios("paper", 1022)  # and 3 edge cases
    assert sc.start.shape[0] == 1025
    _, m_pad = jax.jit(lambda c, s: batched.rollout(c, s))(cfg, sc)
    monkeypatch.setattr(batched, "PAD_FROM", 10**9)
    _, m_plain = jax.jit(lambda c, s: batched.rollout(c, s))(cfg, sc)
    assert m_pad.path_length_mm.shape == (1025,)
    for a, b in zip(m_pad, m_plain, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_a_padded_batch_returns_what_the_unpadded_one_does(x64, monkeypatch):
    cfg = kdiff.preset("paper", "long", max_steps=30)
    batch = batched.PAD_FROM  # 32 lines of float64: padded to 33
    assert batched.padded_size(batch, 8) > batch
    sc = _scenarios("paper", batch - 3)
    avoid = cfg.controller.avoid.conclusions * (
        1.0 + 0.1 * jax.random.uniform(jax.random.key(1), (batch, 27, 2))
    )

    def run(avoid, goal_scale):
        goal = cfg.controller.goal.conclusions * goal_scale
        traj, m = batched.rollout(cfg, sc, avoid, goal=goal, record=True)
        return jnp.mean(m.path_length_mm + m.final_distance_mm), (traj, m)

    grad = jax.grad(run, argnums=(0, 1), has_aux=True)
    g_pad, (traj_pad, m_pad) = jax.jit(grad)(avoid, 1.0)
    monkeypatch.setattr(batched, "PAD_FROM", 10**9)
    g_plain, (traj_plain, m_plain) = jax.jit(grad)(avoid, 1.0)
    assert m_pad.path_length_mm.shape == (batch,)
    assert traj_pad.poses.shape == traj_plain.poses.shape
    _assert_metrics_agree(m_pad, m_plain, rtol=1e-12)
    np.testing.assert_allclose(traj_pad.poses, traj_plain.poses, rtol=1e-12, atol=1e-9)
    for a, b in zip(g_pad, g_plain, strict=True):
        assert np.any(b != 0)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)


def test_unsupported_options_fall_back_to_the_reference():
    cfg = kdiff.preset("paper", integrator="arc", max_steps=10)
    assert not batched.supports(cfg)
    sc = _scenarios("paper", 2)
    auto = sim.metrics_batch(cfg, sc)
    ref = jax.jit(jax.vmap(sim.metrics_only, in_axes=(None, 0)))(cfg, sc)
    np.testing.assert_array_equal(auto.path_length_mm, ref.path_length_mm)
    with pytest.raises(ValueError, match="supports"):
        sim.metrics_batch(cfg, sc, fast=True)


def test_an_unknown_option_field_disables_the_fast_kernel():
    cfg = kdiff.preset("paper")

    @dataclasses.dataclass(frozen=True)
    class NewSim(type(cfg.sim)):
        arrival: str = "sampled"

    new = dataclasses.replace(cfg, sim=NewSim(**dataclasses.asdict(cfg.sim)))
    assert not batched.supports(new)


def test_batch_entry_points_reject_unbatched_scenarios_and_bad_conclusions():
    cfg = kdiff.preset("paper", max_steps=5)
    one = make_scenario((0.0, 0.0), (100.0, 0.0))
    with pytest.raises(ValueError, match="scenarios.start"):
        sim.metrics_batch(cfg, one)
    sc = stack([one, one])
    with pytest.raises(ValueError, match="conclusions"):
        sim.metrics_batch(cfg, sc, jnp.zeros((27, 2)))
    with pytest.raises(ValueError, match="conclusions.avoid"):
        sim.metrics_batch(cfg, sc, Conclusions(avoid=jnp.zeros((27, 2))))


def _four():
    return random_scenarios(jax.random.key(0), 4)


BAD_BATCHES = {
    "target (4, 3)": (
        lambda b: dict(target=jnp.zeros((4, 3))),
        r"target must .*\(4, 3\)",
    ),
    "target (1, 2)": (
        lambda b: dict(target=b.target[:1]),
        r"target must .*batch of 4.*got \(1, 2\)",
    ),
    "int32 target": (
        lambda b: dict(target=b.target.astype(jnp.int32)),
        "target.*int32",
    ),
    "list target": (lambda b: dict(target=[[0.0, 0.0]] * 4), "target.*got list"),
    "3 sides": (lambda b: dict(sides=b.sides[:3]), r"sides must .*got \(3, 3\)"),
    "NaN start": (
        lambda b: dict(start=b.start.at[2, 0].set(jnp.nan)),
        r"start\[2, 0\]",
    ),
    "inf centre": (lambda b: dict(centers=b.centers.at[1].set(jnp.inf)), "centers"),
    "far target": (
        lambda b: dict(target=b.target.at[1, 1].set(1e9)),
        r"target\[1, 1\]",
    ),
    "huge heading": (lambda b: dict(start=b.start.at[0, 2].set(1e5)), r"start\[0, 2\]"),
    "negative side": (lambda b: dict(sides=b.sides.at[0, 0].set(-1.0)), "sides"),
    "rect heights": (lambda b: dict(heights=b.sides[:2]), "heights"),
}


@pytest.mark.parametrize("case", sorted(BAD_BATCHES))
@pytest.mark.parametrize(
    "entry", ["metrics_batch", "rollout_batch", "rollout_pairs", "kernel.rollout"]
)
def test_every_batched_entry_point_names_the_bad_field_of_its_batch(entry, case):
    cfg = kdiff.preset("paper", max_steps=3)
    change, pattern = BAD_BATCHES[case]
    b = _four()
    bad = dataclasses.replace(b, **change(b))
    args = (
        (Conclusions(avoid=jnp.zeros((4, 27, 2))),) if entry == "rollout_pairs" else ()
    )
    with pytest.raises(ValueError, match=f"^scenarios.{pattern}"):
        (batched.rollout if entry == "kernel.rollout" else getattr(sim, entry))(
            cfg, bad, *args
        )


def test_a_population_of_the_wrong_dtype_is_refused_and_nan_values_are_not():
    cfg = kdiff.preset("paper", max_steps=3)
    b = _four()
    with pytest.raises(ValueError, match="conclusions.avoid must be a floating"):
        sim.metrics_batch(cfg, b, Conclusions(avoid=jnp.zeros((2, 27, 2), jnp.int32)))
    nan = Conclusions(avoid=jnp.full((1, 27, 2), jnp.nan))
    assert sim.metrics_batch(cfg, b, nan).path_length_mm.shape == (1, 4)


def test_traced_batches_keep_their_contract_shapes_checked_values_not():
    cfg = kdiff.preset("paper", max_steps=3)
    b = _four()
    nan = dataclasses.replace(b, start=b.start.at[2, 0].set(jnp.nan))
    lengths = jax.jit(lambda s: sim.metrics_batch(cfg, s).path_length_mm)(nan)
    assert np.isnan(lengths[2]) and np.all(np.isfinite(np.delete(lengths, 2)))
    short = dataclasses.replace(b, target=b.target[:1])
    with pytest.raises(ValueError, match="scenarios.target"):
        jax.jit(lambda s: sim.metrics_batch(cfg, s).path_length_mm)(short)


# approx_math (kdiff.sim.fastmath's polynomials) is opt-in: over this horizon every
# discrete outcome is the reference's and every metric is within this many mm
# (or s, mm/s) of it. The polynomials err by < 5e-7 rad a call; the measured
# deviation over 60 steps is far below the bound, which leaves room for a
# slab-test tie turned the other way.
APPROX_ATOL = 1e-2


@pytest.mark.parametrize("name,sensor,gate", F32_CASES)
def test_approx_math_metrics_are_within_a_stated_bound_of_the_reference(
    name, sensor, gate
):
    cfg = kdiff.preset(name, sensor, gate=gate, max_steps=60)
    sc = _scenarios(name, 8, seed=1)
    fast = sim.metrics_batch(cfg, sc, fast=True, approx_math=True)
    ref = sim.metrics_batch(cfg, sc, fast=False)
    _assert_metrics_agree(fast, ref, atol=APPROX_ATOL)
    exact = sim.metrics_batch(cfg, sc, fast=True)
    assert np.any(fast.path_length_mm != exact.path_length_mm)


@pytest.mark.slow
def test_approx_math_gradients_agree_with_the_reference():
    cfg = kdiff.preset("paper", "long", max_steps=40)
    sc = _scenarios("paper", 2)

    def loss(avoid, fast, approx):
        conclusions = Conclusions(avoid=avoid[None])
        m = sim.metrics_batch(cfg, sc, conclusions, fast=fast, approx_math=approx)
        return jnp.mean(m.path_length_mm + m.final_distance_mm)

    base = cfg.controller.avoid.conclusions
    grad = jax.jit(jax.grad(loss), static_argnums=(1, 2))
    g_approx, g_ref = grad(base, True, True), grad(base, False, False)
    assert np.all(np.isfinite(g_approx)) and np.any(g_ref != 0)
    scale = np.max(np.abs(g_ref))
    np.testing.assert_allclose(g_approx, g_ref, rtol=1e-3, atol=1e-3 * scale)


def test_approx_math_needs_the_fast_kernel():
    cfg = kdiff.preset("paper", max_steps=5)
    sc = _scenarios("paper", 2)
    with pytest.raises(ValueError, match="approx_math"):
        sim.metrics_batch(cfg, sc, fast=False, approx_math=True)
    arc = kdiff.preset("paper", integrator="arc", max_steps=5)
    np.testing.assert_array_equal(
        sim.metrics_batch(arc, sc, approx_math=True).path_length_mm,
        sim.metrics_batch(arc, sc).path_length_mm,
    )


@pytest.mark.slow
def test_ray_hit_jvp_rule_equals_autodiff_of_the_slab_test(x64):
    # kdiff.sim.kernel_geometry.ray_hit's custom JVP against plain autodiff of
    # the same min/max chain, for the ray and for the boxes, on random rays
    # (hits, misses, origins inside a box).
    from kdiff.sim import kernel_geometry as geo

    n = 64
    k1, k2, k3 = jax.random.split(jax.random.key(7), 3)
    sc = random_scenarios(k1, n, num_obstacles=(1, 3))
    origin = jax.random.uniform(k2, (2, n), minval=-50.0, maxval=400.0)
    angle = jax.random.uniform(k3, (n,), minval=-np.pi, maxval=np.pi)

    def reading(centers, origin, angle, plain):
        scene = geo.scene(dataclasses.replace(sc, centers=centers))
        args = (scene, origin[0], origin[1], jnp.cos(angle), jnp.sin(angle))
        hit = geo._slab_hits(*args)[0] if plain else geo.ray_hit(*args)
        return jnp.sum(jnp.where(jnp.isfinite(hit), hit, 0.0))

    grads = [
        jax.grad(reading, argnums=(0, 1, 2))(sc.centers, origin, angle, plain)
        for plain in (False, True)
    ]
    values = [reading(sc.centers, origin, angle, p) for p in (False, True)]
    assert values[0] == values[1]
    for ours, plain in zip(*grads, strict=True):
        assert np.any(plain != 0)
        np.testing.assert_allclose(ours, plain, rtol=1e-12, atol=1e-12)
