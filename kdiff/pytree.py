"""Frozen dataclass pytrees whose fields are declared once.

``jax.tree_util.register_dataclass(cls, data_fields=[...], meta_fields=[...])``
needs two lists kept in step with the class by hand. :func:`pytree_dataclass`
derives them from the fields themselves: a field is *static* (a meta field:
part of the tree structure, hashed by ``jit``, never traced) when it is
declared with :func:`static_field` (``dataclasses.field(metadata={"static":
True})``), and a data field (a leaf: traced, differentiated, vmapped)
otherwise::

    @pytree_dataclass
    class SimParams:
        goal_tolerance_mm: float = 2.0        # data: a leaf
        max_steps: int = static_field(1200)   # static: the scan length
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

STATIC = "static"


def static_field(default: Any = dataclasses.MISSING, **kwargs) -> Any:
    """A dataclass field that is static (a pytree meta field)."""
    metadata = {**kwargs.pop("metadata", {}), STATIC: True}
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def pytree_dataclass(cls: type) -> type:
    """Makes ``cls`` a frozen dataclass and registers it as a pytree.

    ``cls`` may already be a dataclass (it must then be frozen); otherwise it
    is made one with ``frozen=True``. Fields declared with :func:`static_field`
    become meta fields, every other init field a data field.
    """
    if not dataclasses.is_dataclass(cls):
        cls = dataclasses.dataclass(frozen=True)(cls)
    elif not cls.__dataclass_params__.frozen:
        raise TypeError(f"pytree_dataclass needs a frozen dataclass, got {cls!r}")
    fields = [f for f in dataclasses.fields(cls) if f.init]
    return jax.tree_util.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not f.metadata.get(STATIC, False)],
        meta_fields=[f.name for f in fields if f.metadata.get(STATIC, False)],
    )
