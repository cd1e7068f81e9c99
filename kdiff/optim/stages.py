"""Running an optimiser's step as jitted stages called from Python.

On XLA:CPU a program that holds a wide batched rollout and anything else with
a loop (the threefry draws of :mod:`jax.random`, a second rollout) runs the
rollout's loop on one thread (:mod:`kdiff.optim.genetic`), so the GA, the memetic
GA, the gradient GA and K-Adam run their steps as separate jitted programs,
called in turn from Python (``Optimizer.jit_step=False``). Two more facts
shape how the stages are called:

- JAX's asynchronous dispatch from ONE thread runs two programs in turn, even
  independent ones; only two threads calling them run them at once
  (measurements: docs/performance_modules.md). :func:`side_by_side` runs a
  latency-bound stage (small batches, sequential steps) on a worker thread
  beside a wide one.
- A step may still be traced whole (``jax.jit(opt.step)``, or inside
  :func:`kdiff.optim.warm_start.warm_start`'s ``lax.cond``): its stages are
  then jitted functions inlined into the one trace, and a tracer must never
  reach another thread (JAX's trace state is per thread). :func:`traced`
  says which case a call is in; :func:`side_by_side` then calls the stages
  in turn on the calling thread.

Each stage is a pure function of its inputs, so the results do not depend on
the threads (tested bit for bit where each optimiser is tested).
"""

from __future__ import annotations

import concurrent.futures
import functools
from collections.abc import Callable
from typing import Any

import jax


def traced(tree: Any) -> bool:
    """Whether any leaf of ``tree`` is a tracer (the step is being traced)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


@functools.cache
def _worker() -> concurrent.futures.ThreadPoolExecutor:
    """The one worker thread side stages run on (created on first use)."""
    return concurrent.futures.ThreadPoolExecutor(
        max_workers=1, thread_name_prefix="kdiff-side-stage"
    )


def side_by_side(
    main: Callable[[], Any], side: Callable[[], Any], *, inline: bool
) -> tuple[Any, Any]:
    """``(main(), side())``, run at the same time: ``side`` on a worker thread.

    Both results are ready (:func:`jax.block_until_ready`) when this
    returns; an exception in either is raised here, the main stage's when
    both raise (the side stage is waited for first, so nothing of this call
    still runs when it returns or raises). With ``inline`` (the step is
    being traced, :func:`traced`) both run in turn on this thread.
    """
    if inline:
        return main(), side()
    pending = _worker().submit(lambda: jax.block_until_ready(side()))
    try:
        result = jax.block_until_ready(main())
    except BaseException:
        concurrent.futures.wait([pending])
        raise
    return result, pending.result()
