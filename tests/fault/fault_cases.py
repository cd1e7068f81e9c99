"""Kill points, file damage and oracles of the fault suite (read by
experiments/reliability.py through ``$KDIFF_FUZZ_LOG``).

A run is a child process (``fault_child.py``) that SIGKILLs itself at a
chosen point; the next child resumes from what the kill left on disk. A
SIGKILL can leave only one of these on-disk states, so the suite draws its
kill points among them (from a fixed seed, hence reproducible):

- ``between steps``: a step (a generation, a gradient step, a sweep chunk)
  was computed and not saved; a kill inside a step leaves the same files;
- ``mid-write``: a temporary file holds the first bytes of a checkpoint,
  chunk, manifest or table (``zero bytes``: the temporary was just created);
- ``after a write``: a file was just renamed into place.

After the last kill a child finishes the run, then runs it again without a
checkpoint (or into a fresh directory): the two answers must be
byte-identical and no temporary may be left. Damaged files (empty,
truncated, garbage, one flipped byte, JSON of the wrong shape, a directory)
are then refused by name with one line and never unpickled, or, where the
damage cannot matter, accepted with the same answer.

Cost: each child starts an interpreter (about 3 s); compilations are shared
through JAX's persistent cache, so only the first child of a workload
compiles. The whole suite takes about a minute on two cores.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
# The sweep tests' specifications (tests/sweep/sweep_specs.py), also for the
# children, which import this file from tests/fault alone.
sys.path.insert(0, os.path.join(ROOT, "tests", "sweep"))
from sweep_specs import FRONT, sweep_toml  # noqa: E402

SEED = 12  # the number: every kill point and damage is drawn from it

NUM_STEPS = 8  # driver steps of the GA and trajopt runs
CHECKPOINT_EVERY = 3  # checkpoints after steps 3, 6 and 8
SWEEP_ROWS = 6  # 3 points x 2 scenarios, one row per chunk
SWEEP_TOML = sweep_toml(
    tasks=2,
    max_steps=20,
    sweep={"chunk_size": 1},
    axes=[{"path": FRONT, "values": [50, 150, 300]}],
)

KILL_CLASSES = ("between steps", "mid-write", "after a write")  # chain order
DAMAGE_KINDS = ("empty", "truncated", "garbage", "flipped byte", "directory")
JSON_DAMAGE = ("not UTF-8", "a JSON list", "no fingerprint")


def record(suite: str, case_class: str, ok: bool) -> None:
    """Append one checked case to ``$KDIFF_FUZZ_LOG`` (if set); the format of
    tests/fuzz/fuzz_cases.py."""
    path = os.environ.get("KDIFF_FUZZ_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"suite": suite, "class": case_class, "ok": ok}) + "\n")


def driver_events(done: int) -> tuple[list[int], list[int]]:
    """Steps a driver run resuming at ``done`` computes, and those it saves."""
    steps = list(range(done + 1, NUM_STEPS + 1))
    saves = [k for k in steps if k % CHECKPOINT_EVERY == 0 or k == NUM_STEPS]
    return steps, saves


def sweep_events(chunks_stored: int, has_manifest: bool) -> tuple[int, int]:
    """Chunks a sweep resuming with ``chunks_stored`` computes, and its writes
    (manifest if missing, chunks, sweep.csv, sweep.json)."""
    pending = SWEEP_ROWS - chunks_stored
    return pending, (0 if has_manifest else 1) + pending + 2


def draw_kill(rng: random.Random, kind: str, num_steps: int, num_writes: int):
    """A kill point of class ``kind``, counted in events of the next child."""
    if kind == "between steps":
        return {"event": "step", "n": rng.randint(1, num_steps)}
    n = rng.randint(1, num_writes)
    if kind == "mid-write":
        fraction = 0.0 if rng.random() < 0.3 else rng.random()
        return {"event": "write", "n": n, "fraction": fraction}
    return {"event": "renamed", "n": n}


def kill_label(workload: str, kill: dict) -> str:
    name = {"step": "between steps", "write": "mid-write", "renamed": "after a write"}
    label = name[kill["event"]]
    if kill["event"] == "write" and kill["fraction"] == 0.0:
        label += ", zero bytes"
    return f"{workload}: {label}"


def damage(data: bytes, kind: str, rng: random.Random) -> bytes:
    """``data`` damaged as a disk, a killed copy or a user may damage it."""
    if kind == "empty":
        return b""
    if kind == "truncated":
        return data[: rng.randrange(1, len(data))]
    if kind == "garbage":
        return bytes(rng.randrange(256) for _ in range(max(64, len(data) // 8)))
    if kind == "flipped byte":
        i = rng.randrange(len(data))
        return data[:i] + bytes([data[i] ^ (1 << rng.randrange(8))]) + data[i + 1 :]
    if kind == "not UTF-8":
        return b"\xff\xfe" + data[2:]
    if kind == "a JSON list":
        return b"[1, 2]\n"
    if kind == "no fingerprint":
        return b'{"kind": "kdiff.sweep"}\n'
    raise ValueError(f"unknown damage {kind!r}")


def run_child(job: dict, work: str, cache: str) -> subprocess.CompletedProcess:
    """Run ``fault_child.py`` on ``job`` (written to ``work/job.json``)."""
    path = os.path.join(work, "job.json")
    with open(path, "w") as fh:
        json.dump(job, fh)
    env = dict(
        os.environ,
        JAX_COMPILATION_CACHE_DIR=cache,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
    )
    return subprocess.run(
        [sys.executable, os.path.join(HERE, "fault_child.py"), path],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def refusal_problem(message: str, name: str) -> str | None:
    """Why ``message`` is not a one-line refusal naming ``name`` (or None)."""
    if "\n" in message.strip():
        return f"more than one line: {message!r}"
    if "pickle" in message.lower() or "Traceback" in message:
        return f"mentions pickle or a traceback: {message!r}"
    if name not in message:
        return f"does not name {name!r}: {message!r}"
    return None
