"""Devices and sharding: the batch mesh, global arrays, multi-process runs.

Every chunk is split over all devices JAX sees (``jax.devices()``, all hosts)
with ``jax.shard_map`` over a 1-D ``Mesh(devices, ("batch",))``; inputs are
global arrays with ``NamedSharding(mesh, PartitionSpec("batch"))``. Each
device vmaps the single-row function over its block of rows
(:func:`sharded_batch_fn`); the outputs are gathered to every process
(:func:`to_host`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

MESH_AXIS = "batch"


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


def initialize_distributed(
    coordinator_address: str, num_processes: int, process_id: int, timeout_s: int = 60
) -> None:
    """Join a multi-process JAX run (call before any other JAX use).

    Selects gloo for the CPU backend's cross-process collectives (GPUs use
    NCCL whatever this says) and calls ``jax.distributed.initialize``. Every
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
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        initialization_timeout=timeout_s,
    )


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
