"""The one loop every optimiser runs in: progress, history, checkpoints, resume.

:func:`run` initialises an :class:`~kdiff.optim.base.Optimizer` and calls its
jitted ``step`` ``num_steps`` times from a Python loop, recording one
:class:`~kdiff.optim.base.StepInfo` row per step. Keys: ``init_key, run_key =
jax.random.split(key)``; ``init`` gets ``init_key`` and step ``i`` (from 0)
gets ``jax.random.fold_in(run_key, i)``, so a resumed run draws the same keys
as an uninterrupted one.

Checkpoints (:mod:`kdiff.checkpoint`, written atomically every
``checkpoint_every`` steps and at the end) hold the optimiser state and the
history so far, and their metadata fingerprints the run: the optimiser's name
and settings, the problem (config, scenario, weights...: :func:`fingerprint`
of its arrays), the key, ``x0`` and ``num_steps``. A run finding a checkpoint
of itself resumes from it, and its result is bit-identical to an
uninterrupted run; a checkpoint of any other run is refused with a ValueError
naming what differs. Delete the file to start over.

Debugging NaNs: with ``debug_nans=True`` (default: the environment variable
``KDIFF_DEBUG_NANS=1``) a step whose gradient had a NaN raises
FloatingPointError instead of being counted and skipped.
"""

from __future__ import annotations

import functools
import operator
import os
from typing import Any, NamedTuple

import jax
import numpy as np

from kdiff import checkpoint, provenance
from kdiff.controllers import Conclusions
from kdiff.optim.base import Optimizer, StepInfo, fingerprint

try:
    from tqdm.auto import tqdm as _tqdm
except ImportError:  # tqdm is optional: then no progress bar.
    _tqdm = None

_KIND = "kdiff.optim.run"


class RunResult(NamedTuple):
    """Outcome of :func:`run`.

    Attributes:
        best: the best evaluated conclusions, NumPy leaves.
        best_cost: their cost.
        history: ``StepInfo`` field -> array of shape (num_steps,).
        robot_steps: robot-steps simulated in all.
        state: the final optimiser state.
    """

    best: Conclusions
    best_cost: float
    history: dict[str, np.ndarray]
    robot_steps: int
    state: Any


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    try:
        number = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}") from None
    if number < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return number


@functools.partial(jax.jit, static_argnames=())
def _partial_step(step: jax.tree_util.Partial, key: jax.Array, state: Any):
    # One compilation per kernel and problem shapes: the problem's arrays are
    # the Partial's (traced) arguments.
    return step(key, state)


def _jitted(step):
    if isinstance(step, jax.tree_util.Partial):
        return functools.partial(_partial_step, step)
    return jax.jit(step)


def run_fingerprint(opt: Optimizer, key, x0, num_steps: int, problem) -> dict:
    """What a checkpoint must match to be resumed by this run."""
    return {
        "optimizer": opt.name,
        "settings": opt.settings,
        "problem": fingerprint(problem),
        "key": fingerprint(key),
        "x0": fingerprint(x0),
        "num_steps": num_steps,
    }


def _check_same_run(path: str, saved: dict, expected: dict) -> None:
    if saved.get("kind") != _KIND:
        raise ValueError(
            f"{path} is not an optimiser checkpoint (kind {saved.get('kind')!r})"
        )
    for field, want in expected.items():
        got = saved.get("run", {}).get(field)
        if got == want:
            continue
        if field == "settings" and isinstance(got, dict):
            keys = sorted(set(got) | set(want))
            diff = [
                f"{k}: checkpoint {got.get(k)!r}, this run {want.get(k)!r}"
                for k in keys
                if got.get(k) != want.get(k)
            ]
            detail = "; ".join(diff)
        elif field in ("problem", "key", "x0"):
            detail = f"checkpoint {str(got)[:12]}, this run {want[:12]}"
        else:
            detail = f"checkpoint {got!r}, this run {want!r}"
        raise ValueError(
            f"checkpoint {path} was written by another run: its {field} differs "
            f"({detail}); delete it or use another path"
        )


def run(
    opt: Optimizer,
    key: jax.Array,
    x0: Conclusions,
    num_steps: int,
    *,
    problem: Any = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 25,
    progress: bool = False,
    debug_nans: bool | None = None,
) -> RunResult:
    """Runs ``opt`` for ``num_steps`` steps from ``x0`` (see the module doc).

    Args:
        opt: the optimiser.
        key: the run's PRNG key.
        x0: starting conclusions (None fields are not adapted).
        num_steps: steps to run, >= 1.
        problem: pytree of what ``opt`` closes over (config, scenario,
            weights...), fingerprinted with the run.
        checkpoint_path: resume from / checkpoint to this file, or None.
        checkpoint_every: steps between checkpoints, >= 1.
        progress: show a tqdm bar (if tqdm is installed).
        debug_nans: raise on a NaN gradient (default ``KDIFF_DEBUG_NANS=1``).

    Returns:
        The best conclusions and cost, the history and the final state.

    Raises:
        ValueError: a bad count, or a checkpoint of another run or corrupt.
        FloatingPointError: a NaN gradient with ``debug_nans``.
    """
    num_steps = _check_count("num_steps", num_steps)
    checkpoint_every = _check_count("checkpoint_every", checkpoint_every)
    if debug_nans is None:
        debug_nans = os.environ.get("KDIFF_DEBUG_NANS", "") not in ("", "0")
    init_key, run_key = jax.random.split(key)
    state = opt.init(init_key, x0)
    step = _jitted(opt.step)
    info_shape = jax.eval_shape(step, run_key, state)[1]
    columns = {
        field: np.zeros(num_steps, np.dtype(spec.dtype))
        for field, spec in info_shape._asdict().items()
    }
    done = 0
    expected = None
    if checkpoint_path is not None:
        checkpoint_path = os.fspath(checkpoint_path)
        provenance.remove_stale_temporaries(checkpoint_path)
        expected = run_fingerprint(opt, key, x0, num_steps, problem)
        if os.path.exists(checkpoint_path):
            _check_same_run(
                checkpoint_path, checkpoint.read_metadata(checkpoint_path), expected
            )
            like = {"state": state, "history": columns}
            tree, metadata = checkpoint.load(checkpoint_path, like)
            state, columns = tree["state"], tree["history"]
            columns = {k: np.array(v) for k, v in columns.items()}
            done = int(metadata["done"])

    def save():
        metadata = {"kind": _KIND, "run": expected, "done": done}
        checkpoint.save(checkpoint_path, {"state": state, "history": columns}, metadata)

    bar = None
    if progress and _tqdm is not None:
        bar = _tqdm(total=num_steps, initial=done, desc=opt.name, unit="step")
    try:
        while done < num_steps:
            state, info = step(jax.random.fold_in(run_key, done), state)
            info = jax.device_get(info)
            if debug_nans and bool(info.nan_gradient):
                raise FloatingPointError(
                    f"{opt.name}: NaN gradient at step {done} "
                    "(KDIFF_DEBUG_NANS / debug_nans is set)"
                )
            for field, value in info._asdict().items():
                columns[field][done] = value
            done += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=float(info.best_cost), refresh=False)
            if checkpoint_path is not None and (
                done % checkpoint_every == 0 or done == num_steps
            ):
                save()
    finally:
        if bar is not None:
            bar.close()
    best, best_cost = opt.best(state)
    return RunResult(
        best=jax.tree_util.tree_map(np.asarray, best),
        best_cost=float(best_cost),
        history=columns,
        robot_steps=int(columns["robot_steps"][-1]),
        state=state,
    )


__all__ = ["RunResult", "StepInfo", "run", "run_fingerprint"]
