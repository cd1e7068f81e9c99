"""Tests of Takagi-Sugeno order-0 inference (kdiff.model.fuzzy) against a NumPy loop."""

from __future__ import annotations

import itertools
import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from kdiff.model import fuzzy
from kdiff.model.fuzzy import FuzzyParams

pytestmark = pytest.mark.usefixtures("x64_module")


def reference_infer(centers, widths, conclusions, x):
    """Independent oracle: loop over rules, product t-norm, weighted average."""
    n_inputs, n_sets = centers.shape
    alphas, outputs = [], np.zeros(conclusions.shape[1])
    for i, sets in enumerate(itertools.product(range(n_sets), repeat=n_inputs)):
        alpha = 1.0
        for k, j in enumerate(sets):
            alpha *= math.exp(-0.5 * ((x[k] - centers[k, j]) / widths[k, j]) ** 2)
        alphas.append(alpha)
        outputs += alpha * conclusions[i]
    total = sum(alphas)
    return outputs / total, np.array(alphas) / total


@st.composite
def rule_bases(draw, max_inputs=3, max_sets=3):
    n_inputs = draw(st.integers(1, max_inputs))
    n_sets = draw(st.integers(1, max_sets))
    n_outputs = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-50, 50, (n_inputs, n_sets))
    widths = rng.uniform(5, 40, (n_inputs, n_sets))
    conclusions = rng.uniform(-200, 200, (n_sets**n_inputs, n_outputs))
    # Inputs near the centres, so the reference's exp() does not underflow.
    x = rng.uniform(-60, 60, n_inputs)
    return centers, widths, conclusions, x


def params_of(centers, widths, conclusions) -> FuzzyParams:
    return FuzzyParams(
        jnp.asarray(centers), jnp.asarray(widths), jnp.asarray(conclusions)
    )


@given(rule_bases())
@settings(max_examples=40, deadline=None)
def test_inference_matches_a_plain_numpy_loop(case):
    centers, widths, conclusions, x = case
    out, firing = fuzzy.infer(params_of(centers, widths, conclusions), jnp.asarray(x))
    want_out, want_firing = reference_infer(centers, widths, conclusions, x)
    np.testing.assert_allclose(firing, want_firing, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out, want_out, rtol=1e-12, atol=1e-12 * 200)


@given(rule_bases(), st.floats(-1e4, 1e4))
@settings(max_examples=60, deadline=None)
def test_firing_strengths_are_non_negative_and_sum_to_one(case, shift):
    centers, widths, conclusions, x = case
    firing = np.asarray(
        fuzzy.firing_strengths(
            params_of(centers, widths, conclusions), jnp.asarray(x + shift)
        )
    )
    assert np.all(firing >= 0.0)
    assert firing.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("rule", [0, 5, 13, 26])
def test_a_dominant_rule_returns_its_own_conclusions(rule):
    centers = np.array([[0.0, 25.0, 50.0], [0.0, 150.0, 300.0], [0.0, 25.0, 50.0]])
    widths = np.full((3, 3), 1e-3)
    conclusions = np.arange(54.0).reshape(27, 2) * 7.0 - 100.0
    sets = fuzzy.rule_table(3, 3)[rule]
    x = centers[np.arange(3), sets]
    out, firing = fuzzy.infer(params_of(centers, widths, conclusions), jnp.asarray(x))
    np.testing.assert_allclose(out, conclusions[rule], rtol=1e-12)
    assert int(np.argmax(firing)) == rule and float(firing[rule]) == pytest.approx(1.0)


@pytest.mark.parametrize("n_inputs, n_sets", [(1, 3), (2, 3), (3, 3), (2, 4), (3, 2)])
def test_rule_order_is_itertools_product_over_the_inputs_sets(n_inputs, n_sets):
    table = fuzzy.rule_table(n_inputs, n_sets)
    want = list(itertools.product(range(n_sets), repeat=n_inputs))
    assert [tuple(r) for r in table.tolist()] == want
    # And inference uses that order: rule i fires at its sets' centres.
    centers = np.tile(np.arange(n_sets, dtype=float) * 10.0, (n_inputs, 1))
    params = params_of(centers, np.full_like(centers, 0.01), np.zeros((len(want), 1)))
    for i, sets in enumerate(want):
        firing = fuzzy.firing_strengths(params, jnp.asarray(centers[0, list(sets)]))
        assert int(np.argmax(firing)) == i


def test_three_inputs_of_three_sets_index_rules_as_documented():
    table = fuzzy.rule_table(3, 3)
    i = np.arange(27)
    np.testing.assert_array_equal(
        table, np.stack([(i // 9) % 3, (i // 3) % 3, i % 3], -1)
    )


@pytest.mark.parametrize("far", [1e4, -1e6, 1e8])
def test_far_away_inputs_where_every_membership_underflows_are_nan_free(far):
    centers = np.array([[0.0, 25.0, 50.0], [0.0, 25.0, 50.0]])
    widths = np.full((2, 3), 5.0)
    conclusions = np.arange(18.0).reshape(9, 2)
    params = params_of(centers, widths, conclusions)
    x = jnp.array([far, 10.0])
    # Every membership of input 0 underflows: the naive ratio would be 0/0.
    assert all(math.exp(-0.5 * ((far - c) / 5.0) ** 2) == 0.0 for c in centers[0])
    out, firing = fuzzy.infer(params, x)
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(firing))
    # The nearest set of input 0 (the last if far > 0, else the first) takes
    # all of its weight; input 1 (x = 10) still blends its sets.
    nearest = 2 if far > 0 else 0
    w = np.exp(-0.5 * ((10.0 - centers[1]) / 5.0) ** 2)
    want = (w / w.sum()) @ conclusions[nearest * 3 : nearest * 3 + 3]
    np.testing.assert_allclose(out, want, rtol=1e-12)

    def loss(p, x):
        return jnp.sum(fuzzy.infer(p, x)[0])

    grads = jax.grad(loss, argnums=(0, 1))(params, x)
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(leaf))


def test_conclusion_gradient_is_the_normalised_firing_strength():
    # d y / d c_i = alpha_i / sum_j alpha_j: the factor in eq. (12) and (14).
    rng = np.random.default_rng(3)
    centers, widths = rng.uniform(0, 50, (3, 3)), rng.uniform(5, 20, (3, 3))
    conclusions = rng.uniform(-100, 100, (27, 2))
    x = jnp.asarray(rng.uniform(0, 50, 3))
    params = params_of(centers, widths, conclusions)

    def left_wheel(c):
        return fuzzy.infer(FuzzyParams(params.centers, params.widths, c), x)[0][0]

    grad = np.asarray(jax.grad(left_wheel)(params.conclusions))
    _, firing = reference_infer(centers, widths, conclusions, np.asarray(x))
    np.testing.assert_allclose(grad[:, 0], firing, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(grad[:, 1], 0.0)


def test_log_memberships_are_minus_half_squared_z_scores():
    params = params_of(
        np.array([[0.0, 10.0]]), np.array([[2.0, 4.0]]), np.zeros((2, 1))
    )
    np.testing.assert_allclose(
        fuzzy.log_memberships(params, jnp.array([6.0])), [[-4.5, -0.5 * 1.0**2]]
    )


def test_grid_centers_span_the_universe_evenly():
    np.testing.assert_allclose(fuzzy.grid_centers(0.0, 300.0), [0.0, 150.0, 300.0])
    np.testing.assert_allclose(fuzzy.grid_centers(-1.0, 1.0, 5), [-1, -0.5, 0, 0.5, 1])


def good_params():
    return (np.zeros((3, 3)), np.ones((3, 3)), np.zeros((27, 2)))


@pytest.mark.parametrize(
    "field, change, message",
    [
        ("widths", lambda c, w, k: (c, w[:2], k), r"ctl\.centers and ctl\.widths"),
        ("centers", lambda c, w, k: (c[0], w, k), r"ctl\.centers and ctl\.widths"),
        (
            "conclusions",
            lambda c, w, k: (c, w, k[:26]),
            r"ctl\.conclusions.*\(27, n_outputs\)",
        ),
        ("conclusions", lambda c, w, k: (c, w, k[:, 0]), r"ctl\.conclusions"),
        ("centers", lambda c, w, k: (c + np.nan, w, k), r"ctl\.centers contains NaN"),
        (
            "conclusions",
            lambda c, w, k: (c, w, k + np.inf),
            r"ctl\.conclusions contains",
        ),
        ("widths", lambda c, w, k: (c, w * 0.0, k), r"ctl\.widths must be > 0"),
        ("widths", lambda c, w, k: (c, -w, k), r"ctl\.widths must be > 0"),
    ],
)
def test_validate_errors_name_the_field(field, change, message):
    fuzzy.check_params(params_of(*good_params()), "ctl")
    with pytest.raises(ValueError, match=message):
        fuzzy.check_params(params_of(*change(*good_params())), "ctl")


def test_validate_defaults_to_the_name_fuzzy():
    c, w, k = good_params()
    with pytest.raises(ValueError, match=r"^fuzzy\.widths"):
        fuzzy.check_params(params_of(c, w * 0.0, k))


def test_num_rules_is_the_number_of_conclusion_rows():
    assert params_of(*good_params()).num_rules == 27
