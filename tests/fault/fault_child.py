"""One child of the fault suite: ``python fault_child.py JOB.json``.

Runs one workload (``ga`` and ``trajopt`` through :func:`kdiff.optim.run`
with a checkpoint, ``sweep`` through the command line) in ``job["work"]``,
SIGKILLing itself at ``job["kill"]`` (see fault_cases.py). The hooks are
the test's own (a progress bar, a wrapped ``os.replace`` and chunk store);
the library has none. With ``job["final"]`` the child finishes the run,
repeats it uninterrupted, saves both answers and tries ``job["damage"]``,
writing the outcomes to ``work/outcomes.json``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import shutil
import signal
import sys

import fault_cases as fc

JOB = json.load(open(sys.argv[1]))
WORK = JOB["work"]
KILL = JOB.get("kill")
_counts = {"step": 0, "write": 0, "renamed": 0}


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _event(event: str) -> bool:
    """Count ``event``; True when it is the kill point."""
    _counts[event] += 1
    return KILL is not None and KILL["event"] == event and _counts[event] == KILL["n"]


_real_replace = os.replace


def _replace(src, dst, *args, **kwargs):
    # Only the run's own files (not JAX's compilation cache) are events.
    if not os.path.abspath(os.fspath(dst)).startswith(WORK):
        return _real_replace(src, dst, *args, **kwargs)
    if _event("write"):
        size = os.path.getsize(src)
        with open(src, "rb+") as fh:
            fh.truncate(int(KILL["fraction"] * size))
            os.fsync(fh.fileno())
        _die()
    _real_replace(src, dst, *args, **kwargs)
    if _event("renamed"):
        _die()


os.replace = _replace

import jax  # noqa: E402
import numpy as np  # noqa: E402

import kdiff  # noqa: E402
from kdiff import cli, optim  # noqa: E402
from kdiff.model.controllers import Conclusions  # noqa: E402
from kdiff.optim import driver  # noqa: E402
from kdiff.optim.full_horizon import cosine_adam, full_horizon  # noqa: E402
from kdiff.optim.genetic import default_ga_params, genetic  # noqa: E402
from kdiff.sweep import store  # noqa: E402


class _Bar:
    """Stands in for tqdm: ``update`` is called once a step is recorded and
    before its checkpoint is written."""

    def __init__(self, *args, **kwargs):
        pass

    def update(self, n):
        if _event("step"):
            _die()

    def set_postfix(self, *args, **kwargs):
        pass

    def close(self):
        pass


driver._tqdm = _Bar
_real_write = store.ChunkStore.write


def _write_chunk(self, rows, columns):
    if _event("step"):
        _die()
    _real_write(self, rows, columns)


store.ChunkStore.write = _write_chunk


def _problem(workload: str):
    cfg = kdiff.preset("paper", max_steps=40)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    if workload == "ga":
        params = default_ga_params(population_size=8)
        opt = genetic(cfg, sc, params)
        return opt, jax.random.key(4), Conclusions.of(cfg.controller, goal=False), sc
    opt = full_horizon(cfg, sc, optimizer=cosine_adam(5.0, fc.NUM_STEPS))
    return opt, jax.random.key(0), Conclusions.of(cfg.controller), (cfg, sc)


def _run(workload: str, path):
    opt, key, x0, problem = _problem(workload)
    return optim.run(
        opt,
        key,
        x0,
        fc.NUM_STEPS,
        problem=problem,
        checkpoint_path=path,
        checkpoint_every=fc.CHECKPOINT_EVERY,
        progress=True,
    )


def _arrays(result) -> dict[str, np.ndarray]:
    """Every array of a RunResult (keys as their raw data)."""
    out = {"best_cost": np.float64(result.best_cost), "robot_steps": result.robot_steps}
    out |= {f"history.{k}": v for k, v in result.history.items()}
    for prefix, tree in (("best", result.best), ("state", result.state)):
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
                leaf = jax.random.key_data(leaf)
            out[prefix + jax.tree_util.keystr(path)] = np.asarray(leaf)
    return out


def _sweep(out: str) -> tuple[int, str]:
    toml = os.path.join(WORK, "sweep.toml")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["sweep", toml, "--out", out, "--quiet"])
    return code, err.getvalue()


def _same(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(
        np.asarray(a[k]).dtype == np.asarray(b[k]).dtype
        and np.asarray(a[k]).tobytes() == np.asarray(b[k]).tobytes()
        for k in a
    )


def _damaged_copy(source: str, target: str, case: dict) -> None:
    if case["kind"] == "directory":
        os.makedirs(target)
        return
    with open(source, "rb") as fh:
        data = fh.read()
    with open(target, "wb") as fh:
        fh.write(fc.damage(data, case["kind"], random.Random(case["seed"])))


def _try_damage(workload: str, reference, cases: list[dict]) -> list[dict]:
    outcomes = []
    for i, case in enumerate(cases):
        where = os.path.join(WORK, "damage", f"{i:02d}")
        os.makedirs(where)
        outcome = dict(case)
        try:
            if workload == "sweep":
                out = os.path.join(where, "out")
                shutil.copytree(os.path.join(WORK, "out"), out)
                if case["target"] == "manifest":
                    victim = os.path.join(out, "manifest.json")
                else:
                    names = sorted(os.listdir(os.path.join(out, "chunks")))
                    name = random.Random(case["seed"]).choice(names)
                    victim = os.path.join(out, "chunks", name)
                os.rename(victim, victim + ".orig")
                _damaged_copy(victim + ".orig", victim, case)
                os.remove(victim + ".orig")
                code, err = _sweep(out)
                outcome |= {"name": os.path.basename(victim), "exit": code}
                outcome["message"] = err
                if code == 0:
                    with open(os.path.join(out, "sweep.csv"), "rb") as fh:
                        outcome["same"] = fh.read() == reference
            else:
                victim = os.path.join(where, "run.ckpt")
                _damaged_copy(os.path.join(WORK, "run.ckpt"), victim, case)
                outcome["name"] = victim
                try:
                    result = _run(workload, victim)
                    outcome |= {"exit": 0, "same": _same(_arrays(result), reference)}
                except ValueError as e:
                    outcome |= {"exit": 2, "message": str(e)}
        except Exception as e:  # the parent's oracle reports it
            outcome |= {"exit": "raised", "message": f"{type(e).__name__}: {e}"}
        outcomes.append(outcome)
    return outcomes


def main() -> int:
    workload = JOB["workload"]
    if workload == "sweep":
        code, err = _sweep(os.path.join(WORK, "out"))
        if code != 0:
            print(err, file=sys.stderr)
            return 3
        if not JOB.get("final"):
            return 0
        code, err = _sweep(os.path.join(WORK, "reference"))
        with open(os.path.join(WORK, "reference", "sweep.csv"), "rb") as fh:
            reference = fh.read()
    else:
        resumed = _arrays(_run(workload, os.path.join(WORK, "run.ckpt")))
        if not JOB.get("final"):
            return 0
        reference = _arrays(_run(workload, None))
        np.savez(os.path.join(WORK, "resumed.npz"), **resumed)
        np.savez(os.path.join(WORK, "reference.npz"), **reference)
    outcomes = _try_damage(workload, reference, JOB.get("damage", []))
    with open(os.path.join(WORK, "outcomes.json"), "w") as fh:
        json.dump(outcomes, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
