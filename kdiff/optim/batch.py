"""The driver's loop over a leading axis of R independent runs at once.

:func:`run_batch` runs R runs of :func:`kdiff.optim.driver.run` (R keys, R
starts, optionally R problems of the same shapes: Table 2's rows x seeds) as
one batch: the optimisers' ``init`` and ``step`` are ``jax.vmap``-ed over the
runs axis, so a GA generation of 25 runs is one rollout batch of 25 x 62
robots, not 25 batches of 62. Keys, histories, checkpoints and results are
the driver's, run by run: run ``r`` gets ``split(keys[r])`` and step ``i``
``fold_in(run_key_r, i)``, and its :class:`~kdiff.optim.driver.RunResult`
is the one :func:`~kdiff.optim.driver.run` returns alone (bit for bit where
tested; see :func:`run_batch` for the tolerance).

Batching over problems needs the convention of :mod:`kdiff.optim.base`:
``init`` and ``step`` are :class:`jax.tree_util.Partial` of module-level
functions whose arguments are the problem's arrays. The R optimisers' Partials
are then stacked leaf by leaf (a leaf equal in every run is passed once,
unbatched) and vmapped; one optimiser for all runs needs no Partial.

Compilation: a jitted step (``jit_step=True``) is one ``jit(vmap(step))``
per kernel and shapes; a staged step (``jit_step=False``) is vmapped as it is,
so each of its jitted stages compiles once, batched. Another batch of the
same shapes compiles nothing.

Shared counters: a state's integer scalars that are equal in every run after
``init`` (step and generation counts) enter the vmapped step unbatched, and
stay so where the step keeps them equal; a ``lax.cond`` on them (the warm
start's phase) then stays a branch instead of becoming a select that runs
both phases every step. A step that makes them differ is vmapped whole.

Sharding: the runs axis is split over every device JAX sees (``devices``),
``NamedSharding`` over a 1-D mesh as :mod:`kdiff.sweep.devices` does (not
imported: the sweep is a higher floor); R is padded to a multiple of the
device count with copies of run 0, dropped from the results and checkpoints.

Wall time: the runs share each step's time, so a run's wall time is the
batch's divided by R (:func:`kdiff.studies.protocol.run_batched_seeds`).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from kdiff.io import checkpoint, provenance
from kdiff.model.controllers import Conclusions
from kdiff.optim import driver
from kdiff.optim.base import Optimizer, StepInfo

_KIND = "kdiff.optim.run_batch"
RUNS_AXIS = "runs"


class _Stacked:
    """R callables as one: a Partial's treedef, its leaves (stacked where
    they differ between runs, else shared) and each leaf's vmap axis."""

    def __init__(self, fns: Sequence[Callable], what: str):
        if all(fn is fns[0] for fn in fns) and not isinstance(
            fns[0], jax.tree_util.Partial
        ):
            fns = [jax.tree_util.Partial(fns[0])] * len(fns)
        if not all(isinstance(fn, jax.tree_util.Partial) for fn in fns):
            raise ValueError(
                f"the optimisers' {what} functions must be jax.tree_util.Partial "
                "of one module-level function to batch over problems "
                "(kdiff.optim.base); pass one optimiser for all runs otherwise"
            )
        flat = [jax.tree_util.tree_flatten(fn) for fn in fns]
        self.treedef = flat[0][1]
        if any(treedef != self.treedef for _, treedef in flat):
            raise ValueError(
                f"the optimisers' {what} functions differ in their kernel or "
                "structure: build them with one factory, the same settings and "
                "problems of the same shapes"
            )
        columns = list(zip(*(leaves for leaves, _ in flat), strict=True))
        self.axes = tuple(None if _same(column) else 0 for column in columns)
        self.columns = columns

    def leaves(self, order: Sequence[int], sharding) -> list:
        """The leaves, stacked in ``order`` (run indices, padding included)
        and sharded where batched; shared arrays replicated."""
        replicated = NamedSharding(sharding.mesh, PartitionSpec())
        out = []
        for column, axis in zip(self.columns, self.axes, strict=True):
            if axis is None:
                leaf = column[0]
                if isinstance(leaf, jax.Array | np.ndarray):
                    leaf = jax.device_put(leaf, replicated)
                out.append(leaf)
            else:
                stacked = jnp.stack([jnp.asarray(column[r]) for r in order])
                out.append(jax.device_put(stacked, sharding))
        return out


def _same(column: Sequence[Any]) -> bool:
    """Whether a Partial's leaf is the same in every run (then shared)."""
    first = column[0]
    if all(leaf is first for leaf in column):
        return True
    if not isinstance(first, jax.Array | np.ndarray | np.generic | float | int):
        return False
    head = (np.shape(first), jnp.result_type(first), getattr(first, "weak_type", 0))
    for leaf in column[1:]:
        other = (np.shape(leaf), jnp.result_type(leaf), getattr(leaf, "weak_type", 0))
        if type(leaf) is not type(first) or other != head:
            return False
        if not np.array_equal(np.asarray(leaf), np.asarray(first)):
            return False
    return True


def _call(treedef, leaves, key, state):
    return jax.tree_util.tree_unflatten(treedef, leaves)(key, state)


def _vmapped(treedef, axes):
    return jax.vmap(functools.partial(_call, treedef), in_axes=(list(axes), 0, 0))


def _shared_counters(state, count: int) -> tuple[int, ...]:
    """Indices of the state's leaves that are integer scalars per run, equal
    in every run (the module doc's shared counters)."""
    out = []
    for i, leaf in enumerate(jax.tree.leaves(state)):
        if (
            np.ndim(leaf) == 1
            and jnp.issubdtype(leaf.dtype, jnp.integer)
            and np.unique(np.asarray(leaf)[:count]).size == 1
        ):
            out.append(i)
    return tuple(out)


def _split_call(treedef, state_def, shared, leaves, key, batched, counters):
    """One run's step on its state split into batched leaves and counters."""
    flat, b, c = [], iter(batched), iter(counters)
    for i in range(state_def.num_leaves):
        flat.append(next(c) if i in shared else next(b))
    new, info = _call(treedef, leaves, key, jax.tree.unflatten(state_def, flat))
    new = state_def.flatten_up_to(new)
    return (
        [a for i, a in enumerate(new) if i not in shared],
        [a for i, a in enumerate(new) if i in shared],
        info,
    )


def _stepper(treedef, axes, state_def, shared):
    """The vmapped step over the runs, the ``shared`` leaves unbatched."""
    if not shared:
        return _vmapped(treedef, axes)
    split = jax.vmap(
        functools.partial(_split_call, treedef, state_def, shared),
        in_axes=(list(axes), 0, 0, None),
        out_axes=(0, None, 0),
    )

    def step(leaves, keys, state):
        flat = state_def.flatten_up_to(state)
        batched = [a for i, a in enumerate(flat) if i not in shared]
        counters = [flat[i][0] for i in shared]
        new_batched, new_counters, info = split(leaves, keys, batched, counters)
        b, c, out = iter(new_batched), iter(new_counters), []
        for i, a in enumerate(flat):
            out.append(jnp.broadcast_to(next(c), a.shape) if i in shared else next(b))
        return jax.tree.unflatten(state_def, out), info

    return step


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _jitted_step(treedef, axes, state_def, shared, leaves, keys, state):
    # One compilation per kernel, shared leaves and shapes: the problems'
    # arrays are traced arguments.
    return _stepper(treedef, axes, state_def, shared)(leaves, keys, state)


# Per kernel, shapes and candidates: the shared counters found and the step's
# StepInfo shapes (a warm-up batch traces the step, the timed one need not).
_SHARED: dict = {}


def _step_fn(first: Optimizer, step: _Stacked, leaves, run_keys, state, count: int):
    """The batch's step ``(keys, state) -> (state, info)``: counters shared
    where the step keeps them equal, else the whole state batched."""
    state_def = jax.tree.structure(state)

    def build(shared):
        if first.jit_step:
            return functools.partial(
                _jitted_step, step.treedef, step.axes, state_def, shared, leaves
            )
        return functools.partial(
            _stepper(step.treedef, step.axes, state_def, shared), leaves
        )

    def keeps_equal(shared) -> bool:
        try:  # vmap refuses an unbatched output that the step made batched
            jax.eval_shape(build(shared), run_keys, state)
        except ValueError as err:
            if "out_axes" not in str(err):
                raise
            return False
        return True

    # Each counter alone (a traced step, nothing compiled), then those together.
    candidates = _shared_counters(state, count)
    avals = tuple(
        (np.shape(leaf), str(getattr(leaf, "dtype", type(leaf).__name__)))
        for leaf in (*jax.tree.leaves(state), *jax.tree.leaves(leaves))
    )
    known = (step.treedef, step.axes, state_def, first.jit_step, candidates, avals)
    if known not in _SHARED:
        shared = tuple(i for i in candidates if keeps_equal((i,)))
        if shared and not keeps_equal(shared):
            shared = ()
        fn = build(shared)
        _SHARED[known] = shared, jax.eval_shape(fn, run_keys, state)[1]
    shared, info_shape = _SHARED[known]
    return build(shared), info_shape


def _split_keys(keys: jax.Array):
    both = jax.vmap(jax.random.split)(keys)  # (R, 2): the driver's split
    return both[:, 0], both[:, 1]


_fold_in = jax.vmap(jax.random.fold_in, in_axes=(0, None))


def _runs(value, count: int, name: str) -> list:
    """``value`` as a list of ``count`` (one given for all runs is repeated)."""
    if isinstance(value, list | tuple) and not hasattr(value, "_fields"):
        if len(value) != count:
            raise ValueError(
                f"{name} must hold one per run ({count}), got {len(value)}"
            )
        return list(value)
    return [value] * count


def run_batch(
    opts: Optimizer | Sequence[Optimizer],
    keys: Sequence[jax.Array] | jax.Array,
    x0: Conclusions | Sequence[Conclusions],
    num_steps: int,
    *,
    problems: Sequence[Any] | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 25,
    progress: bool = False,
    debug_nans: bool | None = None,
    on_step: Callable[[int, StepInfo], None] | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> list[driver.RunResult]:
    """R runs of :func:`kdiff.optim.driver.run` as one batch (the module doc).

    Args:
        opts: one optimiser for every run, or one per run, built by one
            factory with the same settings for problems of the same shapes
            (their ``init``/``step`` Partials are stacked).
        keys: the runs' PRNG keys, R of them (a sequence or a (R,) array).
        x0: the starting conclusions, one for all runs or one per run.
        num_steps: steps of every run, >= 1.
        problems: what each run's optimiser closes over (fingerprinted with
            its run, as the driver's ``problem``), one per run, or None.
        checkpoint_path: one checkpoint of the whole batch (atomic), resumed
            bit for bit; a checkpoint of another batch is refused by name.
        checkpoint_every, progress, debug_nans: as for the driver (the bar
            shows the best cost over the runs).
        on_step: called as ``on_step(i, info)`` after step ``i`` of every
            run, ``info`` a :class:`StepInfo` of (R,) arrays.
        devices: the devices the runs are split over (default all).

    Returns:
        One :class:`~kdiff.optim.driver.RunResult` per run, in order.

    Tolerance: the batched kernels are the single run's vmapped, and XLA may
    fuse or vectorise them otherwise; tests/optim/test_batch.py compares every
    factory's batch with its runs alone: bit for bit for the GA, K-Adam (fast
    kernel and vmap path) and the online rule; for the full-horizon gradient,
    the memetic and gradient GAs and the warm start, whose gradients XLA
    rounds otherwise when batched, to 1e-5 of each state leaf's largest
    magnitude (2e-6 measured); for the evosax strategies (CMA-ES, Guided ES)
    to the same 1e-5, CMA-ES over its first two steps: its update rounds
    otherwise batched, and while its covariance is nearly isotropic the
    eigenbasis it samples through turns freely under such a rounding, so
    later draws differ (the same distribution). A GA may still part from its
    run alone where such a difference flips a tournament, as any change of
    rounding may.
    """
    num_steps = driver.check_count("num_steps", num_steps)
    checkpoint_every = driver.check_count("checkpoint_every", checkpoint_every)
    if debug_nans is None:
        debug_nans = os.environ.get("KDIFF_DEBUG_NANS", "") not in ("", "0")
    keys = list(keys)
    count = len(keys)
    if count == 0:
        raise ValueError("keys must hold at least one key (one per run)")
    opts = _runs(opts, count, "opts")
    x0s = _runs(x0, count, "x0")
    problems = _runs(problems, count, "problems")
    first = opts[0]
    for opt in opts[1:]:
        if (opt.name, opt.settings, opt.jit_step) != (
            first.name,
            first.settings,
            first.jit_step,
        ):
            raise ValueError(
                f"every run's optimiser must have the same name and settings "
                f"(got {first.name!r} and {opt.name!r})"
            )
    init = _Stacked([o.init for o in opts], "init")
    step = _Stacked([o.step for o in opts], "step")

    devices = list(jax.devices() if devices is None else devices)
    sharding = NamedSharding(
        Mesh(np.array(devices), (RUNS_AXIS,)), PartitionSpec(RUNS_AXIS)
    )
    padded = -(-count // len(devices)) * len(devices)
    order = list(range(count)) + [0] * (padded - count)  # padding: copies of run 0

    put = functools.partial(jax.device_put, device=sharding)
    key_batch = put(jnp.stack([keys[r] for r in order]))
    x0_batch = put(jax.tree.map(lambda *a: jnp.stack(a), *[x0s[r] for r in order]))
    init_keys, run_keys = _split_keys(key_batch)
    state = _vmapped(init.treedef, init.axes)(
        init.leaves(order, sharding), init_keys, x0_batch
    )
    state = put(state)
    step_leaves = step.leaves(order, sharding)
    step_fn, info_shape = _step_fn(first, step, step_leaves, run_keys, state, count)
    columns = {
        field: np.zeros((count, num_steps), np.dtype(spec.dtype))
        for field, spec in info_shape._asdict().items()
    }
    done, expected = 0, None
    if checkpoint_path is not None:
        checkpoint_path = os.fspath(checkpoint_path)
        expected = [
            driver.run_fingerprint(o, k, x, num_steps, p)
            for o, k, x, p in zip(opts, keys, x0s, problems, strict=True)
        ]
        state, columns, done = _resume(
            checkpoint_path, expected, state, columns, order, put
        )
    bar = driver.progress_bar(progress, num_steps, done, f"{first.name} x{count}")
    try:
        while done < num_steps:
            state, info = step_fn(_fold_in(run_keys, done), state)
            info = StepInfo(*(np.asarray(v)[:count] for v in jax.device_get(info)))
            _record(columns, done, info, first.name, debug_nans)
            if on_step is not None:
                on_step(done, info)
            done += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=float(np.min(info.best_cost)), refresh=False)
            if checkpoint_path is not None and (
                done % checkpoint_every == 0 or done == num_steps
            ):
                _save(checkpoint_path, expected, done, state, columns, count)
    finally:
        if bar is not None:
            bar.close()
    results = []
    for r, opt in enumerate(opts):
        run_state = jax.tree.map(lambda a, r=r: a[r], state)
        best, best_cost = opt.best(run_state)
        history = {field: column[r] for field, column in columns.items()}
        results.append(
            driver.RunResult(
                best=jax.tree_util.tree_map(np.asarray, best),
                best_cost=float(best_cost),
                history=history,
                robot_steps=int(history["robot_steps"][-1]),
                state=run_state,
            )
        )
    return results


def _record(columns: dict, done: int, info: StepInfo, name: str, debug_nans: bool):
    """Store step ``done``'s row of every run (NaN check first)."""
    bad = np.flatnonzero(np.asarray(info.nan_gradient))
    if debug_nans and bad.size:
        raise FloatingPointError(
            f"{name}: NaN gradient at step {done} of run {int(bad[0])} "
            "(KDIFF_DEBUG_NANS / debug_nans is set)"
        )
    for field, value in info._asdict().items():
        columns[field][:, done] = value


def _check_same_batch(path: str, saved: dict, expected: list[dict]) -> None:
    if saved.get("kind") != _KIND:
        raise ValueError(
            f"{path} is not a batch checkpoint (kind {saved.get('kind')!r})"
        )
    runs = saved.get("runs", [])
    if len(runs) != len(expected):
        raise ValueError(
            f"checkpoint {path} was written by another batch: its number of runs "
            f"differs (checkpoint {len(runs)}, this batch {len(expected)}); "
            "delete it or use another path"
        )
    for r, (got, want) in enumerate(zip(runs, expected, strict=True)):
        differences = driver.differences(got, want)
        if differences:
            raise ValueError(
                f"checkpoint {path} was written by another batch: run {r}: "
                f"{', and '.join(differences)}; delete it or use another path"
            )


def _resume(path: str, expected, state, columns, order, put):
    """The padded state, the history and the steps done of this batch's
    checkpoint at ``path`` (none there: the fresh ones, 0 steps done)."""
    provenance.remove_stale_temporaries(path)
    if not os.path.exists(path):
        return state, columns, 0
    _check_same_batch(path, checkpoint.read_metadata(path), expected)
    count = len(expected)
    like = {"state": _unpadded(state, count), "history": columns}
    tree, metadata = checkpoint.load(path, like)
    restored = jax.tree.map(lambda a: jnp.asarray(a)[jnp.asarray(order)], tree["state"])
    history = {k: np.array(v) for k, v in tree["history"].items()}
    return put(restored), history, int(metadata["done"])


def _unpadded(state, count: int):
    return jax.tree.map(lambda a: a[:count], state)


def _save(path: str, expected, done: int, state, columns, count: int) -> None:
    """Checkpoint the batch's state (padding dropped) and history (atomic)."""
    metadata = {"kind": _KIND, "runs": json.loads(json.dumps(expected)), "done": done}
    tree = {"state": _unpadded(state, count), "history": columns}
    checkpoint.save(path, tree, metadata)


__all__ = ["RUNS_AXIS", "run_batch"]
