"""Batched runs against a loop of runs: the GA at Table 2's shape.

The khepera preset (``max_steps`` 260), the GA of
:func:`kdiff.optim.genetic.default_ga_params` (population 64), the five
Table 2 rows x 5 seeds = 25 runs of ``--generations`` generations each: once
as a Python loop of :func:`kdiff.optim.run` (25 batches of 62 robots a
generation) and once as one :func:`kdiff.optim.run_batch` (one batch of
25 x 62). Both are compiled by a warm-up call first; then ``--repeats``
rounds alternate the two (so a load from other processes falls on both),
and the seconds at min and median, the speedup of the medians and whether
the runs agree (best costs equal) are printed as one JSON line.
Usage: ``python -m experiments.bench_batch [--generations 4] [--repeats 3]``.
"""

from __future__ import annotations

import json
import time

import jax
import numpy as np

import kdiff
from experiments import _common
from kdiff import paper
from kdiff.model.controllers import Conclusions
from kdiff.optim import run, run_batch
from kdiff.optim.genetic import default_ga_params, genetic


def _problems(max_steps: int):
    cfg = kdiff.preset("khepera", max_steps=max_steps)
    radius = float(np.asarray(cfg.robot.radius_mm))
    scenarios = [
        kdiff.make_scenario(
            r.start_mm, r.target_mm, [r.obstacle_mm], robot_radius_mm=radius
        )
        for r in paper.table2()
    ]
    return cfg, scenarios


def main(argv=None) -> dict:
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--max-steps", type=int, default=260)
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "generations", "repeats", "seeds", "max_steps")
    cfg, scenarios = _problems(args.max_steps)
    params = default_ga_params()
    x0 = Conclusions.of(cfg.controller)
    opts, keys = [], []
    for i, sc in enumerate(scenarios):
        for s in range(args.seeds):
            opts.append(genetic(cfg, sc, params))
            keys.append(jax.random.fold_in(jax.random.key(i), s))
    g = args.generations

    def loop():
        return [run(o, k, x0, g) for o, k in zip(opts, keys, strict=True)]

    def batch():
        return run_batch(opts, keys, x0, g)

    def timed(fn):
        t0 = time.perf_counter()
        out = fn()
        return time.perf_counter() - t0, out

    loop()  # compile both
    batch()
    times = {"loop": [], "batch": []}
    agree = True
    for _ in range(args.repeats):
        t_loop, a = timed(loop)
        t_batch, b = timed(batch)
        times["loop"].append(t_loop)
        times["batch"].append(t_batch)
        agree &= [r.best_cost for r in a] == [r.best_cost for r in b]
    robot_steps = sum(r.robot_steps for r in a)
    out = {
        "runs": len(opts),
        "generations": g,
        "population": params.population_size,
        "max_steps": args.max_steps,
        "robot_steps": robot_steps,
        "device": str(jax.devices()[0].platform),
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "same_best_costs": bool(agree),
    }
    for name, values in times.items():
        out[f"{name}_s_min"] = min(values)
        out[f"{name}_s_median"] = float(np.median(values))
        out[f"{name}_robot_steps_per_s"] = robot_steps / float(np.median(values))
    out["speedup_median"] = out["loop_s_median"] / out["batch_s_median"]
    out["speedup_min"] = out["loop_s_min"] / out["batch_s_min"]
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    _common.command_line(main, "bench_batch")
