"""kdiff's two controllers against pyfuzzylite, an independent TS implementation.

Each rule base of each preset is rebuilt as a fuzzylite Takagi-Sugeno engine
from its numbers alone (the Gaussian centres and widths, the rule
conclusions): one Gaussian term per input set, one Constant term per rule and
output (order 0), one rule per cell of the grid of input sets, in
``itertools.product`` order (the rule order :mod:`kdiff.model.fuzzy`
documents), the product t-norm (``AlgebraicProduct``) for "and" and
``WeightedAverage`` for the normalisation ``sum a_i c_i / sum a_i``, which
has no epsilon in kdiff (its per-input rescaling makes the sum >= 1 instead,
an exact identity). No kdiff membership or inference code builds the engine.

fuzzylite drops a rule whose firing degree is within ``lib.abs_tolerance``
(1e-5 by default) of 0; kdiff keeps every rule, so the test sets the
tolerance to 0 (:func:`test_default_tolerance_would_drop_rules` shows why).

kdiff's ``infer`` does not clip its inputs (the sensors clip a reading at its
range before it), so the inputs are drawn over each universe and a little
beyond: the Gaussians must agree there too.
"""

from __future__ import annotations

import contextlib
import functools
import itertools

import fuzzylite as fl
import jax
import numpy as np
import pytest

import kdiff
from kdiff.model import fuzzy

N_INPUTS = 1000  # per rule base and dtype; ~0.7 ms each in fuzzylite
CASES = [(p, s) for p in ("paper", "khepera") for s in ("short", "long")]


def _engine(centers, widths, conclusions, names):
    """A fuzzylite TS order-0 engine from the rule base's numbers."""
    n_in, n_sets = centers.shape
    engine = fl.Engine(name="kdiff")
    engine.input_variables = [
        fl.InputVariable(
            name=name,
            minimum=float(centers[i].min() - 4 * widths[i].max()),
            maximum=float(centers[i].max() + 4 * widths[i].max()),
            lock_range=False,
            terms=[
                fl.Gaussian(f"s{j}", float(centers[i, j]), float(widths[i, j]))
                for j in range(n_sets)
            ],
        )
        for i, name in enumerate(names)
    ]
    engine.output_variables = [
        fl.OutputVariable(
            name=out,
            minimum=float(conclusions.min()),
            maximum=float(conclusions.max()),
            lock_range=False,
            lock_previous=False,
            default_value=float("nan"),
            aggregation=None,
            defuzzifier=fl.WeightedAverage("TakagiSugeno"),
            terms=[
                fl.Constant(f"r{r}", float(conclusions[r, o]))
                for r in range(conclusions.shape[0])
            ],
        )
        for o, out in enumerate(("vL", "vR"))
    ]
    rules = []
    for r, sets in enumerate(itertools.product(range(n_sets), repeat=n_in)):
        premise = " and ".join(f"{n} is s{j}" for n, j in zip(names, sets, strict=True))
        rules.append(f"if {premise} then vL is r{r} and vR is r{r}")
    assert len(rules) == conclusions.shape[0]
    engine.rule_blocks = [
        fl.RuleBlock(
            name="kdiff",
            conjunction=fl.AlgebraicProduct(),
            activation=fl.General(),
            rules=[fl.Rule.create(text, engine) for text in rules],
        )
    ]
    return engine


@contextlib.contextmanager
def _keep_every_rule():
    """fuzzylite counts every rule whose degree is > 0, as kdiff does."""
    saved = fl.lib.abs_tolerance
    fl.lib.abs_tolerance = 0.0
    try:
        yield
    finally:
        fl.lib.abs_tolerance = saved


@functools.cache
def _fuzzylite_outputs(key: bytes, shapes: tuple, names: tuple, xs: bytes):
    """fuzzylite's (vL, vR) at each input, float64; cached on the numbers."""
    (c_shape, k_shape, x_shape) = shapes
    flat = np.frombuffer(key, dtype=np.float64)
    n_c = int(np.prod(c_shape))
    centers = flat[:n_c].reshape(c_shape)
    widths = flat[n_c : 2 * n_c].reshape(c_shape)
    conclusions = flat[2 * n_c :].reshape(k_shape)
    engine = _engine(centers, widths, conclusions, names)
    inputs, outputs = engine.input_variables, engine.output_variables
    x = np.frombuffer(xs, dtype=np.float64).reshape(x_shape)
    out = np.empty((x.shape[0], 2))
    with _keep_every_rule():
        for n, row in enumerate(x):
            for var, value in zip(inputs, row, strict=True):
                var.value = float(value)
            engine.process()
            out[n] = [outputs[0].value, outputs[1].value]
    return out


def _inputs(rule_base: str, params, rng) -> np.ndarray:
    """Inputs over the universe and beyond, float32-representable, (N, n_in)."""
    if rule_base == "goal":
        # Heading error (wrapped to [-pi, pi] by goal_inputs), distance to the
        # target from 0 well past the far set (centre 300 mm, width 120 mm).
        lo, hi = np.array([-1.05 * np.pi, -20.0]), np.array([1.05 * np.pi, 1200.0])
    else:
        # Readings in [0, R] (centres 0, R/2, R), and 10-20% beyond each end.
        r = np.asarray(params.centers, dtype=np.float64).max(axis=1)
        lo, hi = -0.1 * r, 1.2 * r
    x = rng.uniform(lo, hi, size=(N_INPUTS, lo.size))
    return x.astype(np.float32).astype(np.float64)


def _compare(rule_base, preset, sensor, seed):
    cfg = kdiff.preset(preset, sensor)
    params = getattr(cfg.controller, rule_base)
    c, w, k = (
        np.asarray(a, dtype=np.float64)
        for a in (params.centers, params.widths, params.conclusions)
    )
    n_in = c.shape[0]
    assert (n_in, k.shape) == {"goal": (2, (9, 2)), "avoid": (3, (27, 2))}[rule_base]
    x = _inputs(rule_base, params, np.random.default_rng(seed))
    names = ("e", "rho") if rule_base == "goal" else ("dg", "da", "dd")
    key = np.concatenate([c.ravel(), w.ravel(), k.ravel()]).tobytes()
    expected = _fuzzylite_outputs(key, (c.shape, k.shape, x.shape), names, x.tobytes())
    assert np.all(np.isfinite(expected))
    dtype = np.asarray(params.centers).dtype
    got, firing = jax.jit(jax.vmap(fuzzy.infer, in_axes=(None, 0)))(
        params, x.astype(dtype)
    )
    return np.asarray(got, dtype=np.float64), expected, np.abs(k).max(), firing


@pytest.mark.parametrize("rule_base", ["goal", "avoid"])
@pytest.mark.parametrize("preset,sensor", CASES)
def test_float32_matches_fuzzylite(preset, sensor, rule_base):
    """The simulation's dtype. The output is a convex combination of the
    conclusions, so its error is at most ``max|c| * sum_i |d w_i|`` for the
    errors ``d w_i`` of the normalised strengths. In float32 (u = 2^-24 ~ 6e-8)
    each input's log-membership ``-z^2/2`` carries a relative error of a few u,
    i.e. an absolute error of ~3u|log mu|, and a rule whose log-strength is
    ``-L`` below the best weighs ``e^-L``: ``L e^-L <= 1/e`` keeps each
    input's share to ~2u, and the normalising sum adds ~u per rule. With 27
    rules and 3 inputs that is below ~40u = 2.4e-6 relative to max|c|; the
    tolerance is 1e-5 * max|c| (2e-3 mm/s for the avoidance conclusions'
    216 mm/s), four times that bound (measured: 3e-7). The inputs and
    parameters are the same float32 numbers on both sides, so only the
    arithmetic differs.
    """
    got, expected, scale, firing = _compare(rule_base, preset, sensor, seed=1)
    assert np.asarray(firing).dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5 * scale)


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("rule_base", ["goal", "avoid"])
@pytest.mark.parametrize("preset,sensor", CASES)
def test_float64_matches_fuzzylite(preset, sensor, rule_base):
    """Both in float64: the same bound with u = 2^-53 ~ 1.1e-16 gives ~4e-15
    relative to max|c| (measured: 8e-16); the tolerance 1e-12 * max|c|
    leaves room for a different summation order and still catches any wrong
    centre, width, rule order, t-norm or normalisation (the minimum t-norm in
    place of the product moves the avoidance outputs by 0.25 max|c|)."""
    got, expected, scale, firing = _compare(rule_base, preset, sensor, seed=2)
    assert np.asarray(firing).dtype == np.float64
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)


def test_default_tolerance_would_drop_rules():
    """Why the tests set fuzzylite's ``abs_tolerance`` to 0: an avoidance input
    past its universe fires every rule below 1e-5, and fuzzylite's default
    then drops them all (no output), where kdiff still blends them."""
    cfg = kdiff.preset("paper", "short")
    p = cfg.controller.avoid
    c, w, k = (
        np.asarray(a, dtype=np.float64) for a in (p.centers, p.widths, p.conclusions)
    )
    engine = _engine(c, w, k, ("dg", "da", "dd"))
    x = np.array([-60.0, -60.0, -60.0])  # 60 mm below "near" (width 12.5 mm)
    for var, value in zip(engine.input_variables, x, strict=True):
        var.value = float(value)
    engine.process()
    assert np.isnan(engine.output_variables[0].value)
    got, firing = fuzzy.infer(p, x.astype(np.float32))
    assert np.all(np.isfinite(np.asarray(got)))
    assert int(np.argmax(np.asarray(firing))) == 0  # all three "near"
    with _keep_every_rule():
        engine.process()
    np.testing.assert_allclose(
        np.asarray(got), [v.value for v in engine.output_variables], atol=1e-3
    )
