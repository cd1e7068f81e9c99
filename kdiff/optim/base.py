"""The one shape of every optimiser of the rule conclusions.

Section 4.2 of the paper adapts the conclusions online with eq. (8)-(10) and
compares the result with a genetic algorithm (Table 2); kdiff adds a
full-horizon gradient method and gradient estimators. All of them are an
:class:`Optimizer`: a factory closes over the problem (config, scenario,
weights) and its hyperparameters and returns a pure pair, like optax's
``GradientTransformation``::

    state = opt.init(init_key, x0)            # x0: Conclusions
    state, info = opt.step(step_key, state)   # pure, jittable; info: StepInfo
    best, best_cost = opt.best(state)

:func:`kdiff.optim.driver.run` drives any of them: progress, history,
checkpoints that know their run (:func:`fingerprint`), bit-identical resume.

Compilation: ``step`` may be a :class:`jax.tree_util.Partial` of a
module-level kernel whose arguments are the problem's arrays; the driver then
jits one function shared by every problem of the same shapes, so a new
scenario does not recompile. Any other callable is jitted as given, unless
the optimiser says ``jit_step=False``: its step then calls jitted stages of
its own from Python (the GA of :func:`kdiff.optim.genetic.genetic`, whose fitness
rollout runs faster as a program of its own on XLA:CPU, see there; the
memetic and gradient GAs and K-Adam, :mod:`kdiff.optim.stages`), and the
driver calls it as it is. Such a step is still pure and jittable; under an
outer ``jax.jit`` its stages become one program again.

Batching over problems (:func:`kdiff.optim.batch.run_batch`): an optimiser
is batchable when its ``init`` and ``step`` are Partials of module-level
functions whose Partial arguments are the problem's arrays (config,
scenario, weights, settings). Optimisers built by one factory for R problems
of the same shapes and settings then stack leaf by leaf
(``jax.tree.map(lambda *a: jnp.stack(a), *partials)``) and are vmapped.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from kdiff.model.controllers import Conclusions


class StepInfo(NamedTuple):
    """One row of an optimiser's history (what the driver records each step).

    Attributes:
        cost: cost of this step's evaluated candidate (the best of the step).
        best_cost: best evaluated cost so far.
        robot_steps: robot-steps simulated so far, cumulative (a float, so
            large budgets do not overflow int32).
        nan_gradient: this step's gradient had a NaN and its update was
            skipped (gradient methods; always False for the others).
        gradient_robot_steps: robot-steps of the rollouts run under
            ``value_and_grad`` so far, cumulative (0 for derivative-free
            methods): what a backward pass is charged for.
        uncounted_robot_steps: robot-steps simulated so far but not in
            ``robot_steps``, cumulative (the gradient GA's gradient re-runs
            of a rollout already counted; 0 for the others).

    Robot-step equivalents (the budget that charges the backward pass, the
    comparisons of :mod:`kdiff.studies.protocol`): ``robot_steps +
    uncounted_robot_steps + r * gradient_robot_steps``, with ``r`` the
    measured backward/forward time ratio (value-and-gradient over forward,
    minus one) of that rollout's preset, gate and batch.
    """

    cost: jax.Array  # shape=()
    best_cost: jax.Array  # shape=()
    robot_steps: jax.Array  # shape=(), float
    nan_gradient: jax.Array | bool = False  # shape=(), bool
    gradient_robot_steps: jax.Array | float = 0.0  # shape=(), float
    uncounted_robot_steps: jax.Array | float = 0.0  # shape=(), float


class Optimizer(NamedTuple):
    """A pure pair plus what the driver needs (like optax.GradientTransformation).

    Attributes:
        init: ``(key, x0: Conclusions) -> state``, a NamedTuple pytree.
        step: ``(key, state) -> (state, StepInfo)``; pure and jittable.
        best: ``state -> (best Conclusions, best cost)``.
        name: e.g. ``"full_horizon"``, ``"ga"``, ``"online"``.
        settings: JSON-able hyperparameters (part of the run's fingerprint).
        jit_step: whether a caller should jit ``step`` (the default); False
            where ``step`` runs jitted stages of its own and is fastest
            called as it is (:func:`kdiff.optim.driver.run` and the
            benchmarks then do; see the module doc).
    """

    init: Callable[[jax.Array, Conclusions], Any]
    step: Callable[[jax.Array, Any], tuple[Any, StepInfo]]
    best: Callable[[Any], tuple[Conclusions, jax.Array]]
    name: str
    settings: dict
    jit_step: bool = True


def _leaf_bytes(leaf: Any) -> tuple[str, bytes]:
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    array = np.asarray(leaf)
    return f"{array.dtype}{array.shape}", np.ascontiguousarray(array).tobytes()


def fingerprint(tree: Any) -> str:
    """A stable hash (hex SHA-256) of a pytree's structure and values.

    Two trees have the same fingerprint when their structures (static fields
    included), dtypes, shapes and values are equal; PRNG key arrays are hashed
    by their key data. Non-array leaves must be JSON-able (strings, numbers).
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    digest = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        if isinstance(leaf, str):
            digest.update(b"str" + json.dumps(leaf).encode())
            continue
        head, data = _leaf_bytes(leaf)
        digest.update(head.encode())
        digest.update(data)
    return digest.hexdigest()


def describe(obj: Any, _depth: int = 0) -> Any:
    """A JSON-able description of a hyperparameter, for :attr:`Optimizer.settings`.

    Numbers, strings and containers are kept; arrays become their
    :func:`fingerprint` (0-d arrays their value); functions (an optax
    transformation's ``init``/``update``, a schedule) become their qualified
    name with the description of their closure, defaults and partial
    arguments. So ``optax.adam(2.0)`` and ``optax.adam(5.0)``, or a constant
    and a cosine-decayed rate, describe differently.
    """
    if _depth > 16:
        return "..."
    deeper = functools.partial(describe, _depth=_depth + 1)
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else repr(obj)
    if isinstance(obj, np.generic | np.ndarray | jax.Array):
        if getattr(obj, "ndim", 1) == 0 and not jax.dtypes.issubdtype(
            obj.dtype, jax.dtypes.prng_key
        ):
            return deeper(np.asarray(obj).item())
        return {"array": fingerprint(obj)}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        fields = {f: deeper(getattr(obj, f)) for f in obj._fields}
        return {type(obj).__qualname__: fields}
    if isinstance(obj, list | tuple):
        return [deeper(x) for x in obj]
    if isinstance(obj, dict):
        return {str(k): deeper(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: deeper(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        return {type(obj).__qualname__: fields}
    if isinstance(obj, functools.partial):
        return {"partial": [deeper(obj.func), deeper(obj.args), deeper(obj.keywords)]}
    if callable(obj) and hasattr(obj, "__code__"):
        cells = []
        for cell in obj.__closure__ or ():
            try:
                cells.append(deeper(cell.cell_contents))
            except ValueError:  # an empty cell
                cells.append(None)
        return {
            "fn": f"{obj.__module__}.{obj.__qualname__}",
            "closure": cells,
            "defaults": deeper(obj.__defaults__),
        }
    return type(obj).__qualname__
