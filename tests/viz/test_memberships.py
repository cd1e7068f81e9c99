"""The membership figure: one panel per input, learned over the reference."""

from __future__ import annotations

import jax
from PIL import Image

import kdiff
from kdiff import config as config_mod
from kdiff.model.learnable import Learnable
from kdiff.viz import memberships


def test_the_figure_draws_every_set_of_both_controllers_and_the_reference(tmp_path):
    paper = kdiff.preset("paper")
    p = config_mod.learnable_of(paper)
    raw = jax.tree_util.tree_map(lambda a: a + 30.0, p.memberships)
    learned = config_mod.with_parameters(paper, Learnable(p.conclusions, raw))
    fig = memberships.membership_figure(learned, paper)
    drawn = [ax for ax in fig.axes if ax.axison]
    assert len(drawn) == 5
    # Three sets, learned and reference, on every panel.
    assert all(len(ax.lines) == 6 + 2 for ax in drawn)  # and the universe edges
    path = memberships.plot_memberships(learned, None, str(tmp_path / "m.png"))
    assert Image.open(path).size[0] > 100


def test_a_five_set_partition_draws_five_curves_a_panel():
    fine = kdiff.preset("paper", sets_per_input=5)
    fig = memberships.membership_figure(fine)
    assert all(len(ax.lines) == 5 + 2 for ax in fig.axes if ax.axison)
