"""Online gradient adaptation of the rule conclusions during a rollout.

Implements the paper's online rule, eq. (8)-(10) of section 4.2, in closed
loop: at every sample period ``k`` the robot reads its sensors, the rule bases
fire, the conclusions are moved one gradient step

    C <- C - eps dJ/dC,    J = 1/2 |(x_{k+1}, y_{k+1}) - target|^2     (8)-(10)

and the *updated* conclusions command the wheel speeds that take the robot to
pose ``k + 1``. The gradient is :func:`kdiff.model.gradients.conclusion_gradients`
(``method`` = ``"autodiff"``, ``"analytic"`` or ``"paper"``, eq. (12)/(14) as
printed), so it uses the paper's heading-first kinematics and ignores the
speed clip, whatever ``config.robot`` integrates with.

Only the controller that acts is adapted: both rule bases are treated as one
joint rule base whose normalised strengths are ``w * firing_avoid`` and
``(1 - w) * firing_goal`` (``w`` the avoidance weight of
:func:`kdiff.model.controllers.gate_weight`), which sum to one and reproduce the
commanded speed exactly. With the hard gate ``w`` is 0 or 1, so the inactive
controller's gradient is exactly zero; with the smooth gate each controller
is adapted in proportion to its share. ``adapt`` (:class:`Adapt`) restricts
the update to the avoidance or the goal-seeking rule base, or both.

Everything else (sensors, switch, speed clip, termination, the frozen state
after it, the metrics) is the code path of :func:`kdiff.sim.rollout`: the
update runs inside :func:`kdiff.sim.adaptive_rollout`, so with ``eps = 0`` the
trajectory and metrics are identical to a plain rollout.

:func:`online` is the paper's use of the rule as an optimiser
(:class:`kdiff.optim.Optimizer`, driven by :func:`kdiff.optim.run`): over a
grid of step sizes, ``episodes`` adapting runs per step size, each starting
from the conclusions the previous one ended with; a run is judged by the
distance it travelled *while* adapting (as in the paper's Table 2), and only
a run that reaches the target without collision counts.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdiff import sim
from kdiff.config import Config, with_conclusions
from kdiff.model import controllers, fuzzy, gradients, robot, sensors
from kdiff.model.controllers import Conclusions
from kdiff.optim import base, driver
from kdiff.world.scenario import Scenario


@dataclasses.dataclass(frozen=True)
class Adapt:
    """Which rule bases the online rule adapts: a static, hashable selection.

    Shaped like :class:`~kdiff.model.controllers.Conclusions`, one bool a rule base
    (``Adapt.of(x0)`` selects those an ``x0`` holds); a static argument of the
    traced functions (``jax.jit`` hashes it).

    Attributes:
        avoid: adapt the obstacle-avoidance conclusions.
        goal: adapt the goal-seeking conclusions.
    """

    avoid: bool = True
    goal: bool = True

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, bool):
                raise ValueError(f"Adapt.{f.name} must be a bool, got {value!r}")

    @classmethod
    def of(cls, conclusions: Conclusions) -> Adapt:
        """The rule bases present (not None) in ``conclusions``."""
        return cls(conclusions.avoid is not None, conclusions.goal is not None)

    @classmethod
    def from_names(cls, names: str | Sequence[str]) -> Adapt:
        """From rule-base names (``"avoid"``, ``("avoid", "goal")``...).

        Raises:
            ValueError: a name that is not a rule base's, naming ``adapt``.
        """
        names = (names,) if isinstance(names, str) else tuple(names)
        known = tuple(f.name for f in dataclasses.fields(cls))
        if any(n not in known for n in names):
            raise ValueError(f"adapt must be a subset of {known}, got {names!r}")
        return cls(**{k: k in names for k in known})

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the rule bases selected, in field order."""
        return tuple(f.name for f in dataclasses.fields(self) if getattr(self, f.name))


ADAPTABLE = Adapt()
"""Both rule bases: the default selection; ``ADAPTABLE.names`` are all the
rule bases the online rule can adapt."""


def _check_adapt(adapt) -> Adapt:
    if not isinstance(adapt, Adapt):
        raise ValueError(
            f"adapt must be an online.Adapt(avoid=..., goal=...), got {adapt!r} "
            "(Adapt.from_names reads rule-base names)"
        )
    return adapt


def adapted_conclusions(
    pose: robot.Pose,
    target: jax.Array,
    readings: jax.Array,
    ranges: jax.Array,
    params: controllers.ControllerParams,
    robot_params: robot.RobotParams,
    eps: jax.Array,
    method: str = "autodiff",
    adapt: Adapt = ADAPTABLE,
    as_printed: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """One application of eq. (9)-(10) at a pose: the updated conclusions.

    Args:
        pose: robot pose at step k.
        target: ``(x_mm, y_mm)``, shape (2,).
        readings: raw controller inputs ``(d_g, d_a, d_d)`` in mm, shape (3,).
        ranges: range of each input, mm, shape (3,).
        params: both controllers, with the current conclusions.
        robot_params: ``dt_s`` and ``wheel_base_mm`` enter the gradient.
        eps: step size, >= 0, in (mm/s) / (mm^2 / (mm/s)) = 1/s^2.
        method: ``"autodiff"``, ``"analytic"`` or ``"paper"`` (static).
        adapt: which controllers may change (static, :class:`Adapt`).
        as_printed: use eq. (10) literally, ``C_G`` updated with ``dJ/dC_D``.

    Returns:
        ``(avoid_conclusions, goal_conclusions)``, shapes ``(R_avoid, 2)`` and
        ``(R_goal, 2)``.
    """
    goal_in = controllers.goal_inputs(pose, target)
    if params.ignore_beyond_target:
        readings = jnp.where(readings < goal_in[1], readings, ranges)
    f_goal = fuzzy.firing_strengths(params.goal, goal_in)
    f_avoid = fuzzy.firing_strengths(params.avoid, readings)
    w = controllers.gate_weight(readings, ranges, params)
    n_avoid = params.avoid.num_rules
    firing = jnp.concatenate([w * f_avoid, (1.0 - w) * f_goal])
    c = jnp.concatenate([params.avoid.conclusions, params.goal.conclusions])
    g_left, g_right = gradients.conclusion_gradients(
        pose, target, firing, c[:, 0], c[:, 1], robot_params, method
    )
    mask = jnp.concatenate(
        [
            jnp.full(n_avoid, float(adapt.avoid), c.dtype),
            jnp.full(params.goal.num_rules, float(adapt.goal), c.dtype),
        ]
    )
    new_left, new_right = gradients.online_update(
        c[:, 0], c[:, 1], (g_left * mask, g_right * mask), eps, as_printed
    )
    new = jnp.stack([new_left, new_right], axis=-1)
    return new[:n_avoid], new[n_avoid:]


def online_rollout(
    config: Config,
    scenario: Scenario,
    eps: float | jax.Array,
    method: str = "autodiff",
    adapt: Adapt = ADAPTABLE,
    as_printed: bool = False,
) -> tuple[sim.Trajectory, sim.Metrics, controllers.ControllerParams]:
    """A rollout in which the acting controller's conclusions adapt online.

    Args:
        config: the configuration; its conclusions are the starting point.
        scenario: one scenario (vmap to batch).
        eps: gradient step of eq. (9)-(10), >= 0 (traced: vmap over it).
        method: gradient used in the update, see
            :func:`kdiff.model.gradients.conclusion_gradients` (static).
        adapt: controllers whose conclusions are updated (static,
            :class:`Adapt`).
        as_printed: eq. (10) literally (static).

    Returns:
        ``(trajectory, metrics, controller)``: as :func:`kdiff.sim.rollout`,
        plus the controllers with the conclusions reached at the end (frozen
        once the episode is over). ``trajectory.wheel_speeds`` are the speeds
        commanded by the updated conclusions.
    """
    if method not in gradients.GRADIENT_METHODS:
        raise ValueError(
            f"method must be one of {gradients.GRADIENT_METHODS}, got {method!r}"
        )
    adapt = _check_adapt(adapt)
    if isinstance(eps, int | float) and not eps >= 0:
        raise ValueError(f"eps must be >= 0, got {eps!r}")
    ranges = sensors.input_ranges(config.sensors)

    def update(ctrl, pose, readings):
        avoid_c, goal_c = adapted_conclusions(
            pose,
            scenario.target,
            readings,
            ranges,
            ctrl,
            config.robot,
            eps,
            method,
            adapt,
            as_printed,
        )
        return controllers.with_conclusions(
            ctrl, controllers.Conclusions(avoid_c, goal_c)
        )

    return sim.adaptive_rollout(config, scenario, update)


class OnlineState(NamedTuple):
    """State of :func:`online` after ``episode`` adapting runs."""

    current: Conclusions  # where the next run starts
    x0: Conclusions  # where each step size's first run starts
    best: Conclusions  # start conclusions of the shortest successful run
    best_cost: jax.Array  # shape=(), its distance in mm (inf: none yet)
    episode: jax.Array  # shape=(), int32
    robot_steps: jax.Array  # shape=(), float32


def _online_init(key: jax.Array, x0: Conclusions) -> OnlineState:
    """The state before the first adapting run (module-level: a Partial)."""
    del key  # deterministic
    if not isinstance(x0, Conclusions):
        # Eq. (12)/(14) are derivatives in the conclusions: no rule for the
        # memberships of a kdiff.model.learnable.Learnable.
        raise ValueError(
            "the online rule adapts Conclusions only (eq. (12)/(14)), got "
            f"{type(x0).__name__}"
        )
    dtype = jax.tree_util.tree_leaves(x0)[0].dtype
    return OnlineState(
        current=x0,
        x0=x0,
        best=x0,
        best_cost=jnp.asarray(jnp.inf, dtype),
        episode=jnp.asarray(0, jnp.int32),
        robot_steps=jnp.asarray(0.0, jnp.float32),
    )


@functools.cache
def _online_kernel(method: str, as_printed: bool, episodes: int, max_steps: int):
    def step(config, scenario, eps_grid, key, state):
        del key  # deterministic
        start = jax.tree_util.tree_map(
            lambda a, b: jnp.where(state.episode % episodes == 0, a, b),
            state.x0,
            state.current,
        )
        eps = eps_grid[state.episode // episodes]
        cfg = with_conclusions(config, start)
        _, metrics, ctrl = online_rollout(
            cfg, scenario, eps, method, Adapt.of(start), as_printed
        )
        ok = metrics.reached & ~metrics.collided
        cost = jnp.where(ok, metrics.path_length_mm, jnp.inf)
        better = cost < state.best_cost
        new = OnlineState(
            current=Conclusions.of(
                ctrl, avoid=start.avoid is not None, goal=start.goal is not None
            ),
            x0=state.x0,
            best=jax.tree_util.tree_map(
                lambda a, b: jnp.where(better, a, b), start, state.best
            ),
            best_cost=jnp.minimum(cost, state.best_cost),
            episode=state.episode + 1,
            robot_steps=state.robot_steps + max_steps,
        )
        return new, base.StepInfo(cost, new.best_cost, new.robot_steps)

    return step


def online(
    config: Config,
    scenario: Scenario,
    *,
    eps_grid: tuple[float, ...],
    episodes: int = 1,
    method: str = "autodiff",
    as_printed: bool = False,
) -> base.Optimizer:
    """The online rule over a grid of step sizes, as an optimiser.

    Step ``i`` is one adapting run (:func:`online_rollout`) with
    ``eps_grid[i // episodes]``, starting from ``x0`` when ``i % episodes ==
    0`` and otherwise from where run ``i - 1`` ended; run it for
    ``len(eps_grid) * episodes`` steps. Its cost is the path length of the run
    if it reached the target without collision, else ``inf``; the best
    conclusions are those the best run *started* from (the rule's distance is
    that of the run during which it adapted).

    Args:
        config: the configuration (its conclusions outside ``x0`` are kept).
        scenario: one scenario.
        eps_grid: step sizes, each >= 0.
        episodes: adapting runs per step size, >= 1.
        method: gradient of the update (:data:`kdiff.model.gradients.GRADIENT_METHODS`).
        as_printed: eq. (10) literally.
    """
    if method not in gradients.GRADIENT_METHODS:
        raise ValueError(
            f"method must be one of {gradients.GRADIENT_METHODS}, got {method!r}"
        )
    episodes = driver.check_count("episodes", episodes)
    eps_grid = tuple(float(e) for e in eps_grid)
    if not eps_grid or not all(e >= 0 for e in eps_grid):
        raise ValueError(f"eps_grid must be non-empty and >= 0, got {eps_grid!r}")
    max_steps = config.sim.max_steps

    init = jax.tree_util.Partial(_online_init)
    step = jax.tree_util.Partial(
        _online_kernel(method, as_printed, episodes, max_steps),
        config,
        scenario,
        jnp.asarray(eps_grid),
    )
    settings = {
        "eps_grid": list(eps_grid),
        "episodes": episodes,
        "method": method,
        "as_printed": as_printed,
    }
    return base.Optimizer(
        init, step, lambda s: (s.best, s.best_cost), "online", settings
    )
