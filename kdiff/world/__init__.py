"""Scenarios: start, target, square or rectangular obstacles and arena walls.

:mod:`~kdiff.world.geometry` (signed box distance, the collision rule),
:mod:`~kdiff.world.scenario` (:class:`Scenario`, :func:`make_scenario`, fixed
obstacle slots so scenarios stack and vmap) and :mod:`~kdiff.world.sampler`
(:func:`random_scenarios`, random task sets). Units: mm, rad.
"""

from kdiff.world.geometry import box_clearance, in_contact, safe_norm
from kdiff.world.sampler import random_scenarios
from kdiff.world.scenario import (
    DEFAULT_SIDE_MM,
    WALL_THICKNESS_MM,
    Scenario,
    arena_box,
    arena_walls,
    check_batch,
    check_shapes,
    heights_of,
    make_scenario,
    stack,
)

__all__ = [
    "DEFAULT_SIDE_MM",
    "Scenario",
    "WALL_THICKNESS_MM",
    "arena_box",
    "arena_walls",
    "box_clearance",
    "check_batch",
    "check_shapes",
    "heights_of",
    "in_contact",
    "make_scenario",
    "random_scenarios",
    "safe_norm",
    "stack",
]
