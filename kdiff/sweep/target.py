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

import jax

from kdiff import ga, online
from kdiff.config import Config
from kdiff.scenario import Scenario
from kdiff.sweep.checks import SweepError, check_int, check_number


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["eps"],
    meta_fields=["method", "adapt"],
)
@dataclasses.dataclass(frozen=True)
class OnlineSettings:
    """Settings of the online gradient rule (:func:`kdiff.online.online_rollout`).

    Attributes:
        eps: step of eq. (9)-(10), >= 0, in 1/s^2 (traced: sweepable).
        method: gradient, ``"autodiff"``, ``"analytic"`` or ``"paper"`` (static).
        adapt: controllers adapted, a subset of ``("avoid", "goal")`` (static;
            the spelling of the spec and its fingerprint, :attr:`selection` the
            :class:`kdiff.online.Adapt` it selects).
    """

    eps: float = 0.0
    method: str = "autodiff"
    adapt: tuple[str, ...] = ("avoid", "goal")

    def __post_init__(self):
        from kdiff import gradients

        if self.method not in gradients.GRADIENT_METHODS:
            raise SweepError(
                f"online.method must be one of {gradients.GRADIENT_METHODS}, "
                f"got {self.method!r}"
            )
        adapt = (self.adapt,) if isinstance(self.adapt, str) else tuple(self.adapt)
        known = online.ADAPTABLE.names
        if not adapt or any(a not in known for a in adapt):
            raise SweepError(
                f"online.adapt must be a subset of {known}, got {self.adapt!r}"
            )
        object.__setattr__(self, "adapt", adapt)
        check_number("online.eps", self.eps, 0.0)

    @property
    def selection(self) -> online.Adapt:
        """``adapt`` as the online rule's typed selector."""
        return online.Adapt.from_names(self.adapt)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "mutation_std",
        "mutation_rate",
        "crossover_rate",
        "blend_alpha",
        "init_std",
        "bound_mm_s",
    ],
    meta_fields=[
        "population_size",
        "num_elites",
        "tournament_size",
        "num_generations",
        "budget_robot_steps",
        "seed",
    ],
)
@dataclasses.dataclass(frozen=True)
class GASettings:
    """A per-row GA run on the avoidance conclusions (evaluator ``"ga"``).

    Each row runs :mod:`kdiff.ga` on the 54 avoidance conclusions, minimising
    :func:`kdiff.objective.conclusion_cost` of its own scenario, seeded with the
    configuration's conclusions; the row's metrics are those of the best
    conclusions found.

    Attributes:
        mutation_std: absolute mutation std, mm/s (traced).
        mutation_rate: per-gene mutation probability (traced).
        crossover_rate: BLX crossover probability (traced).
        blend_alpha: BLX alpha (traced).
        init_std: spread of the initial population around the seed, mm/s.
        bound_mm_s: conclusions are clipped to ``[-bound, bound]`` mm/s.
        population_size: ``P`` (static).
        num_elites: ``E`` (static).
        tournament_size: (static).
        num_generations: generations when ``budget_robot_steps`` is 0 (static).
        budget_robot_steps: if > 0, a fixed budget of simulated robot-steps per
            row: ``num_generations = (B // max_steps - P) // (P - E)``, so that
            ``evaluations * max_steps`` (``P + G (P - E)`` rollouts of
            ``max_steps``) stays within ``B`` whatever ``P`` is (static).
        seed: base of the row keys ``fold_in(fold_in(key(seed), point),
            scenario)`` (static).
    """

    mutation_std: float = 10.0
    mutation_rate: float = 0.1
    crossover_rate: float = 0.9
    blend_alpha: float = 0.5
    init_std: float = 10.0
    bound_mm_s: float = 300.0
    population_size: int = 16
    num_elites: int = 2
    tournament_size: int = 3
    num_generations: int = 10
    budget_robot_steps: int = 0
    seed: int = 0

    def __post_init__(self):
        for name in ("mutation_std", "blend_alpha", "init_std", "bound_mm_s"):
            check_number(f"ga.{name}", getattr(self, name), 0.0)
        for name in ("mutation_rate", "crossover_rate"):
            check_number(f"ga.{name}", getattr(self, name), 0.0, 1.0)
        check_int("ga.population_size", self.population_size, 2)
        check_int("ga.num_elites", self.num_elites, 0)
        if self.num_elites >= self.population_size:
            raise SweepError(
                f"ga.num_elites must be < ga.population_size "
                f"({self.population_size}), got {self.num_elites!r}"
            )
        check_int("ga.tournament_size", self.tournament_size, 1)
        check_int("ga.num_generations", self.num_generations, 0)
        check_int("ga.budget_robot_steps", self.budget_robot_steps, 0)
        check_int("ga.seed", self.seed, 0)

    def generations(self, max_steps: int) -> int:
        """Generations actually run (see ``budget_robot_steps``)."""
        if self.budget_robot_steps <= 0:
            return int(self.num_generations)
        evaluations = self.budget_robot_steps // max_steps
        children = self.population_size - self.num_elites
        if evaluations < self.population_size:
            raise SweepError(
                f"ga.budget_robot_steps={self.budget_robot_steps} is less than one "
                f"population ({self.population_size} x {max_steps} steps)"
            )
        return int((evaluations - self.population_size) // children)

    def params(self) -> ga.GAParams:
        return ga.GAParams(
            mutation_std=self.mutation_std,
            mutation_rate=self.mutation_rate,
            crossover_rate=self.crossover_rate,
            blend_alpha=self.blend_alpha,
            lower=-self.bound_mm_s,
            upper=self.bound_mm_s,
            population_size=self.population_size,
            num_elites=self.num_elites,
            tournament_size=self.tournament_size,
        )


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
