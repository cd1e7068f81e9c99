"""kill -9 at random points of a GA run, a trajopt run and a sweep, then resume:
the answer is byte-identical to an uninterrupted run's, no temporary file is
left, and damaged checkpoints, manifests and chunks are refused by name with
one line (never unpickled). See fault_cases.py for the kill points and
fault_child.py for the child processes."""

from __future__ import annotations

import json
import os
import random
import signal

import numpy as np
import pytest
from fault_cases import (
    DAMAGE_KINDS,
    JSON_DAMAGE,
    KILL_CLASSES,
    SEED,
    SWEEP_TOML,
    draw_kill,
    driver_events,
    kill_label,
    record,
    refusal_problem,
    run_child,
    sweep_events,
)

from kdiff.io import checkpoint

WORKLOADS = ("ga", "trajopt", "sweep")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """JAX's persistent compilation cache, shared by every child."""
    return str(tmp_path_factory.mktemp("jax-cache"))


def remaining_events(workload: str, work: str) -> tuple[int, int]:
    """(steps, writes) the next child of ``workload`` will make."""
    if workload == "sweep":
        out = os.path.join(work, "out")
        chunks = os.path.join(out, "chunks")
        stored = len(
            [n for n in os.listdir(chunks) if n.startswith("chunk-")]
            if os.path.isdir(chunks)
            else []
        )
        return sweep_events(stored, os.path.exists(os.path.join(out, "manifest.json")))
    path = os.path.join(work, "run.ckpt")
    done = checkpoint.read_metadata(path)["done"] if os.path.exists(path) else 0
    steps, saves = driver_events(done)
    return len(steps), len(saves)


def damage_cases(workload: str, rng: random.Random) -> list[dict]:
    if workload == "sweep":
        targets = [("manifest", k) for k in DAMAGE_KINDS + JSON_DAMAGE]
        targets += [("chunk", k) for k in DAMAGE_KINDS + ("truncated", "flipped byte")]
    else:
        targets = [("checkpoint", k) for k in DAMAGE_KINDS]
        targets += [("checkpoint", "truncated"), ("checkpoint", "flipped byte")]
    return [{"target": t, "kind": k, "seed": rng.randrange(2**31)} for t, k in targets]


def temporaries(directory: str) -> list[str]:
    """Temporary files left in ``directory`` and below (not the damage trials)."""
    return [
        os.path.join(d, n)
        for d, _, names in os.walk(directory)
        if os.path.join(directory, "damage") not in d
        for n in names
        if n.startswith(".tmp-")
    ]


def check_damage(workload: str, outcome: dict, work: str) -> None:
    where = f"{workload}: {outcome}"
    assert outcome["exit"] in (0, 2), where
    if outcome["exit"] == 0:  # the damage could not matter: the same answer
        assert outcome["same"], where
        return
    message = outcome["message"].strip()
    if workload == "sweep":
        assert message.startswith("kdiff: error: "), where
        names = [outcome["name"], os.path.join("damage", "")]  # the file or its dir
        problems = [refusal_problem(message, n) for n in names]
        assert None in problems, f"{problems}: {where}"
    else:
        problem = refusal_problem(message, outcome["name"])
        assert problem is None, f"{problem}: {where}"


@pytest.mark.parametrize("workload", WORKLOADS)
@pytest.mark.slow
def test_killed_runs_resume_byte_identical_and_damage_is_refused(
    workload, tmp_path, cache
):
    rng = random.Random(f"{SEED}-{workload}")
    work = str(tmp_path)
    if workload == "sweep":
        with open(os.path.join(work, "sweep.toml"), "w") as fh:
            fh.write(SWEEP_TOML)
    labels = []
    # In this order every class stays reachable (a torn write is redone);
    # where in its class each kill falls is drawn.
    for kind in KILL_CLASSES:
        steps, writes = remaining_events(workload, work)
        if not (steps if kind == "between steps" else writes):
            continue  # unreachable by construction; kept as a guard
        kill = draw_kill(rng, kind, steps, writes)
        child = run_child(
            {"workload": workload, "work": work, "kill": kill}, work, cache
        )
        label = kill_label(workload, kill)
        if child.returncode != -signal.SIGKILL:
            record("kill", label, False)
        assert child.returncode == -signal.SIGKILL, (kill, child.stderr[-2000:])
        if kill["event"] == "write":  # the torn temporary is there to be found
            assert temporaries(work), kill
        labels.append(label)
    assert labels, "no kill point was reachable"

    cases = damage_cases(workload, rng)
    job = {"workload": workload, "work": work, "final": True, "damage": cases}
    child = run_child(job, work, cache)
    ok = child.returncode == 0
    try:
        assert ok, child.stderr[-3000:]
        kept = os.path.join(work, "out") if workload == "sweep" else work
        assert temporaries(kept) == [], "a killed writer's temporary was left"
        if workload == "sweep":
            with open(os.path.join(work, "out", "sweep.csv"), "rb") as a:
                with open(os.path.join(work, "reference", "sweep.csv"), "rb") as b:
                    assert a.read() == b.read()
        else:
            with np.load(os.path.join(work, "resumed.npz")) as a:
                with np.load(os.path.join(work, "reference.npz")) as b:
                    assert sorted(a.files) == sorted(b.files)
                    for name in a.files:
                        assert a[name].dtype == b[name].dtype, name
                        assert a[name].tobytes() == b[name].tobytes(), name
    except AssertionError:
        ok = False
        raise
    finally:
        for label in labels:
            record("kill", label, ok)
    with open(os.path.join(work, "outcomes.json")) as fh:
        outcomes = json.load(fh)
    assert len(outcomes) == len(cases)
    for outcome in outcomes:
        label = f"{outcome['target']}: {outcome['kind']}"
        try:
            check_damage(workload, outcome, work)
        except AssertionError:
            record("damage", label, False)
            raise
        record("damage", label, True)
