"""Sweep throughput against the device count -> results/bench_sweep.json.

The same sweep (paper preset with the long front ray, a grid over the front
range and the avoidance width scale, crossed with a ring of scenarios in which
every robot must pass a central obstacle) runs with 1, 2 and 4 devices. A
device count is fixed when JAX starts, so each one is measured in its own
subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (fake
CPU devices) set before JAX is imported. Throughput is rows (and simulated
robot-steps: every rollout runs its whole step budget) per second of the
chunks' wall time, compilation excluded; each subprocess also reports the
SHA-256 of its CSV, which must not depend on the device count.

Fake CPU devices share the host's cores: on a 2-core machine two devices can
at best double one device's throughput and four cannot beat two. No GPU was
lent to the session that wrote this script, so the JSON has ``"gpu": null``;
on a GPU host run it with ``--devices`` set to the real device counts.
Usage: ``python -m experiments.bench_sweep [--quick] [--out results]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FULL = {"scenarios": 512, "ranges": 4, "widths": 4, "steps": 400, "devices": "1,2,4"}
QUICK = {"scenarios": 16, "ranges": 2, "widths": 2, "steps": 40, "devices": "1,2,4"}
GPU_NOTE = (
    "no GPU device was lent to this session: only fake CPU devices were "
    "measured; rerun on a GPU host for GPU numbers"
)


def ring_scenarios(num: int):
    """``num`` tasks across a ring: start and target diametrically opposite,
    300 mm apart, one 50 mm square near the centre, offset a little per task
    so that robots pass it on either side (deterministic, no random numbers)."""
    import jax
    import numpy as np

    from kdiff.world.scenario import make_scenario, stack

    scenarios = []
    for i in range(num):
        angle = 2 * math.pi * i / num
        c, s = math.cos(angle), math.sin(angle)
        offset = 20.0 * math.sin(7.0 * angle)
        scenarios.append(
            make_scenario(
                (300 - 150 * c, 300 - 150 * s),
                (300 + 150 * c, 300 + 150 * s),
                [(300 - offset * s, 300 + offset * c)],
            )
        )
    return jax.tree_util.tree_map(np.asarray, stack(scenarios))


def worker(size: dict) -> dict:
    """Run the benchmark sweep on every device this process sees."""
    import jax
    import numpy as np

    import kdiff
    from kdiff import sweep

    cfg = kdiff.preset("paper", "long", max_steps=size["steps"])
    spec = sweep.SweepSpec(
        cfg,
        ring_scenarios(size["scenarios"]),
        (
            sweep.Axis(
                "sensors.ranges_mm[1]", low=50.0, high=300.0, num=size["ranges"]
            ),
            sweep.Axis(
                "controller.avoid.widths",
                low=0.5,
                high=2.0,
                num=size["widths"],
                log=True,
                mode="scale",
            ),
        ),
    )
    chunk_s = []
    result = sweep.run_sweep(
        spec, progress=False, on_chunk=lambda c: chunk_s.append(c.seconds)
    )
    rows = result.info["rows"]
    seconds = float(np.sum(chunk_s))
    return {
        "devices": jax.device_count(),
        "rows": rows,
        "robot_steps": result.info["robot_steps_computed"],
        "chunks": len(chunk_s),
        "seconds": seconds,
        "rows_per_s": rows / seconds,
        "robot_steps_per_s": result.info["robot_steps_computed"] / seconds,
        "compile_s": result.info["compile_wait_s"],
        "csv_sha256": hashlib.sha256(sweep.csv_text(result.table).encode()).hexdigest(),
        "device_kind": str(jax.devices()[0].device_kind),
    }


def measure(devices: int, size: dict, timeout_s: float = 300.0) -> dict:
    """Run :func:`worker` in a subprocess with ``devices`` fake CPU devices."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.bench_sweep", "--worker", json.dumps(size)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=timeout_s,
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"bench_sweep worker with {devices} devices failed:\n{proc.stderr[-2000:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    from experiments import _common  # here: importing this module stays jax-free

    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy sizes (tests)")
    parser.add_argument("--devices", default=None, help="comma-separated counts")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(json.loads(args.worker))), flush=True)
        return {}
    size = dict(QUICK if args.quick else FULL)
    counts = _common.int_list("--devices", args.devices or size.pop("devices"))
    size.pop("devices", None)
    rows = []
    t0 = time.perf_counter()
    for n in counts:
        row = measure(n, size)
        rows.append(row)
        print(
            f"[bench_sweep] {n} device(s): {row['rows_per_s']:.4g} rows/s, "
            f"{row['robot_steps_per_s']:.4g} robot-steps/s "
            f"({row['rows']} rows in {row['seconds']:.2f} s, compile "
            f"{row['compile_s']:.1f} s)",
            flush=True,
        )
    from kdiff.io import provenance

    prov = provenance.provenance(quick=args.quick, size=size)
    identical = len({r["csv_sha256"] for r in rows}) == 1
    result = {
        "rows": [
            {k: r[k] for k in ("devices", "rows_per_s", "robot_steps_per_s")}
            | {k: r[k] for k in ("rows", "robot_steps", "seconds", "chunks")}
            | {"compile_s": r["compile_s"], "csv_sha256": r["csv_sha256"]}
            for r in rows
        ],
        "csv_identical_across_device_counts": identical,
        "speedup_vs_1_device": {
            str(r["devices"]): r["rows_per_s"] / rows[0]["rows_per_s"] for r in rows
        },
        "device": rows[0]["device_kind"] if rows else None,
        "device_type": "fake CPU devices (--xla_force_host_platform_device_count)",
        "physical_cpu_cores": os.cpu_count(),
        "gpu": None,
        "notes": [
            GPU_NOTE,
            f"this host has {os.cpu_count()} CPU cores shared by all fake devices "
            "(and possibly by other jobs): more devices than cores cannot add "
            "throughput, and numbers vary with the machine's load",
            "throughput excludes compilation; each device count ran in its own "
            "subprocess because XLA_FLAGS must be set before jax is imported",
        ],
        "sweep": size
        | {
            "preset": "paper",
            "sensor": "long",
            "axes": ["sensors.ranges_mm[1]", "controller.avoid.widths (scale)"],
            "scenarios": f"{size['scenarios']} ring scenarios (ring_scenarios)",
        },
        "jax": prov["jax"],
        "git": prov["git"],
        "wall_s": time.perf_counter() - t0,
        "provenance": prov,
    }
    if not identical:
        raise RuntimeError(f"sweep CSV differs across device counts: {rows}")
    provenance.write_json_atomic(os.path.join(args.out, "bench_sweep.json"), result)
    return result


if __name__ == "__main__":
    from experiments import _common

    _common.command_line(main, "bench_sweep")
