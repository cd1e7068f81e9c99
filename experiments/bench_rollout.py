"""Rollout throughput benchmark -> results/bench_rollout.json.

Robot-steps per second of jitted, vmapped rollouts (paper preset, one obstacle,
27-rule avoidance + 9-rule goal controller, float32) at several batch sizes,
and the cost of ``value_and_grad`` through the rollout relative to the forward
pass at batch 4096. Usage: ``python -m experiments.bench_rollout [--quick]``.

XLA runs each fused loop of a CPU program on one thread, so a single-device
rollout uses one core however large the batch. ``sharded_rows`` measures the
same rollout with the batch split over one fake CPU device per core
(``--xla_force_host_platform_device_count``, in a subprocess since the flag
must be set before JAX starts), the way :mod:`kdiff.sweep` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import jax

import kdiff
from kdiff import bench, provenance
from kdiff.scenario import random_scenarios


def _sharded_rate(batch: int, max_steps: int, repeats: int) -> float:
    """Robot-steps/s with the batch sharded over all local devices."""
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    cfg = kdiff.preset("paper", max_steps=max_steps)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    scenarios = random_scenarios(jax.random.key(batch), batch, num_obstacles=(1, 1))
    scenarios = jax.device_put(scenarios, sharding)
    seconds = bench.time_call(bench.batched_metrics(cfg), scenarios, repeats=repeats)
    return batch * max_steps / seconds


def _sharded_rows(batch: int, max_steps: int, repeats: int) -> list[dict]:
    devices = os.cpu_count() or 1
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    code = (
        "import json; from experiments.bench_rollout import _sharded_rate; "
        f"print(json.dumps(_sharded_rate({batch}, {max_steps}, {repeats})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    rate = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"batch {batch:6d} over {devices} CPU devices: {rate:12.4g} robot-steps/s")
    return [{"batch": batch, "devices": devices, "robot_steps_per_s": rate}]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--batches", default="1,256,4096,16384")
    parser.add_argument("--grad-batch", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="toy sizes (tests)")
    args = parser.parse_args(argv)
    if args.quick:
        args.max_steps, args.batches, args.grad_batch, args.repeats = 20, "1,8", 8, 1
    cfg = kdiff.preset("paper", max_steps=args.max_steps)
    forward = bench.batched_metrics(cfg)
    rows = []
    for batch in [int(b) for b in args.batches.split(",")]:
        scenarios = random_scenarios(jax.random.key(batch), batch, num_obstacles=(1, 1))
        seconds = bench.time_call(forward, scenarios, repeats=args.repeats)
        rate = batch * args.max_steps / seconds
        rows.append({"batch": batch, "seconds": seconds, "robot_steps_per_s": rate})
        print(
            f"batch {batch:6d}: {rate:12.4g} robot-steps/s ({seconds:.3f} s)",
            flush=True,
        )
    scenarios = random_scenarios(
        jax.random.key(0), args.grad_batch, num_obstacles=(1, 1)
    )
    conclusions = cfg.controller.avoid.conclusions
    loss = jax.jit(lambda c, sc: bench.episode_loss(c, cfg, sc))
    value_and_grad = jax.jit(
        jax.value_and_grad(lambda c, sc: bench.episode_loss(c, cfg, sc))
    )
    t_fwd = bench.time_call(loss, conclusions, scenarios, repeats=args.repeats)
    t_grad = bench.time_call(
        value_and_grad, conclusions, scenarios, repeats=args.repeats
    )
    ratio = t_grad / t_fwd
    print(
        f"value_and_grad / forward at batch {args.grad_batch}: {ratio:.2f}", flush=True
    )
    sharded = _sharded_rows(args.grad_batch, args.max_steps, args.repeats)
    result = {
        "rows": rows,
        "sharded_rows": sharded,
        "grad_cost_ratio": ratio,
        "grad_batch": args.grad_batch,
        "forward_seconds": t_fwd,
        "value_and_grad_seconds": t_grad,
        "max_steps": args.max_steps,
        "dtype": "float32",
        "preset": "paper",
        "obstacles": 1,
        "provenance": provenance.provenance(),
    }
    provenance.write_json_atomic(os.path.join(args.out, "bench_rollout.json"), result)
    return result


if __name__ == "__main__":
    main()
