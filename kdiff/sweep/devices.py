"""Devices and sharding: the batch mesh, global arrays, multi-process runs.

Every chunk is split over all devices JAX sees (``jax.devices()``, all hosts)
with ``jax.shard_map`` over a 1-D ``Mesh(devices, ("batch",))``; inputs are
global arrays with ``NamedSharding(mesh, PartitionSpec("batch"))``. Each
device vmaps the single-row function over its block of rows
(:func:`sharded_batch_fn`); the outputs are gathered to every process
(:func:`to_host`).

Every device runs the same program on the same shapes whatever the number of
devices (:mod:`kdiff.sweep.runner`), and random numbers (the GA's) are keyed
by the row's (point, scenario) ids, never by chunk or device, so the table is
bitwise identical on 1, 2, 4... devices (tested).

Multi-host: call :func:`initialize_distributed` (``jax.distributed.initialize``
with gloo CPU collectives) in every process before any other JAX call, then run
the same :func:`kdiff.sweep.run_sweep` in each (the CLI: ``--coordinator
HOST:PORT --num-processes N --process-id I``). Every process builds the same
spec and global input arrays; each computes the rows of its own devices; the
outputs are all-gathered; process 0 alone writes files. Tested with two
processes on loopback, two fake CPU devices each
(``tests/sweep/test_sweep_sharding.py``).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from kdiff.sweep.checks import SweepError

MESH_AXIS = "batch"
# How long a process other than 0 waits for the coordinator to accept
# connections before giving up (process 0 starts it when it joins).
COORDINATOR_WAIT_S = 20.0


def make_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D mesh ``("batch",)`` over ``devices`` (default: every device).

    Built with the ``Mesh`` constructor, whose axis type is Auto. Recent
    ``jax.make_mesh`` defaults to Explicit axes, under which shard_map
    rejects inputs that are not already sharded and ``jit(vmap(rollout))``
    under ``jax.set_mesh`` fails inside the rollout ("Resource axis ... not
    found in mesh"), as checked with jax 0.10; the rows need no explicit
    sharding in types.
    """
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devices), (MESH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Rows split over the mesh's one axis."""
    return NamedSharding(mesh, PartitionSpec(MESH_AXIS))


def parse_coordinator(address: str) -> tuple[str, int]:
    """``"host:port"`` (``"[::1]:port"`` for IPv6) as ``(host, port)``."""
    host, sep, port = str(address).strip().rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SweepError(f"{address!r} is not HOST:PORT with a port in 1-65535")
    return host, int(port)


def check_coordinator(
    address: str, process_id: int, wait_s: float | None = None
) -> None:
    """Raise SweepError, at once, where ``jax.distributed`` would hang or abort.

    ``jax.distributed.initialize`` waits for its ``initialization_timeout``
    and then aborts the process with a C++ stack trace when the coordinator
    cannot be reached. So first: the address must parse and resolve; process
    0 (which runs the coordinator service) must be able to bind its port; any
    other process must reach it within ``wait_s`` (default
    :data:`COORDINATOR_WAIT_S`; process 0 may start a little later).
    """
    host, port = parse_coordinator(address)
    wait_s = COORDINATOR_WAIT_S if wait_s is None else wait_s
    try:
        family, kind, proto, _, sockaddr = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM
        )[0]
    except (socket.gaierror, UnicodeError):
        raise SweepError(f"{address!r}: unknown host {host!r}") from None
    if process_id == 0:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(sockaddr)
            except OSError as e:
                raise SweepError(
                    f"{address!r}: process 0 runs the coordinator but "
                    f"cannot listen there ({e.strerror})"
                ) from None
        return
    deadline = time.monotonic() + wait_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return
        except OSError as e:
            reason = e.strerror or type(e).__name__
        if time.monotonic() >= deadline:
            raise SweepError(
                f"{address!r} unreachable after {wait_s:g} s ({reason}); "
                f"start process 0 there first, or check the address"
            )
        time.sleep(0.2)


def initialize_distributed(
    coordinator_address: str, num_processes: int, process_id: int, timeout_s: int = 60
) -> None:
    """Join a multi-process JAX run (call before any other JAX use).

    Checks the coordinator first (:func:`check_coordinator`), then selects
    gloo for the CPU backend's cross-process collectives (GPUs use NCCL
    whatever this says) and calls ``jax.distributed.initialize``. Every
    process then sees the devices of all processes in ``jax.devices()``; run
    the same :func:`kdiff.sweep.run_sweep` (same spec, same ``out_dir`` on a
    shared file system) in each. From the command line, on each of N hosts::

        python -m kdiff sweep spec.toml --out /shared/run \\
            --coordinator host0:12345 --num-processes N --process-id I

    Args:
        coordinator_address: ``host:port`` of process 0, reachable by all.
        num_processes: processes in the run.
        process_id: this process, ``0 <= process_id < num_processes``.
        timeout_s: how long to wait for every process to join.

    Raises:
        SweepError: a malformed, unresolvable or unreachable coordinator, or
            a failure of ``jax.distributed.initialize`` that it reports.
    """
    check_coordinator(coordinator_address, process_id)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator_address,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=timeout_s,
        )
    except (RuntimeError, ValueError) as e:  # XlaRuntimeError is a RuntimeError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SweepError(f"{coordinator_address!r}: {first}") from None


def global_array(host: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full."""
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def to_host(tree):
    """A pytree of global arrays as NumPy arrays, whole in every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(
            np.asarray, multihost_utils.process_allgather(tree, tiled=True)
        )
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def broadcast_from_first(x: np.ndarray) -> np.ndarray:
    """Process 0's ``x`` in every process (``x`` itself in a single process)."""
    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(x))


def sharded_batch_fn(row_fn: Callable, mesh: Mesh) -> Callable:
    """``jit(shard_map(vmap(row_fn)))``: each device vmaps its block of rows."""
    spec = PartitionSpec(MESH_AXIS)
    body = jax.vmap(row_fn)
    # check_vma=False: the rows are independent (no collectives), and the
    # rollout's scan starts from constant (unvarying) carries, which the
    # varying-axis check would otherwise reject.
    return jax.jit(
        jax.shard_map(
            body, mesh=mesh, in_specs=(spec,) * 4, out_specs=spec, check_vma=False
        )
    )
