"""The one loop every optimiser runs in: progress, history, checkpoints, resume.

:func:`run` initialises an :class:`~kdiff.optim.base.Optimizer` and calls its
jitted ``step`` ``num_steps`` times from a Python loop, recording one
:class:`~kdiff.optim.base.StepInfo` row per step. Keys: ``init_key, run_key =
jax.random.split(key)``; ``init`` gets ``init_key`` and step ``i`` (from 0)
gets ``jax.random.fold_in(run_key, i)``, so a resumed run draws the same keys
as an uninterrupted one.

Checkpoints (:mod:`kdiff.io.checkpoint`, written atomically every
``checkpoint_every`` steps and at the end) hold the optimiser state and the
history so far, and their metadata fingerprints the run: the optimiser's name
and settings, the problem (config, scenario, weights...: :func:`fingerprint`
of its arrays), the key, ``x0`` and ``num_steps``. A run finding a checkpoint
of itself resumes from it, and its result is bit-identical to an
uninterrupted run; a checkpoint of any other run is refused with a ValueError
naming what differs. Delete the file to start over.

What the fingerprint sees: the settings as :func:`kdiff.optim.base.describe`
renders them (functions by qualified name, closure cells, defaults and
partial arguments) and, for the functions of user code (outside kdiff, JAX,
optax, NumPy and evosax) that ``init`` and ``step`` reach through closures
and partials, the module globals they read, ``NAME`` or ``module.NAME``
(:func:`read_globals`): a learning-rate schedule reading a global rate is
refused on resume once the rate changed. A global that cannot be described
(an arbitrary object) is refused before the run starts, and no fingerprint
sees state behind an object's attribute, a file or the environment: pass
such values as arguments (a closure or ``functools.partial``), or give each
run its own checkpoint path.

Debugging NaNs: with ``debug_nans=True`` (default: the environment variable
``KDIFF_DEBUG_NANS=1``) a step whose gradient had a NaN raises
FloatingPointError instead of being counted and skipped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import operator
import os
import types
import weakref
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from kdiff.io import checkpoint, provenance
from kdiff.model.controllers import Conclusions
from kdiff.optim.base import Optimizer, StepInfo, describe, fingerprint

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


def check_count(name: str, value: Any) -> int:
    """``value`` as an int >= 1, or a ValueError naming ``name`` (bools refused)."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    try:
        number = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}") from None
    if number < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return number


@jax.jit
def _partial_step(step: jax.tree_util.Partial, key: jax.Array, state: Any):
    # One compilation per kernel and problem shapes: the problem's arrays are
    # the Partial's (traced) arguments.
    return step(key, state)


def jitted_step(opt: Optimizer):
    """``opt.step`` as the driver calls it: jitted (one compilation per kernel
    and problem shapes for a Partial step), or as it is where
    ``opt.jit_step`` is False (a step that runs jitted stages of its own)."""
    step = opt.step
    if not opt.jit_step:
        return step
    if isinstance(step, jax.tree_util.Partial):
        return functools.partial(_partial_step, step)
    # One jit wrapper per step function, so that a second run of the same
    # optimiser (another seed, or the run after a warm-up) reuses its
    # compilation instead of tracing and compiling the closure again.
    jitted = _JITTED.get(step)
    if jitted is None:
        jitted = _JITTED[step] = jax.jit(step)
    return jitted


_JITTED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


_LIBRARIES = ("kdiff", "jax", "jaxlib", "optax", "numpy", "evosax", "functools")
_MISSING = object()
_DATA = (type(None), bool, int, float, complex, str, bytes, np.generic, np.ndarray)


def _user_function(obj: Any) -> bool:
    module = getattr(obj, "__module__", None) or ""
    return hasattr(obj, "__code__") and module.split(".")[0] not in _LIBRARIES


def _names(code) -> set[str]:
    """The global and attribute names ``code`` and its nested code read."""
    names = set(code.co_names)
    for const in code.co_consts:
        if hasattr(const, "co_names"):
            names |= _names(const)
    return names


def _children(obj: Any) -> list:
    """What a closure walk goes on to from ``obj`` (functions, containers)."""
    if isinstance(obj, functools.partial | jax.tree_util.Partial):
        return [obj.func, *obj.args, *obj.keywords.values()]
    if hasattr(obj, "__code__"):
        cells = []
        for cell in obj.__closure__ or ():
            try:
                cells.append(cell.cell_contents)
            except ValueError:  # an empty cell
                pass
        defaults = list(getattr(obj, "__defaults__", None) or ())
        defaults += list((getattr(obj, "__kwdefaults__", None) or {}).values())
        return cells + defaults + [getattr(obj, "__wrapped__", 0)]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [getattr(obj, f.name) for f in dataclasses.fields(obj)]
    if isinstance(obj, list | tuple | set | frozenset):
        return list(obj)
    if isinstance(obj, dict):
        return list(obj.values())
    if hasattr(obj, "__wrapped__"):  # a jitted function
        return [obj.__wrapped__]
    return []


def read_globals(*roots: Any) -> dict[str, Any]:
    """The module globals user code reachable from ``roots`` reads, described.

    ``{"module.function:NAME": description}`` (:func:`~kdiff.optim.base.describe`)
    for every data global (numbers, strings, arrays, containers of them)
    read by name or as ``module.NAME``, found by walking closures, defaults
    and partials from ``roots`` into the functions of user code (outside
    :data:`_LIBRARIES`, whose globals are the library's own) and the global
    functions they call. ValueError naming a global that cannot be described.
    """
    found, seen, todo = {}, set(), list(roots)
    while todo:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, (*_DATA, jax.Array, type)):
            continue
        seen.add(id(obj))
        todo.extend(_children(obj))
        if not _user_function(obj):
            continue
        names = _names(obj.__code__)
        where = f"{obj.__module__}.{obj.__qualname__}"
        module_globals = getattr(obj, "__globals__", {})
        for name in sorted(names & set(module_globals)):
            value = module_globals[name]
            if isinstance(value, types.ModuleType):
                for attr in sorted(names):
                    inner = getattr(value, attr, _MISSING)
                    if inner is not _MISSING and isinstance(
                        inner, (*_DATA, jax.Array, list, tuple, dict)
                    ):
                        found[f"{where}:{name}.{attr}"] = describe(inner)
            elif callable(value) or isinstance(value, type):
                todo.append(value)
            else:
                described = describe(value)
                if described == type(value).__qualname__ and not isinstance(value, str):
                    raise ValueError(
                        f"{where} reads the global {name!r} (a "
                        f"{type(value).__name__}), which a checkpoint's "
                        "fingerprint cannot see: pass it as an argument "
                        "(functools.partial) or run without a checkpoint"
                    )
                found[f"{where}:{name}"] = described
    return found


def run_fingerprint(opt: Optimizer, key, x0, num_steps: int, problem) -> dict:
    """What a checkpoint must match to be resumed by this run.

    The problem's hash covers ``problem`` and, when ``opt.step`` is a
    :class:`jax.tree_util.Partial`, the arrays it closes over (config,
    scenario...), so a caller that forgets ``problem`` is still protected.
    The module globals user code in ``opt`` reads (:func:`read_globals`)
    are a field ``globals`` when there are any.
    """
    closed_over = opt.step.args if isinstance(opt.step, jax.tree_util.Partial) else ()
    record = {
        "optimizer": opt.name,
        "settings": opt.settings,
        "problem": fingerprint((problem, closed_over)),
        "key": fingerprint(key),
        "x0": fingerprint(x0),
        "num_steps": num_steps,
    }
    read = read_globals(opt.init, opt.step, opt.best)
    if read:  # absent otherwise: the checkpoints of before stay resumable
        record["globals"] = read
    # As it reads back from the checkpoint's JSON (tuples become lists).
    return json.loads(json.dumps(record))


def _check_same_run(path: str, saved: dict, expected: dict) -> None:
    if saved.get("kind") != _KIND:
        raise ValueError(
            f"{path} is not an optimiser checkpoint (kind {saved.get('kind')!r})"
        )
    differences_found = differences(saved.get("run", {}), expected)
    if differences_found:
        raise ValueError(
            f"checkpoint {path} was written by another run: "
            f"{', and '.join(differences_found)}; delete it or use another path"
        )


def differences(saved: dict, expected: dict) -> list[str]:
    """What differs between a checkpoint's run record and this run's
    (:func:`run_fingerprint`), one phrase per field (none: the same run)."""
    found = []
    for field, want in expected.items():
        got = saved.get(field)
        if got == want:
            continue
        if field == "settings" and isinstance(got, dict):
            keys = sorted(set(got) | set(want))
            detail = "; ".join(
                f"{k}: checkpoint {_short(got.get(k))}, this run {_short(want.get(k))}"
                for k in keys
                if got.get(k) != want.get(k)
            )
        elif field in ("problem", "key", "x0"):
            detail = f"checkpoint {str(got)[:12]}, this run {want[:12]}"
        else:
            detail = f"checkpoint {got!r}, this run {want!r}"
        found.append(f"its {field} differs ({detail})")
    return found


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
    on_step: Callable[[int, StepInfo], None] | None = None,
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
        on_step: called as ``on_step(i, info)`` after step ``i`` (from 0) has
            finished and its row is recorded (e.g. to time each step).

    Returns:
        The best conclusions and cost, the history and the final state.

    Raises:
        ValueError: a bad count, or a checkpoint of another run or corrupt.
        FloatingPointError: a NaN gradient with ``debug_nans``.
    """
    num_steps = check_count("num_steps", num_steps)
    checkpoint_every = check_count("checkpoint_every", checkpoint_every)
    if debug_nans is None:
        debug_nans = os.environ.get("KDIFF_DEBUG_NANS", "") not in ("", "0")
    init_key, run_key = jax.random.split(key)
    state = opt.init(init_key, x0)
    step = jitted_step(opt)
    info_shape = jax.eval_shape(step, run_key, state)[1]
    columns = {
        field: np.zeros(num_steps, np.dtype(spec.dtype))
        for field, spec in info_shape._asdict().items()
    }
    done, expected = 0, None
    if checkpoint_path is not None:
        checkpoint_path = os.fspath(checkpoint_path)
        expected = run_fingerprint(opt, key, x0, num_steps, problem)
        state, columns, done = _resume(checkpoint_path, expected, state, columns)
    bar = progress_bar(progress, num_steps, done, opt.name)
    try:
        while done < num_steps:
            state, info = step(jax.random.fold_in(run_key, done), state)
            info = jax.device_get(info)
            _record(columns, done, info, opt.name, debug_nans)
            if on_step is not None:
                on_step(done, info)
            done += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=float(info.best_cost), refresh=False)
            if checkpoint_path is not None and (
                done % checkpoint_every == 0 or done == num_steps
            ):
                _save(checkpoint_path, expected, done, state, columns)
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


def _resume(path: str, expected: dict, state, columns):
    """The state, history and steps done of this run's checkpoint at ``path``.

    Stale temporaries of ``path`` are removed first; with no checkpoint there
    the run starts from ``state`` and ``columns`` (0 steps done). A checkpoint
    of another run (``expected``: :func:`run_fingerprint`) raises ValueError.
    """
    provenance.remove_stale_temporaries(path)
    if not os.path.exists(path):
        return state, columns, 0
    _check_same_run(path, checkpoint.read_metadata(path), expected)
    like = {"state": state, "history": columns}
    tree, metadata = checkpoint.load(path, like)
    columns = {k: np.array(v) for k, v in tree["history"].items()}
    return tree["state"], columns, int(metadata["done"])


def _save(path: str, expected: dict, done: int, state, columns) -> None:
    """Checkpoint the state and the history after ``done`` steps (atomic)."""
    metadata = {"kind": _KIND, "run": expected, "done": done}
    checkpoint.save(path, {"state": state, "history": columns}, metadata)


def progress_bar(progress: bool, num_steps: int, done: int, name: str):
    """A tqdm bar at ``done`` of ``num_steps`` steps, or None (off, no tqdm)."""
    if progress and _tqdm is not None:
        return _tqdm(total=num_steps, initial=done, desc=name, unit="step")
    return None


def _record(columns: dict, done: int, info: StepInfo, name: str, debug_nans: bool):
    """Store step ``done``'s info in the history (NaN check first)."""
    if debug_nans and bool(info.nan_gradient):
        raise FloatingPointError(
            f"{name}: NaN gradient at step {done} "
            "(KDIFF_DEBUG_NANS / debug_nans is set)"
        )
    for field, value in info._asdict().items():
        columns[field][done] = value


__all__ = [
    "RunResult",
    "StepInfo",
    "check_count",
    "differences",
    "jitted_step",
    "progress_bar",
    "read_globals",
    "run",
    "run_fingerprint",
]
