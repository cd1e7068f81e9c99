"""The optimiser driver: history, bit-identical resume, checkpoints that know
their run, refused corrupt files, validated counts, NaN debugging."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import crash_after_saves

from kdiff.io import checkpoint
from kdiff.model.controllers import Conclusions
from kdiff.optim import Optimizer, StepInfo, driver, run


class _SearchState(NamedTuple):
    x: Conclusions
    best_x: Conclusions
    best_cost: jax.Array  # shape=()
    robot_steps: jax.Array  # shape=()


def _random_search(target: float, scale: float = 0.5, nan_at: int = -1) -> Optimizer:
    """A toy optimiser: Gaussian steps on sum((x - target)^2), keeping the best."""

    def cost(c):
        return sum(jnp.sum((leaf - target) ** 2) for leaf in jax.tree.leaves(c))

    def init(key, x0):
        return _SearchState(x0, x0, cost(x0), jnp.asarray(0.0))

    def step(key, state):
        noise = jax.tree.map(
            lambda leaf: scale * jax.random.normal(key, leaf.shape), state.x
        )
        candidate = jax.tree.map(jnp.add, state.x, noise)
        c = cost(candidate)
        better = c < state.best_cost
        best_x = jax.tree.map(
            lambda a, b: jnp.where(better, a, b), candidate, state.best_x
        )
        new = _SearchState(
            best_x, best_x, jnp.minimum(c, state.best_cost), state.robot_steps + 10
        )
        info = StepInfo(c, new.best_cost, new.robot_steps, new.robot_steps == nan_at)
        return new, info

    return Optimizer(
        init,
        step,
        lambda s: (s.best_x, s.best_cost),
        "random_search",
        {"target": target, "scale": scale},
    )


X0 = Conclusions(avoid=jnp.zeros((3, 2)))
KEY = jax.random.key(3)


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_run_records_one_history_row_per_step_and_improves():
    res = run(_random_search(1.0), KEY, X0, 12)
    assert set(res.history) == {
        "cost",
        "best_cost",
        "robot_steps",
        "nan_gradient",
        "gradient_robot_steps",
        "uncounted_robot_steps",
    }
    assert all(v.shape == (12,) for v in res.history.values())
    # A derivative-free step leaves the gradient counts at their default, 0.
    assert not res.history["gradient_robot_steps"].any()
    assert not res.history["uncounted_robot_steps"].any()
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    assert res.best_cost < 6.0 and res.best_cost == res.history["best_cost"][-1]
    assert res.robot_steps == 120
    assert isinstance(res.best, Conclusions) and res.best.goal is None


def test_resumed_run_is_bit_identical_to_an_uninterrupted_one(tmp_path, monkeypatch):
    opt = _random_search(1.0)
    path = tmp_path / "run.ckpt"
    plain = run(opt, KEY, X0, 10)
    with crash_after_saves(monkeypatch, 2):
        run(opt, KEY, X0, 10, checkpoint_path=path, checkpoint_every=3)
    assert checkpoint.read_metadata(path)["done"] == 6
    resumed = run(opt, KEY, X0, 10, checkpoint_path=path, checkpoint_every=3)
    _same(plain.history, resumed.history)
    _same(plain.state, resumed.state)
    assert plain.best_cost == resumed.best_cost


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (
            {"opt": _random_search(1.0, scale=0.25)},
            "settings differs (scale: checkpoint 0.5",
        ),
        ({"key": jax.random.key(4)}, "key"),
        ({"num_steps": 8}, "num_steps differs (checkpoint 5, this run 8)"),
        ({"x0": Conclusions(avoid=jnp.ones((3, 2)))}, "x0"),
        ({"problem": {"target": jnp.asarray([350.0, 400.0])}}, "problem"),
    ],
)
def test_checkpoint_of_another_run_is_refused_naming_what_differs(
    tmp_path, change, named
):
    path = tmp_path / "run.ckpt"
    args = {
        "opt": _random_search(1.0),
        "key": KEY,
        "x0": X0,
        "num_steps": 5,
        "problem": {"target": jnp.asarray([300.0, 400.0])},
    }
    run(**args, checkpoint_path=path)
    args |= change
    with pytest.raises(ValueError, match="another run") as error:
        run(**args, checkpoint_path=path)
    assert named in str(error.value)


@pytest.mark.parametrize(
    "damage", ["empty", "garbage", "truncated_half", "truncated_tail"]
)
def test_corrupt_checkpoint_is_refused_by_name_and_never_suggests_pickle(
    tmp_path, damage
):
    path = tmp_path / "run.ckpt"
    opt = _random_search(1.0)
    run(opt, KEY, X0, 4, checkpoint_path=path)
    data = path.read_bytes()
    damaged = {
        "empty": b"",
        "garbage": b"\x80\x04garbage that is no archive" * 10,
        "truncated_half": data[: len(data) // 2],
        "truncated_tail": data[:-30],
    }[damage]
    path.write_bytes(damaged)
    with pytest.raises(ValueError) as error:
        run(opt, KEY, X0, 4, checkpoint_path=path)
    message = str(error.value)
    assert str(path) in message and "pickle" not in message.lower()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"checkpoint_every": 0}, "checkpoint_every"),
        ({"checkpoint_every": 2.5}, "checkpoint_every"),
        ({"num_steps": -1}, "num_steps"),
        ({"num_steps": True}, "num_steps"),
    ],
)
def test_bad_counts_are_rejected_naming_the_field(kwargs, field):
    args = {"num_steps": 3} | kwargs
    with pytest.raises(ValueError, match=field):
        run(_random_search(1.0), KEY, X0, **args)


def test_nan_gradient_steps_are_counted_and_fail_loudly_in_debug_mode(monkeypatch):
    opt = _random_search(1.0, nan_at=30)  # flags the third step
    res = run(opt, KEY, X0, 5)
    assert int(res.history["nan_gradient"].sum()) == 1
    with pytest.raises(FloatingPointError, match="step 2"):
        run(opt, KEY, X0, 5, debug_nans=True)
    monkeypatch.setenv("KDIFF_DEBUG_NANS", "1")
    with pytest.raises(FloatingPointError):
        run(opt, KEY, X0, 5)


def test_kill_during_checkpoint_write_leaves_no_temporary_behind(tmp_path):
    path = tmp_path / "big.ckpt"
    writer = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import numpy as np, sys\n"
            "from kdiff.io import checkpoint\n"
            "x = np.zeros(2_000_000)\n"
            "print('ready', flush=True)\n"
            "while True:\n"
            f"    checkpoint.save({str(path)!r}, x)\n",
        ],
        stdout=subprocess.PIPE,
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))),
    )
    assert writer.stdout.readline().strip() == b"ready"
    deadline = time.time() + 20
    while not any(p.name.startswith(".tmp-") for p in tmp_path.iterdir()):
        assert time.time() < deadline, "the writer never started a write"
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    assert any(p.name.startswith(".tmp-") for p in tmp_path.iterdir())
    run(_random_search(1.0), KEY, X0, 2, checkpoint_path=path)
    assert [p.name for p in tmp_path.iterdir()] == ["big.ckpt"]


def test_a_step_that_jits_its_own_stages_is_called_as_it_is():
    """jit_step=False: the driver does not trace the step (a step that calls
    jitted stages from Python stays staged); the result is the same."""
    base = _random_search(1.0)

    def staged(jit_step):
        traced = []

        def step(key, state):
            traced.append(isinstance(state.best_cost, jax.core.Tracer))
            return jax.jit(base.step)(key, state)

        return base._replace(step=step, jit_step=jit_step), traced

    eager, traced = staged(False)
    assert driver.jitted_step(eager) is eager.step
    res = run(eager, KEY, X0, 3)
    assert traced[1:] == [False] * 3  # eval_shape traces it once, then eager
    _same(res.state, run(base, KEY, X0, 3).state)
    jitted, traced = staged(True)
    run(jitted, KEY, X0, 3)
    assert traced and all(traced)


GLOBAL_SCALE = 0.5  # read by _global_step at call time: a module global
GLOBAL_THING = type("Thing", (), {"scale": 0.5})()  # an object: not describable


def _global_step(key, state):
    return _random_search(1.0, scale=GLOBAL_SCALE).step(key, state)


def _object_step(key, state):
    return _random_search(1.0, scale=GLOBAL_THING.scale).step(key, state)


def _reading(step) -> Optimizer:
    return _random_search(1.0)._replace(step=step)


def test_a_step_reading_a_changed_module_global_does_not_resume(tmp_path, monkeypatch):
    path = tmp_path / "run.ckpt"
    run(_reading(_global_step), KEY, X0, 3, checkpoint_path=path)
    assert driver.read_globals(_global_step) == {
        f"{__name__}._global_step:GLOBAL_SCALE": 0.5
    }
    run(_reading(_global_step), KEY, X0, 3, checkpoint_path=path)  # the same run
    monkeypatch.setattr(sys.modules[__name__], "GLOBAL_SCALE", 0.9)
    with pytest.raises(ValueError, match="another run: its globals differs"):
        run(_reading(_global_step), KEY, X0, 3, checkpoint_path=path)


def test_a_global_the_fingerprint_cannot_describe_is_refused_before_running(tmp_path):
    path = tmp_path / "run.ckpt"
    with pytest.raises(ValueError, match="reads the global 'GLOBAL_THING'"):
        run(_reading(_object_step), KEY, X0, 3, checkpoint_path=path)
    assert not path.exists()
    assert run(_reading(_object_step), KEY, X0, 3).history["cost"].shape == (3,)


def test_library_optimisers_read_no_globals_so_old_checkpoints_still_resume():
    opt = _random_search(1.0)
    record = driver.run_fingerprint(opt, KEY, X0, 3, None)
    assert "globals" not in record
