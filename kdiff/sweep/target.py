"""What one sweep row reads: the configuration, its scenario, evaluator settings.

:class:`SweepTarget` is the namespace of the sweep's field paths
(:mod:`kdiff.sweep.paths`): ``config.*`` (the :class:`kdiff.config.Config`),
``scenario.*``, ``online.*`` (:class:`OnlineSettings`) and ``ga.*``
(:class:`GASettings`). All are pytrees, so their numeric *data* fields can be
traced and swept in one vmapped batch; their *meta* fields are static.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax

from kdiff.config import Config
from kdiff.optim.ga import core as ga
from kdiff.optim.online import ADAPTABLE, Adapt
from kdiff.pytree import data_fields, pytree_dataclass, static_field
from kdiff.sweep.checks import (
    MAX_SEED,
    MAX_SIZE,
    SweepError,
    check_int,
    check_number,
    concrete_float,
)
from kdiff.world.scenario import Scenario


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["eps"],
    meta_fields=["method", "adapt"],
)
@dataclasses.dataclass(frozen=True)
class OnlineSettings:
    """Settings of the online gradient rule (:func:`kdiff.optim.online.online_rollout`).

    Attributes:
        eps: step of eq. (9)-(10), >= 0, in 1/s^2 (traced: sweepable).
        method: gradient, ``"autodiff"``, ``"analytic"`` or ``"paper"`` (static).
        adapt: controllers adapted, a subset of ``("avoid", "goal")`` (static;
            the spelling of the spec and its fingerprint, :attr:`selection` the
            :class:`kdiff.optim.online.Adapt` it selects).
    """

    eps: float = 0.0
    method: str = "autodiff"
    adapt: tuple[str, ...] = ("avoid", "goal")

    def __post_init__(self):
        from kdiff.model import gradients

        if self.method not in gradients.GRADIENT_METHODS:
            raise SweepError(
                f"method must be one of {gradients.GRADIENT_METHODS}, "
                f"got {self.method!r}"
            )
        adapt = (self.adapt,) if isinstance(self.adapt, str) else tuple(self.adapt)
        known = ADAPTABLE.names
        if not adapt or any(a not in known for a in adapt):
            raise SweepError(f"adapt must be a subset of {known}, got {self.adapt!r}")
        object.__setattr__(self, "adapt", adapt)
        check_number("eps", self.eps, 0.0)

    @property
    def selection(self) -> Adapt:
        """``adapt`` as the online rule's typed selector."""
        return Adapt.from_names(self.adapt)


_BOUNDS = ("lower", "upper")  # set from bound_mm_s
GA_FIELDS = tuple(
    f.name for f in dataclasses.fields(ga.GAParams) if f.name not in _BOUNDS
)
"""The :class:`kdiff.optim.ga.core.GAParams` fields a sweep sets (all but the bounds,
which ``bound_mm_s`` sets): ``ga.<name>`` is ``ga.params.<name>``."""

_GA_DATA = tuple(n for n in GA_FIELDS if n in data_fields(ga.GAParams))
FLAT_FIELDS = (
    *_GA_DATA,
    "init_std",
    "bound_mm_s",
    *(n for n in GA_FIELDS if n not in _GA_DATA),
    "num_generations",
    "budget_robot_steps",
    "seed",
)
"""The flat spelling of :class:`GASettings` (the TOML's ``[ga]`` keys, the
``ga.*`` field paths and, in this order, its :meth:`~GASettings.describe`)."""

# The sweep's GA: the defaults of GAParams but for these, the sweep's own.
_SWEEP_GA = ga.GAParams(mutation_std=10.0, population_size=16)


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class GASettings:
    """A per-row GA run on the avoidance conclusions (evaluator ``"ga"``).

    Each row runs :mod:`kdiff.optim.ga.core` on the 54 avoidance conclusions, minimising
    :func:`kdiff.optim.objective.conclusion_cost` of its own scenario, seeded with the
    configuration's conclusions; the row's metrics are those of the best
    conclusions found. The GA's own hyper-parameters are a
    :class:`kdiff.optim.ga.core.GAParams`; the fields here are the sweep's. Field paths
    and
    the TOML's ``[ga]`` table spell them flat (:data:`FLAT_FIELDS`,
    :meth:`from_flat`): ``ga.mutation_std`` is ``ga.params.mutation_std``.

    Attributes:
        params: ``mutation_std`` (absolute, mm/s), ``mutation_rate``,
            ``crossover_rate``, ``blend_alpha`` (traced) and
            ``population_size`` ``P``, ``num_elites`` ``E``,
            ``tournament_size`` (static). Default: GAParams' defaults but
            ``mutation_std=10`` mm/s and ``population_size=16``. Its bounds
            are unused (leave them infinite): ``bound_mm_s`` sets them.
        init_std: spread of the initial population around the seed, mm/s.
        bound_mm_s: conclusions are clipped to ``[-bound, bound]`` mm/s.
        num_generations: generations when ``budget_robot_steps`` is 0 (static).
        budget_robot_steps: if > 0, a fixed budget of simulated robot-steps per
            row: ``num_generations = (B // max_steps - P) // (P - E)``, so that
            ``evaluations * max_steps`` (``P + G (P - E)`` rollouts of
            ``max_steps``) stays within ``B`` whatever ``P`` is (static).
        seed: base of the row keys ``fold_in(fold_in(key(seed), point),
            scenario)`` (static).
    """

    params: ga.GAParams = _SWEEP_GA
    init_std: float = 10.0
    bound_mm_s: float = 300.0
    num_generations: int = static_field(10)
    budget_robot_steps: int = static_field(0)
    seed: int = static_field(0)

    def __post_init__(self):
        if not isinstance(self.params, ga.GAParams):
            raise SweepError(f"ga.params must be a GAParams, got {self.params!r}")
        for bound in ("lower", "upper"):
            value = concrete_float(getattr(self.params, bound))
            if value is not None and abs(value) != math.inf:
                raise SweepError(
                    f"ga.params.{bound} is set by ga.bound_mm_s, got {value!r}"
                )
        _check_flat(self.describe())

    @classmethod
    def from_flat(cls, **fields) -> GASettings:
        """From the flat spelling (:data:`FLAT_FIELDS`; the rest default).

        Every field is checked (:class:`SweepError` naming ``ga.<name>``)
        before the :class:`kdiff.optim.ga.core.GAParams` is built.
        """
        unknown = [k for k in fields if k not in FLAT_FIELDS]
        if unknown:
            raise TypeError(f"GASettings has no field {unknown[0]!r}")
        _check_flat(GASettings().describe() | fields)
        ga_fields = {k: v for k, v in fields.items() if k in GA_FIELDS}
        own = {k: v for k, v in fields.items() if k not in GA_FIELDS}
        return cls(dataclasses.replace(_SWEEP_GA, **ga_fields), **own)

    def describe(self) -> dict:
        """The flat fields in :data:`FLAT_FIELDS` order: the sweep's record of
        its GA (part of :meth:`kdiff.sweep.spec.SweepSpec.fingerprint`)."""
        return {
            name: getattr(self.params if name in GA_FIELDS else self, name)
            for name in FLAT_FIELDS
        }

    def generations(self, max_steps: int) -> int:
        """Generations actually run (see ``budget_robot_steps``)."""
        if self.budget_robot_steps <= 0:
            return int(self.num_generations)
        population_size = self.params.population_size
        evaluations = self.budget_robot_steps // max_steps
        children = population_size - self.params.num_elites
        if evaluations < population_size:
            raise SweepError(
                f"ga.budget_robot_steps={self.budget_robot_steps} is less than one "
                f"population ({population_size} x {max_steps} steps)"
            )
        return int((evaluations - population_size) // children)

    def bounded_params(self) -> ga.GAParams:
        """:attr:`params` with the bounds ``[-bound_mm_s, bound_mm_s]``."""
        return dataclasses.replace(
            self.params, lower=-self.bound_mm_s, upper=self.bound_mm_s
        )


def _check_flat(values: dict) -> None:
    """The sweep's checks of the flat GA fields, one SweepError naming one."""
    for name in ("mutation_std", "blend_alpha", "init_std", "bound_mm_s"):
        check_number(f"ga.{name}", values[name], 0.0)
    for name in ("mutation_rate", "crossover_rate"):
        check_number(f"ga.{name}", values[name], 0.0, 1.0)
    check_int("ga.population_size", values["population_size"], 2, MAX_SIZE)
    check_int("ga.num_elites", values["num_elites"], 0)
    if values["num_elites"] >= values["population_size"]:
        raise SweepError(
            f"ga.num_elites must be < ga.population_size "
            f"({values['population_size']}), got {values['num_elites']!r}"
        )
    check_int("ga.tournament_size", values["tournament_size"], 1, MAX_SIZE)
    check_int("ga.num_generations", values["num_generations"], 0, MAX_SIZE)
    check_int("ga.budget_robot_steps", values["budget_robot_steps"], 0, 2**63 - 1)
    check_int("ga.seed", values["seed"], 0, MAX_SEED)


def canonical_attrs(root: str, attrs: tuple[str, ...]) -> tuple[str, ...]:
    """A path's attributes with the flat GA spelling expanded:
    ``ga.mutation_std`` is ``ga.params.mutation_std`` (:data:`GA_FIELDS`)."""
    if root == "ga" and attrs and attrs[0] in GA_FIELDS:
        return ("params", *attrs)
    return attrs


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["config", "scenario", "online", "ga"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class SweepTarget:
    """Everything a row's evaluation reads: the namespace of field paths."""

    config: Config
    scenario: Scenario
    online: OnlineSettings = OnlineSettings()
    ga: GASettings = GASettings()


ROOTS = tuple(f.name for f in dataclasses.fields(SweepTarget))
