"""Sharded sweeps: the table is the same on 1, 2, 3 or 4 devices and on 2 hosts.

A process's device count is fixed when JAX starts, so these tests run sweeps
in subprocesses with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
(fake CPU devices) set before JAX is imported, and compare their CSV text with
the one this (single-device) test process computes: it must be equal byte for
byte. The multi-host test starts two processes that join with
``jax.distributed.initialize`` on loopback (two fake devices each, four in
all) through ``python -m kdiff sweep --coordinator``, resuming a sweep this
process interrupted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
from helpers import free_port
from sweep_specs import FRONT, sweep_toml

from kdiff import cli, sweep

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

ROLLOUT = {"evaluator": "rollout", "second": "robot.dt_s", "values": [0.05, 0.08]}
ONLINE = {"evaluator": "online", "second": "online.eps", "values": [0.0, 0.5]}

# Runs in a subprocess with N fake devices: the same sweep on the first k.
DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    from kdiff import sweep
    out = {"device_count": jax.device_count()}
    for path, counts in json.loads(sys.argv[1]):
        spec = sweep.load_toml(path)
        for k in counts:
            res = sweep.run_sweep(spec, devices=jax.devices()[:k], progress=False)
            out[f"{path}:{k}"] = [res.info["devices"], sweep.csv_text(res.table)]
    print(json.dumps(out))
    """
)


def env_with_devices(n: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def write_toml(tmp_path, name: str, fields: dict) -> str:
    path = tmp_path / f"{name}.toml"
    text = sweep_toml(
        tasks=3,
        max_steps=30,
        sweep={"evaluator": fields["evaluator"]},
        axes=[
            {"path": FRONT, "values": [50, 175, 300]},
            {"path": fields["second"], "values": fields["values"]},
        ],
    )
    path.write_text(text)
    return str(path)


@pytest.mark.slow
def test_sharded_tables_equal_the_unsharded_one_exactly(tmp_path):
    rollout = write_toml(tmp_path, "rollout", ROLLOUT)
    online = write_toml(tmp_path, "online", ONLINE)
    plan = [[rollout, [1, 2, 4]], [online, [3]]]
    proc = subprocess.run(
        [sys.executable, "-c", DEVICE_SCRIPT, json.dumps(plan)],
        capture_output=True,
        text=True,
        env=env_with_devices(4),
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["device_count"] == 4
    for path, counts in plan:
        expected = sweep.run_sweep(sweep.load_toml(path), progress=False)
        assert expected.info["devices"] == 1
        text = sweep.csv_text(expected.table)
        for k in counts:
            devices, csv = got[f"{path}:{k}"]
            assert devices == k
            assert csv == text, f"{os.path.basename(path)} on {k} devices differs"


class Interrupt(Exception):
    pass


def test_two_processes_on_loopback_resume_and_match_one_device(tmp_path):
    """jax.distributed.initialize path: 2 processes x 2 fake CPU devices."""
    path = write_toml(tmp_path, "rollout", ROLLOUT)
    spec = sweep.load_toml(path)
    expected = sweep.csv_text(sweep.run_sweep(spec, progress=False).table)
    out = tmp_path / "out"

    def stop(info):
        if info.index == 1:
            raise Interrupt

    with pytest.raises(Interrupt):
        sweep.run_sweep(spec, str(out), progress=False, on_chunk=stop)
    port = free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "kdiff",
                "sweep",
                path,
                "--out",
                str(out),
                "--quiet",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env_with_devices(2),
            cwd=ROOT,
        )
        for i in range(2)
    ]
    try:
        results = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err[-3000:]
    assert (out / "sweep.csv").read_text() == expected
    run = json.loads((out / "sweep.json").read_text())["run"]
    assert (run["processes"], run["devices"]) == (2, 4)
    assert run["rows_resumed"] > 0 and run["rows_computed"] > 0


def test_cli_rejects_inconsistent_process_options(tmp_path, capsys):
    path = write_toml(tmp_path, "rollout", ROLLOUT)
    args = ["sweep", path, "--out", str(tmp_path / "o")]
    assert cli.main([*args, "--num-processes", "2"]) == 2
    assert "--coordinator" in capsys.readouterr().err
    assert cli.main([*args, "--num-processes", "2", "--process-id", "2"]) == 2
    assert "--process-id" in capsys.readouterr().err
