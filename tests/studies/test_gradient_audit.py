"""The gradient audit (kdiff.studies.gradient_audit) on a toy batch, in float64."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from kdiff import paper
from kdiff.config import preset
from kdiff.studies import gradient_audit


@pytest.fixture(scope="module")
def audit():
    with jax.enable_x64(True):
        return gradient_audit.audit_gradients(
            jax.random.key(0),
            16,
            preset("paper"),
            eps_values=(10.0,),
            closed_loop_eps=(),
        )


def test_the_hand_derivative_equals_autodiff_and_the_printed_one_does_not(audit):
    assert set(audit["populations"]) == {"avoid_short", "avoid_long", "goal"}
    for metrics in audit["populations"].values():
        assert metrics["num_states"] == 16
        assert metrics["analytic_vs_autodiff_max_rel_err"] < 1e-10
        assert metrics["paper_vs_autodiff_median_rel_err"] > 0.1


def test_per_state_arrays_have_one_row_per_state(audit):
    for arrays in audit["arrays"].values():
        assert arrays["autodiff"].shape[0] == arrays["cosine"].shape[0] == 16
        assert np.all(np.abs(arrays["cosine"]) <= 1.0 + 1e-12)


def test_no_closed_loop_when_no_step_size_is_given(audit):
    assert audit["closed_loop"] is None
    assert audit["settings"]["closed_loop_eps"] == []


def test_table2_scenarios_are_the_papers_five_rows():
    scenarios = gradient_audit.table2_scenarios(preset("paper"))
    rows = paper.table2()
    np.testing.assert_allclose(
        np.asarray(scenarios.target), [r.target_mm for r in rows]
    )
    np.testing.assert_allclose(
        np.asarray(scenarios.centers)[:, 0], [r.obstacle_mm for r in rows]
    )
