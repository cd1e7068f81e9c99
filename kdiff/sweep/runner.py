"""The runner: plan the chunks, compile one batch function per group, execute.

:func:`run_sweep` reads as the algorithm itself::

    plan = plan_sweep(spec, out_dir, devices)      # design, resume, chunks
    compiled = compile_batches(plan, ...)           # one program per group
    results = execute(plan, compiled, ...)          # run, store, report
    table = assemble(spec, plan.points, results, ...)

Determinism: each device always runs ``chunk_size`` rows, a number that
depends on the sweep only, never on the device count: a chunk holds
``chunk_size * device_count`` rows, the last one is padded with copies of its
first row, and padding is dropped. Every device therefore runs the same
program on the same shapes whatever the number of devices, and the table is
bitwise identical on 1, 2, 4... devices.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import os
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh

from kdiff.sweep.checks import SweepError
from kdiff.sweep.designs import Group, design, groups, num_points
from kdiff.sweep.devices import (
    batch_sharding,
    broadcast_from_first,
    global_array,
    make_mesh,
    sharded_batch_fn,
    to_host,
)
from kdiff.sweep.evaluate import make_row_fn, robot_steps_per_row, rollouts_in_flight
from kdiff.sweep.spec import SweepSpec
from kdiff.sweep.store import ChunkInfo, ChunkStore
from kdiff.sweep.tables import assemble, write_outputs

# Rows that may be in flight on one device at once (rollouts, not rows: a GA
# row runs population_size rollouts at a time). Bounds memory; see chunk_size.
DEFAULT_ROLLOUTS_PER_DEVICE = 2048
# The automatic chunk size aims at this many chunks for a whole sweep so that
# up to this many devices get work with little padding.
TARGET_CHUNKS = 8

# Compiled batch functions of recent sweeps, so that running the same sweep
# again (a resume, a notebook cell, a test) does not compile again. Keyed by
# everything the program depends on: the spec's fingerprint (the base config
# and settings are constants of the program), the group's static values, the
# devices, the padded chunk size and the compiler options.
_COMPILED: dict[tuple, Any] = {}
_COMPILED_MAX = 16
_COMPILED_LOCK = threading.Lock()


class SweepResult(NamedTuple):
    """What :func:`run_sweep` returns."""

    table: dict[str, np.ndarray]  # column -> (rows,), in row order
    info: dict  # rows, chunks, devices, processes, timings, robot-steps


class Batch(NamedTuple):
    """The pending rows of one group, cut into chunks of one padded size."""

    group: Group
    chunks: list[np.ndarray]  # global row indices, each at most `size`
    size: int  # rows per call: chunk size per device x devices
    steps_per_row: int  # robot-steps one row simulates


class Plan(NamedTuple):
    """Everything :func:`execute` needs, fixed before anything is compiled."""

    spec: SweepSpec
    mesh: Mesh
    points: dict[str, np.ndarray]  # the design, one array per axis name
    traced: tuple  # the traced axes (one input array each)
    scenarios: Any  # spec.scenarios as NumPy arrays
    num_rows: int
    store: ChunkStore | None
    stored: dict[str, np.ndarray] | None  # rows finished by an earlier run
    resumed: int  # how many
    batches: list[Batch]
    fingerprint: str

    @property
    def num_chunks(self) -> int:
        return sum(len(b.chunks) for b in self.batches)


def chunk_size(spec: SweepSpec, group_rows: int, width: int) -> int:
    """Rows per device per call: from the sweep alone, never the device count."""
    if spec.chunk_size:
        return spec.chunk_size
    cap = max(1, DEFAULT_ROLLOUTS_PER_DEVICE // width)
    return int(min(cap, max(1, -(-group_rows // TARGET_CHUNKS))))


def _resume(store: ChunkStore | None, num_rows: int, out_dir):
    """``(done mask, stored rows)``; every process must agree on the mask."""
    done = np.zeros(num_rows, bool)
    stored = store.load() if store is not None else None
    if stored is not None:
        done[stored["row"]] = True
    # Each process read the store before this collective and process 0
    # writes only after it, so they agree unless out_dir is not shared.
    if not np.array_equal(broadcast_from_first(done), done):
        raise SweepError(
            f"process {jax.process_index()} sees other finished rows in "
            f"{out_dir} than process 0: resume needs a shared out_dir"
        )
    return done, stored


def _batches(spec: SweepSpec, points, done: np.ndarray, num_devices: int):
    """The pending rows of each group of static values, cut into chunks."""
    num_sc = spec.num_scenarios
    batches = []
    for group in groups(spec, points):
        rows = (group.points[:, None] * num_sc + np.arange(num_sc)).reshape(-1)
        pending = rows[~done[rows]]
        if not len(pending):
            continue
        width = rollouts_in_flight(group.base, spec.evaluator)
        size = chunk_size(spec, len(rows), width) * num_devices
        chunks = [pending[i : i + size] for i in range(0, len(pending), size)]
        steps = robot_steps_per_row(group.base, spec.evaluator)
        batches.append(Batch(group, chunks, size, steps))
    return batches


def plan_sweep(
    spec: SweepSpec, out_dir: str | None, devices: Sequence | None = None
) -> Plan:
    """The design, the rows already on disk, and the chunks left to compute."""
    mesh = make_mesh(devices)
    points = design(spec)
    num_sc = spec.num_scenarios
    num_rows = num_points(points) * num_sc
    fingerprint = spec.fingerprint()
    store = None
    if out_dir is not None:
        writer = jax.process_index() == 0
        store = ChunkStore(out_dir, fingerprint, num_rows, writer)
    try:
        done, stored = _resume(store, num_rows, out_dir)
        batches = _batches(spec, points, done, mesh.devices.size)
    except BaseException:
        if store is not None:
            store.close()  # the lock goes with the failed run
        raise
    resumed = int(done.sum())
    return Plan(
        spec,
        mesh,
        points,
        spec.traced_axes(),
        jax.tree_util.tree_map(np.asarray, spec.scenarios),
        num_rows,
        store,
        stored,
        resumed,
        batches,
        fingerprint,
    )


def chunk_inputs(plan: Plan, rows: np.ndarray, size: int):
    """The global input arrays of one chunk, padded to ``size`` rows.

    Padding repeats the first row: every device always runs chunk_size rows,
    whatever the device count (bitwise identical tables).
    """
    num_sc = plan.spec.num_scenarios
    padded = np.concatenate([rows, np.repeat(rows[:1], size - len(rows))])
    p, sc = padded // num_sc, padded % num_sc
    dtype = plan.scenarios.start.dtype
    inputs = (
        {a.name: plan.points[a.name][p].astype(dtype) for a in plan.traced},
        jax.tree_util.tree_map(lambda x: x[sc], plan.scenarios),
        p.astype(np.int32),
        sc.astype(np.int32),
    )
    sharding = batch_sharding(plan.mesh)
    return jax.tree_util.tree_map(
        lambda x: global_array(np.ascontiguousarray(x), sharding), inputs
    )


def _compile_batch(plan: Plan, batch: Batch, compiler_options: dict | None):
    """One group's sharded batch function, compiled (or from the cache)."""
    mesh_ids = tuple(int(d.id) for d in plan.mesh.devices.flat)
    options_key = json.dumps(compiler_options, sort_keys=True, default=str)
    key = (plan.fingerprint, batch.group.key, mesh_ids, batch.size, options_key)
    if key in _COMPILED:
        return _COMPILED[key]
    spec = plan.spec
    row_fn = make_row_fn(batch.group.base, plan.traced, spec.evaluator, spec.derive)
    fn = sharded_batch_fn(row_fn, plan.mesh)
    inputs = chunk_inputs(plan, batch.chunks[0], batch.size)
    compiled = fn.lower(*inputs).compile(compiler_options)
    with _COMPILED_LOCK:
        _COMPILED[key] = compiled
        while len(_COMPILED) > _COMPILED_MAX:
            _COMPILED.pop(next(iter(_COMPILED)))
    return compiled


def compile_batches(
    plan: Plan,
    pool: concurrent.futures.Executor,
    compiler_options: dict | None = None,
) -> list[concurrent.futures.Future]:
    """Start compiling every batch function; one future per batch, in order.

    XLA compiles release the GIL, so the groups compile concurrently in the
    pool's threads and the first group runs as soon as its own is ready.
    """
    return [
        pool.submit(_compile_batch, plan, batch, compiler_options)
        for batch in plan.batches
    ]


class _Progress:
    """Counts rows, chunks and time, and reports each chunk."""

    def __init__(self, plan: Plan, progress: bool, log, on_chunk):
        self.plan, self.log, self.on_chunk = plan, log, on_chunk
        self.report = progress and jax.process_index() == 0
        self.rows_done, self.index = plan.resumed, 0
        self.compile_s, self.robot_steps = 0.0, 0

    def chunk_done(self, rows: np.ndarray, seconds: float, steps_per_row: int):
        self.robot_steps += len(rows) * steps_per_row
        self.rows_done += len(rows)
        n, total = self.plan.num_chunks, self.plan.num_rows
        info = ChunkInfo(self.index, n, rows, self.rows_done, total, seconds)
        if self.report:
            self.log(
                f"sweep: chunk {self.index + 1}/{n}, {len(rows)} "
                f"rows in {seconds:.2f} s ({self.rows_done}/{total} done)"
            )
        if self.on_chunk is not None:
            self.on_chunk(info)
        self.index += 1


def execute(
    plan: Plan, compiled: list[concurrent.futures.Future], progress: _Progress
) -> list[dict[str, np.ndarray]]:
    """Run every chunk, store it as soon as it is done; the rows, stored first."""
    results = [] if plan.stored is None else [plan.stored]
    for batch, future in zip(plan.batches, compiled, strict=True):
        t0 = time.perf_counter()
        fn = future.result()
        progress.compile_s += time.perf_counter() - t0
        for rows in batch.chunks:
            t0 = time.perf_counter()
            out = to_host(fn(*chunk_inputs(plan, rows, batch.size)))
            out = {k: v[: len(rows)] for k, v in out.items()}
            if plan.store is not None:
                plan.store.write(rows, out)
            results.append({"row": rows, **out})
            progress.chunk_done(rows, time.perf_counter() - t0, batch.steps_per_row)
    return results


def run_sweep(
    spec: SweepSpec,
    out_dir: str | None = None,
    *,
    devices: Sequence | None = None,
    progress: bool = True,
    on_chunk: Callable[[ChunkInfo], None] | None = None,
    log: Callable[[str], None] = print,
    compile_workers: int | None = None,
    compiler_options: dict | None = None,
) -> SweepResult:
    """Evaluate every (point, scenario) row of a sweep; resumable with out_dir.

    Args:
        spec: the sweep.
        out_dir: if given, every chunk is stored there atomically as soon as
            it is done and reused by a restarted run of the same spec, and
            ``sweep.csv`` + ``sweep.json`` are written at the end (process 0).
        devices: devices to shard over (default ``jax.devices()``: every
            device of every process).
        progress: log one line per chunk (process 0 only).
        on_chunk: called with a :class:`ChunkInfo` after each chunk is stored
            (a progress bar, or a test stopping the run).
        log: where the progress lines go.
        compile_workers: threads compiling the batch functions of the groups
            of static values concurrently (default: one per CPU).
        compiler_options: XLA options of every batch function, e.g.
            ``{"xla_backend_optimization_level": 1}``, which halves the CPU
            compile time of the GA evaluator at the same run time. The table
            is the same on any device count for the same options (not
            necessarily across options).

    Returns:
        ``SweepResult(table, info)``; row ``r`` is point ``r // S`` and scenario
        ``r % S`` (S scenarios), columns as in :mod:`kdiff.sweep.tables`.

    Raises:
        SweepError: ``out_dir`` cannot be used (a file in the way, another
            sweep's manifest or chunks, a corrupt file, another sweep running
            there) or cannot be written; one line naming the path.
    """
    t_start = time.perf_counter()
    plan = plan_sweep(spec, out_dir, devices)
    # The store holds the output directory's lock until the table is written.
    with plan.store or contextlib.nullcontext():
        counter = _Progress(plan, progress, log, on_chunk)
        workers = max(1, min(len(plan.batches), compile_workers or os.cpu_count() or 1))
        with concurrent.futures.ThreadPoolExecutor(workers) as pool:
            compiled = compile_batches(plan, pool, compiler_options)
            try:
                results = execute(plan, compiled, counter)
            except BaseException:
                # An interrupted run (an exception from on_chunk, Ctrl-C) does
                # not wait for compilations it will never use.
                for future in compiled:
                    future.cancel()
                raise
        table = assemble(spec, plan.points, results, plan.num_rows, spec.num_scenarios)
        info = _run_info(plan, counter, time.perf_counter() - t_start)
        if plan.store is not None and plan.store.writer:
            try:
                write_outputs(spec, table, info, plan.store.out_dir)
            except OSError as e:
                raise SweepError(
                    f"{plan.store.out_dir}: cannot write the table ({e.strerror})"
                ) from None
    return SweepResult(table, info)


def _run_info(plan: Plan, counter: _Progress, wall_s: float) -> dict:
    """The ``info`` of a :class:`SweepResult` (also ``sweep.json``'s ``run``)."""
    num_sc = plan.spec.num_scenarios
    return {
        "rows": plan.num_rows,
        "points": plan.num_rows // num_sc,
        "scenarios": num_sc,
        "evaluator": plan.spec.evaluator,
        "rows_resumed": plan.resumed,
        "rows_computed": plan.num_rows - plan.resumed,
        "robot_steps_computed": counter.robot_steps,
        "chunks": plan.num_chunks,
        "devices": plan.mesh.devices.size,
        "processes": jax.process_count(),
        "wall_s": wall_s,
        "compile_wait_s": counter.compile_s,  # waiting for compilation
    }
