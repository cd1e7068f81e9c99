"""Fields declared once: static by field metadata, data otherwise."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from kdiff.model import controllers
from kdiff.model.controllers import Conclusions
from kdiff.pytree import pytree_dataclass, static_field


@pytree_dataclass
class _Params:
    scale_mm: float = 1.0
    steps: int = static_field(4)
    offset_mm: float = 0.0


def test_static_fields_are_structure_and_the_others_leaves():
    leaves, treedef = jax.tree.flatten(_Params(2.0, 7, 3.0))
    assert leaves == [2.0, 3.0]
    assert "7" in str(treedef)
    assert jax.tree.unflatten(treedef, [5.0, 6.0]) == _Params(5.0, 7, 6.0)


def test_pytree_dataclass_is_frozen_and_refuses_a_mutable_dataclass():
    with pytest.raises(dataclasses.FrozenInstanceError):
        _Params().scale_mm = 3.0
    with pytest.raises(TypeError, match="frozen"):
        pytree_dataclass(dataclasses.dataclass(type("M", (), {"__annotations__": {}})))


def test_static_fields_survive_jit_as_python_values():
    @jax.jit
    def f(p):
        assert isinstance(p.steps, int)
        return p.scale_mm * p.steps

    assert float(f(_Params(2.0, 3))) == 6.0


def test_conclusions_leave_out_the_rule_bases_not_adapted():
    ctrl = controllers.ControllerParams(
        controllers.default_goal_params(), controllers.default_avoid_params((50,) * 3)
    )
    both = Conclusions.of(ctrl)
    avoid_only = Conclusions.of(ctrl, goal=False)
    assert both.adapted == ("avoid", "goal") and avoid_only.adapted == ("avoid",)
    assert len(jax.tree.leaves(both)) == 2 and len(jax.tree.leaves(avoid_only)) == 1
    ones = jax.tree.map(jnp.ones_like, avoid_only)
    moved = controllers.with_conclusions(ctrl, ones)
    assert float(moved.avoid.conclusions.sum()) == 54.0
    assert moved.goal is ctrl.goal
    with pytest.raises(ValueError, match="at least one"):
        Conclusions.of(ctrl, avoid=False, goal=False)
