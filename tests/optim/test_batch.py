"""Runs batched over seeds and problems (kdiff.optim.batch) at toy size: each
run of the batch is the driver's run alone, one checkpoint resumes the batch
bit for bit and refuses another, a second batch of the same shapes compiles
nothing, and 1 and 4 devices give the same runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from helpers import crash_after_saves, toy_problem

import kdiff
from kdiff.model.controllers import Conclusions
from kdiff.optim import batch, run, run_batch
from kdiff.optim.evolution import cma_es, guided_es
from kdiff.optim.full_horizon import cosine_adam, full_horizon
from kdiff.optim.genetic import default_ga_params, genetic
from kdiff.optim.gradient_ga import gradient_ga
from kdiff.optim.k_adam import k_adam
from kdiff.optim.memetic import memetic
from kdiff.optim.online import online
from kdiff.optim.warm_start import warm_start
from kdiff.studies import protocol

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PARAMS = default_ga_params(population_size=8)
STEPS = 3


def scenarios():
    _, sc = toy_problem()
    other = kdiff.make_scenario((0.0, 0.0), (70.0, 80.0), [(30.0, 45.0)])
    return [sc, other, sc]


def x0():
    cfg, _ = toy_problem()
    return Conclusions.of(cfg.controller, avoid=True, goal=False)


def build(name: str, cfg, sc):
    """One factory's optimiser for the toy configuration on ``sc``."""
    if name == "ga":
        return genetic(cfg, sc, PARAMS)
    if name == "full_horizon":
        return full_horizon(cfg, sc, optimizer=cosine_adam(5.0, STEPS))
    if name == "k_adam":
        return k_adam(cfg, sc, num_steps=STEPS, num_starts=2, num_samples=2)
    if name == "k_adam_vmap":
        return k_adam(cfg, sc, num_steps=STEPS, num_starts=2, num_samples=2, fast=False)
    if name == "memetic":
        return memetic(cfg, sc, x0(), ga_params=PARAMS, num_refined=1, num_samples=2)
    if name == "gradient_ga":
        return gradient_ga(cfg, sc, x0(), ga_params=PARAMS)
    if name == "warm_start":
        first = full_horizon(cfg, sc, optimizer=cosine_adam(5.0, 1))
        return warm_start(first, gradient_ga(cfg, sc, x0(), ga_params=PARAMS), 1)
    if name == "online":
        return online(cfg, sc, eps_grid=(0.0, 0.02), episodes=2)
    if name == "cma_es":
        return cma_es(cfg, sc, x0(), population_size=4)
    if name == "guided_es":
        return guided_es(cfg, sc, x0(), population_size=4)
    raise KeyError(name)


# Tolerance of a batched run against the run alone, relative to each leaf's
# largest magnitude (0: bit for bit). Measured at this size: 2e-6 at most
# (the gradients' rollouts, batched, round otherwise).
TOLERANCE = {
    "ga": 0,
    "full_horizon": 1e-5,
    "k_adam": 0,
    "k_adam_vmap": 0,
    "memetic": 1e-5,
    "gradient_ga": 1e-5,
    "warm_start": 1e-5,
    "online": 0,
    "cma_es": 1e-5,
    "guided_es": 1e-5,
}
# CMA-ES is compared over its first two steps only. Batched, its update
# rounds otherwise (5e-8 of the mean after two steps, measured), and its
# covariance is then still nearly isotropic: most of its 72 eigenvalues are
# equal, so the eigenbasis it samples through (eigh of that covariance) turns
# freely under such a rounding, and the third step's samples differ (the mean
# by 16% of its size at this toy size). The same distribution, other draws.
STEPS_OF = {"cma_es": 2}


def assert_same_run(alone, batched, rtol: float):
    assert batched.best_cost == pytest.approx(alone.best_cost, rel=rtol, abs=0)
    trees = [(r.history, r.state, r.best) for r in (alone, batched)]
    for a, b in zip(*map(jax.tree.leaves, trees), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if rtol == 0 or not np.issubdtype(a.dtype, np.floating):
            np.testing.assert_array_equal(a, b)
        else:
            finite = np.abs(a[np.isfinite(a)])
            scale = float(finite.max()) if finite.size else 0.0
            np.testing.assert_allclose(a, b, rtol=0, atol=rtol * scale)


def batch_and_alone(name: str, **kwargs):
    cfg, _ = toy_problem()
    opts = [build(name, cfg, sc) for sc in scenarios()]
    keys = [jax.random.key(i) for i in range(len(opts))]
    steps = STEPS_OF.get(name, STEPS)
    batched = run_batch(opts, keys, x0(), steps, **kwargs)
    alone = [run(o, k, x0(), steps) for o, k in zip(opts, keys, strict=True)]
    return alone, batched


@pytest.mark.parametrize("name", sorted(TOLERANCE))
def test_each_run_of_a_batch_is_the_run_alone(name):
    alone, batched = batch_and_alone(name)
    for a, b in zip(alone, batched, strict=True):
        assert_same_run(a, b, TOLERANCE[name])


def test_one_optimiser_for_every_seed_needs_no_partial_init():
    cfg, sc = toy_problem()
    ga = genetic(cfg, sc, PARAMS)
    opt = ga._replace(init=lambda key, x: ga.init(key, x))
    keys = [jax.random.key(3), jax.random.key(4)]
    batched = run_batch(opt, keys, x0(), 2)
    for key, b in zip(keys, batched, strict=True):
        assert_same_run(run(opt, key, x0(), 2), b, 0)


def test_optimisers_of_other_kernels_or_closures_are_refused():
    cfg, sc = toy_problem()
    ga = genetic(cfg, sc, PARAMS)
    closure = ga._replace(init=lambda key, x: ga.init(key, x))
    with pytest.raises(ValueError, match="Partial"):
        run_batch([ga, closure], [jax.random.key(0)] * 2, x0(), 1)
    other = genetic(cfg, sc, default_ga_params(population_size=6))
    with pytest.raises(ValueError, match="settings"):
        run_batch([ga, other], [jax.random.key(0)] * 2, x0(), 1)
    with pytest.raises(ValueError, match="one per run"):
        run_batch([ga, ga], [jax.random.key(0)] * 3, x0(), 1)


def test_on_step_sees_every_run_s_row():
    cfg, sc = toy_problem()
    rows = []
    res = run_batch(
        genetic(cfg, sc, PARAMS),
        [jax.random.key(0), jax.random.key(1)],
        x0(),
        2,
        on_step=lambda i, info: rows.append((i, np.asarray(info.best_cost))),
    )
    assert [i for i, _ in rows] == [0, 1]
    assert rows[-1][1].shape == (2,)
    np.testing.assert_array_equal(rows[-1][1], [r.best_cost for r in res])


def test_a_resumed_batch_is_the_uninterrupted_one_and_another_is_refused(
    tmp_path, monkeypatch
):
    cfg, _ = toy_problem()
    opts = [build("gradient_ga", cfg, sc) for sc in scenarios()]
    keys = [jax.random.key(i) for i in range(len(opts))]
    plain = run_batch(opts, keys, x0(), 4)
    path = tmp_path / "batch.ckpt"
    with crash_after_saves(monkeypatch):
        run_batch(opts, keys, x0(), 4, checkpoint_path=path, checkpoint_every=2)
    resumed = run_batch(opts, keys, x0(), 4, checkpoint_path=path, checkpoint_every=2)
    for a, b in zip(plain, resumed, strict=True):
        assert_same_run(a, b, 0)
    other_keys = keys[:1] + [jax.random.key(9)] + keys[2:]
    with pytest.raises(ValueError, match="run 1: its key differs"):
        run_batch(opts, other_keys, x0(), 4, checkpoint_path=path)
    with pytest.raises(ValueError, match="number of runs differs"):
        run_batch(opts[:2], keys[:2], x0(), 4, checkpoint_path=path)
    single = tmp_path / "single.ckpt"
    run(opts[0], keys[0], x0(), 1, checkpoint_path=single)
    with pytest.raises(ValueError, match="not a batch checkpoint"):
        run_batch(opts, keys, x0(), 4, checkpoint_path=single)


@pytest.mark.parametrize("name", ["ga", "full_horizon"])
def test_a_second_batch_of_other_problems_and_seeds_compiles_nothing(name):
    cfg, _ = toy_problem()
    compiles = []

    def count(event, _duration, **_kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        sc = scenarios()
        run_batch([build(name, cfg, s) for s in sc], [jax.random.key(0)] * 3, x0(), 2)
        first = len(compiles)
        others = [
            kdiff.make_scenario((0.0, 0.0), (50.0 + 10 * i, 90.0), [(25.0, 40.0 + i)])
            for i in range(3)
        ]
        keys = [jax.random.key(10 + i) for i in range(3)]
        run_batch([build(name, cfg, s) for s in others], keys, x0(), 2)
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    # (The first batch may compile nothing either: an earlier test compiled it.)
    assert len(compiles) == first


DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    sys.path.insert(0, "tests")
    sys.path.insert(0, "tests/optim")
    import jax
    import test_batch as t
    out = {"device_count": jax.device_count()}
    cfg, _ = t.toy_problem()
    for name in json.loads(sys.argv[1]):
        opts = [t.build(name, cfg, sc) for sc in t.scenarios()]
        keys = [jax.random.key(i) for i in range(len(opts))]
        res = t.run_batch(opts, keys, t.x0(), t.STEPS)
        out[name] = [[r.history["best_cost"].tolist(), r.best_cost] for r in res]
    print(json.dumps(out))
    """
)


def test_four_devices_give_the_runs_of_one(tmp_path):
    names = ["ga", "full_horizon"]
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", DEVICE_SCRIPT, json.dumps(names)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["device_count"] == 4
    cfg, _ = toy_problem()
    for name in names:
        opts = [build(name, cfg, sc) for sc in scenarios()]
        keys = [jax.random.key(i) for i in range(len(opts))]
        res = run_batch(opts, keys, x0(), STEPS)
        for (history, best), r in zip(got[name], res, strict=True):
            rtol = TOLERANCE[name]
            np.testing.assert_allclose(history, r.history["best_cost"], rtol=rtol)
            assert best == pytest.approx(r.best_cost, rel=rtol, abs=0)


def test_batched_seeds_are_the_seeds_one_by_one_with_the_batch_s_time_shared():
    cfg, sc = toy_problem()
    opt = genetic(cfg, sc, PARAMS)
    keys = [jax.random.key(1), jax.random.key(2)]
    ticks = iter(np.arange(0.0, 1000.0, 0.5))  # every clock() call: +0.5 s
    batched = protocol.run_seeds(
        opt, keys, x0(), 3, clock=lambda: float(next(ticks)), batched=True
    )
    alone = protocol.run_seeds(opt, keys, x0(), 3)
    np.testing.assert_array_equal(
        batched.history["best_cost"], alone.history["best_cost"]
    )
    np.testing.assert_array_equal(
        batched.history["robot_steps"], alone.history["robot_steps"]
    )
    assert batched.robot_steps == alone.robot_steps
    # One clock() at the start, one as each step ends, shared by 2 seeds.
    expected = np.tile(0.5 * np.arange(1, 4) / 2, (2, 1))
    np.testing.assert_array_equal(batched.history["wall_s"], expected)


def test_batched_problems_are_each_problem_s_seeds_alone_with_the_work_recorded():
    cfg, _ = toy_problem()
    scs = scenarios()[:2]
    opts = [genetic(cfg, sc, PARAMS) for sc in scs]
    keys = [[jax.random.key(1), jax.random.key(2)], [jax.random.key(3)] * 2]
    problems = [(cfg, sc) for sc in scs]
    runs = protocol.run_batched(opts, keys, x0(), 3, problems=problems)
    for opt, k, p, got in zip(opts, keys, problems, runs, strict=True):
        alone = protocol.run_seeds(opt, k, x0(), 3, problem=p)
        np.testing.assert_array_equal(
            got.history["best_cost"], alone.history["best_cost"]
        )
        assert got.robot_steps == alone.robot_steps
    work = runs[0].work
    assert work is runs[1].work and (work.runs, work.num_steps) == (4, 3)
    assert work.robot_steps == 4 * runs[0].robot_steps
    assert work.gradient_robot_steps == 0 and work.compile_s >= 0


def test_the_warm_start_s_phase_counter_enters_the_batched_step_unbatched():
    # Batched, the phase's lax.cond would become a select running both phases.
    cfg, _ = toy_problem()
    opts = [build("warm_start", cfg, sc) for sc in scenarios()]
    keys = jax.numpy.stack([jax.random.key(i) for i in range(len(opts))])
    init_keys, run_keys = batch._split_keys(keys)
    state = jax.vmap(opts[0].init, in_axes=(0, None))(init_keys, x0())
    stacked = batch._Stacked([o.step for o in opts], "step")
    sharding = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.array(jax.devices()), ("runs",)),
        jax.sharding.PartitionSpec("runs"),
    )
    leaves = stacked.leaves(range(len(opts)), sharding)
    fn, _ = batch._step_fn(opts[0], stacked, leaves, run_keys, state, len(opts))
    paths = [
        jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(state)
    ]
    assert [paths[i] for i in fn.args[3]] == [".taken"]
