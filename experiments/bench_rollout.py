"""Rollout throughput benchmark -> results/bench_rollout.json.

Robot-steps per second of jitted, vmapped rollouts (paper preset, one obstacle,
27-rule avoidance + 9-rule goal controller, float32) at several batch sizes,
and the cost of ``value_and_grad`` through the rollout relative to the forward
pass at batch 4096. Usage: ``python -m experiments.bench_rollout [--quick]``.
"""

from __future__ import annotations

import argparse
import os

import jax

import kdiff
from kdiff import bench, provenance
from kdiff.scenario import random_scenarios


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
    result = {
        "rows": rows,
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
