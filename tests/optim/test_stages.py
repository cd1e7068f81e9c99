"""kdiff.optim.stages: a side stage on a worker thread beside the main one."""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import pytest

from kdiff.optim import stages


def test_side_by_side_returns_both_results_and_runs_the_side_on_a_worker():
    threads = {}

    def main():
        threads["main"] = threading.get_ident()
        return jnp.arange(3.0) * 2

    def side():
        threads["side"] = threading.get_ident()
        return jnp.ones(2)

    a, b = stages.side_by_side(main, side, inline=False)
    assert a.tolist() == [0.0, 2.0, 4.0] and b.tolist() == [1.0, 1.0]
    assert threads["main"] == threading.get_ident() != threads["side"]


def test_inline_runs_both_in_turn_on_this_thread():
    where = []
    stages.side_by_side(
        lambda: where.append(threading.get_ident()),
        lambda: where.append(threading.get_ident()),
        inline=True,
    )
    assert where == [threading.get_ident()] * 2


@pytest.mark.parametrize("which", ["main", "side"])
def test_an_exception_in_either_stage_is_raised_by_the_caller(which):
    def bad():
        raise RuntimeError(f"{which} failed")

    fine = lambda: jnp.zeros(1)  # noqa: E731
    main, side = (bad, fine) if which == "main" else (fine, bad)
    with pytest.raises(RuntimeError, match=f"{which} failed"):
        stages.side_by_side(main, side, inline=False)


def test_when_both_stages_raise_the_main_stages_error_is_raised():
    def main():
        raise RuntimeError("main failed")

    def side():
        raise ValueError("side failed")

    with pytest.raises(RuntimeError, match="main failed"):
        stages.side_by_side(main, side, inline=False)


def test_traced_tells_a_trace_from_concrete_arrays():
    assert not stages.traced((jnp.zeros(2), {"k": jax.random.key(0)}))
    seen = []
    jax.jit(lambda x: seen.append(stages.traced({"x": x})) or x)(jnp.zeros(2))
    assert seen == [True]
