"""Throughput measurements of jitted, vmapped rollouts (used by experiments/).

Benchmarks print and write numbers; tests never assert on them. A rollout
always runs its full static step budget (finished robots are frozen by the
done mask but still computed), so robot-steps per second is
``batch * max_steps / wall time``, the compute actually done.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

from kdiff import sim
from kdiff.config import Config, with_conclusions
from kdiff.controllers import Conclusions
from kdiff.scenario import Scenario


def time_call(fn: Callable, *args, repeats: int = 3) -> float:
    """Best wall time in seconds of ``fn(*args)`` over ``repeats`` after a warm-up."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def batched_metrics(config: Config) -> Callable[[Scenario], sim.Metrics]:
    """A jitted function: batch of scenarios -> batch of metrics."""
    return jax.jit(jax.vmap(lambda sc: sim.metrics_only(config, sc)))


def episode_loss(avoid_conclusions: jax.Array, config: Config, scenarios: Scenario):
    """Mean over a batch of path length plus final distance to the target (mm)."""
    cfg = with_conclusions(config, Conclusions(avoid=avoid_conclusions))
    m = jax.vmap(lambda sc: sim.metrics_only(cfg, sc))(scenarios)
    return jnp.mean(m.path_length_mm + m.final_distance_mm)
