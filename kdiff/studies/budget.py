"""Every registered optimiser at a robot-step budget: the steps that fit it.

:data:`METHODS` maps a name of :data:`kdiff.optim.OPTIMIZERS` to a spec with
the interface of :mod:`kdiff.studies.protocol`'s: the robot-steps its
``init`` simulates (``initial_robot_steps``; the warm start's counts its
Adam steps too, which :func:`fixed_steps` adds to the driver's steps),
those of one repeating step (``robot_steps_per_step``) and
``optimizer(config, scenario, num_steps, weights, x0)``.
:func:`plan` turns a budget into driver steps honestly: the most steps whose
robot-steps stay within the budget (never over it), a ValueError naming the
least budget when not even one fits. The settings are each method's
defaults in this repository: the GA of
:func:`kdiff.optim.genetic.default_ga_params` (Table 2's), the full-horizon
gradient with :func:`kdiff.optim.full_horizon.cosine_adam` decayed over the
run, and the default specs of :mod:`kdiff.studies.protocol` for the others.

A method of the registry without a spec here (the online rule, whose steps
are episodes of an eps grid; the distribution fits, which draw fresh tasks
every step) is refused by :func:`spec_of`; a spec whose method is not in the
registry is simply not offered (:func:`available`). Adding a method is one
line in :data:`METHODS`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

from kdiff import optim
from kdiff.config import Config
from kdiff.model.controllers import Conclusions
from kdiff.optim.full_horizon import cosine_adam
from kdiff.optim.genetic import default_ga_params
from kdiff.optim.objective import ObjectiveWeights, robot_steps_per_evaluation
from kdiff.optim.registry import OPTIMIZERS
from kdiff.studies import protocol
from kdiff.world.scenario import Scenario


@dataclasses.dataclass(frozen=True)
class RegistrySpec:
    """A factory of :data:`kdiff.optim.OPTIMIZERS` whose ``init`` simulates
    ``initial_rollouts`` rollouts and each step ``step_rollouts``.

    Attributes:
        name: its name in the registry (the factory is looked up there when
            the optimiser is built, so a method that is not registered yet
            costs nothing).
        initial_rollouts: rollouts of ``init`` (the GA's first population).
        step_rollouts: rollouts of one step.
        kwargs: the factory's keyword settings.
        schedule: the keyword that takes an optax schedule over the run
            (``"optimizer"``: :func:`kdiff.optim.full_horizon.cosine_adam` of
            ``learning_rate`` over the run's steps), or None.
        learning_rate: that schedule's initial rate (mm/s per step).
        params: the GA settings passed positionally (the GA's), or None.
    """

    name: str
    initial_rollouts: int
    step_rollouts: int
    kwargs: tuple[tuple[str, Any], ...] = ()
    schedule: str | None = None
    learning_rate: float = 5.0
    params: Any = None

    def initial_robot_steps(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of ``init``."""
        return self.initial_rollouts * robot_steps_per_evaluation(config, scenario)

    def robot_steps_per_step(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of one step."""
        return self.step_rollouts * robot_steps_per_evaluation(config, scenario)

    def optimizer(
        self,
        config: Config,
        scenario: Scenario,
        num_steps: int,
        weights: ObjectiveWeights = ObjectiveWeights(),
        x0: Conclusions | None = None,
    ) -> optim.Optimizer:
        """The registered factory's optimiser for ``num_steps`` steps."""
        del x0  # the driver's x0 gives the structure
        factory = OPTIMIZERS[self.name]
        kwargs = dict(self.kwargs, weights=weights)
        if self.schedule is not None:
            kwargs[self.schedule] = cosine_adam(self.learning_rate, num_steps)
        args = () if self.params is None else (self.params,)
        return factory(config, scenario, *args, **kwargs)


_GA = default_ga_params()  # Table 2's GA: 64 robots, 2 elites kept
METHODS = {
    "ga": RegistrySpec(
        "ga", _GA.population_size, _GA.population_size - _GA.num_elites, params=_GA
    ),
    "full_horizon": RegistrySpec("full_horizon", 0, 1, schedule="optimizer"),
    "k_adam": protocol.GradientSpec("k_adam"),
    "memetic": protocol.MemeticSpec("memetic"),
    "gradient_ga": protocol.GradientGASpec("gradient_ga"),
    "warm_start": protocol.WarmStartSpec("warm_start"),
    # The evolution strategies with the settings tuning chose on the paper
    # preset's random tasks (results/baselines.md): x0 first, then a
    # population (and, for the gradient ones, their gradients) a step.
    "cma_es": protocol.ESSpec("cma_es", population_size=16, sigma_mm_s=16.0),
    "sep_cma_es": protocol.ESSpec("sep_cma_es", "sep_cma_es", sigma_mm_s=8.0),
    "open_es": protocol.ESSpec(
        "open_es", "open_es", population_size=32, sigma_mm_s=16.0, learning_rate=4.0
    ),
    "guided_es": protocol.ESSpec("guided_es", "guided_es"),
    "cma_refine": protocol.ESSpec("cma_refine", "cma_refine", refine_rate_mm_s=1.0),
}


def available() -> tuple[str, ...]:
    """The methods with a spec that the registry has, sorted."""
    return tuple(sorted(n for n in METHODS if n in OPTIMIZERS))


def spec_of(name: str):
    """The spec of method ``name``, or a ValueError saying why there is none."""
    if name in OPTIMIZERS and name not in METHODS:
        raise ValueError(
            f"{name!r} is an optimiser without a robot-step budget here (its "
            f"steps are not a fixed number of rollouts); choose from "
            f"{', '.join(available())}"
        )
    if name not in METHODS or name not in OPTIMIZERS:
        raise ValueError(
            f"unknown method {name!r}; choose from {', '.join(available())}"
        )
    return METHODS[name]


class Plan(NamedTuple):
    """Driver steps that fit a budget and the robot-steps they spend."""

    num_steps: int  # driver steps, fixed ones included
    robot_steps: int  # spent by one run, <= the budget
    initial_robot_steps: int  # of init (and the fixed steps)
    robot_steps_per_step: int  # of each repeating step
    fixed_steps: int = 0  # driver steps before the repeating ones


def fixed_steps(spec) -> int:
    """Steps of ``spec`` run before its repeating ones (the warm start's
    Adam steps, :class:`kdiff.studies.protocol.WarmStartSpec`)."""
    return int(getattr(spec, "first_steps", 0))


def plan(spec, config: Config, scenario: Scenario, budget: int) -> Plan:
    """The most steps of ``spec`` within ``budget`` robot-steps (module doc).

    Raises:
        ValueError: not even one repeating step fits; names the least budget.
    """
    initial = int(spec.initial_robot_steps(config, scenario))
    per_step = int(spec.robot_steps_per_step(config, scenario))
    fits = (int(budget) - initial) // per_step
    if fits < 1:
        raise ValueError(
            f"{budget} robot-steps do not fit one step of {spec.name} here: it "
            f"needs at least {initial + per_step} ({initial} before its first "
            f"step, {per_step} a step)"
        )
    fixed = fixed_steps(spec)
    return Plan(fixed + fits, initial + fits * per_step, initial, per_step, fixed)


def robot_steps_after(plan: Plan, done: int) -> int:
    """Robot-steps spent after ``done`` driver steps of ``plan`` (0 while the
    fixed steps run: what they spend is counted with the first repeating
    step, an undercount there only)."""
    if done <= plan.fixed_steps:
        return 0
    return (
        plan.initial_robot_steps + (done - plan.fixed_steps) * plan.robot_steps_per_step
    )
