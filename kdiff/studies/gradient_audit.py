"""Audit of the paper's conclusion gradients, eq. (12)/(14), against autodiff.

Checks :func:`kdiff.model.gradients.conclusion_gradients` on states drawn from the
real controllers: for each *population* (the avoidance rule base of the
short-sensor and long-sensor presets on sensor readings uniform in
``[0, range]``, and the goal-seeking rule base on uniform heading errors and
distances) it samples a pose, a target, the normalised firing strengths and
conclusions equal to the preset's defaults plus Gaussian perturbations, and
compares

- ``analytic`` vs ``autodiff``: the hand derivative must agree to rounding;
- ``paper`` vs ``autodiff``: relative error, cosine similarity, sign
  agreement per component, and the ratio of the dropped speed term to the
  kept heading term (see the :mod:`kdiff.model.gradients` docstring);
- the effect of using either gradient in the update (9)-(10): the criterion
  (8) after one step ``C <- C - eps dJ/dC`` from the same state;
- the closed loop: :func:`kdiff.optim.online.online_rollout` on the paper's
  Table 2 scenarios (:func:`kdiff.paper.table2`) with either gradient
  (:func:`closed_loop`).

:func:`audit_gradients` runs all of it and returns plain arrays and numbers;
turning them into the CSV, Markdown and figure of results/gradient_check.* is
the job of ``experiments/gradient_check.py`` and its report step.

Relative errors are per state, on the concatenated ``(dJ/dc_left,
dJ/dc_right)`` vector: ``|g - g_ref|_2 / |g_ref|_2``. Everything here runs in
the dtype of its inputs; call it under ``jax.enable_x64(True)`` for the
rounding-level comparison.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from kdiff import paper
from kdiff.config import Config, preset
from kdiff.model import controllers, fuzzy, gradients, sensors
from kdiff.model.robot import Pose, RobotParams
from kdiff.optim.online import ADAPTABLE, Adapt, online_rollout
from kdiff.sim import metrics_batch
from kdiff.world import scenario

EPS_VALUES = (1.0, 10.0, 100.0, 1000.0)
CLOSED_LOOP_EPS = (1.0, 10.0, 100.0)
_TINY = 1e-300


class Population(NamedTuple):
    """A rule base and how its inputs are drawn."""

    name: str
    kind: str  # "avoid": readings uniform in [0, range]; "goal": (error, distance)
    rule_base: fuzzy.FuzzyParams
    input_ranges_mm: tuple[float, ...]  # avoid: range of each input


class States(NamedTuple):
    """A batch of gradient states; leading axis N."""

    pose: jax.Array  # shape=(N, 3): x_mm, y_mm, heading_rad
    target: jax.Array  # shape=(N, 2), mm
    firing: jax.Array  # shape=(N, R), normalised, rows sum to 1
    c_left: jax.Array  # shape=(N, R), mm/s
    c_right: jax.Array  # shape=(N, R), mm/s


def populations(
    config: Config | None = None, long_config: Config | None = None
) -> tuple[Population, ...]:
    """The three populations: short-sensor avoidance, long-sensor, goal seeking.

    Args:
        config: short-sensor configuration (default ``kdiff.preset("paper")``).
        long_config: long-sensor configuration (default
            ``kdiff.preset("paper", "long")``).
    """
    config = preset("paper") if config is None else config
    long_config = preset("paper", "long") if long_config is None else long_config

    def ranges(cfg):
        return tuple(float(r) for r in np.asarray(sensors.input_ranges(cfg.sensors)))

    return (
        Population("avoid_short", "avoid", config.controller.avoid, ranges(config)),
        Population(
            "avoid_long", "avoid", long_config.controller.avoid, ranges(long_config)
        ),
        Population("goal", "goal", config.controller.goal, ()),
    )


def sample_states(
    key: jax.Array,
    population: Population,
    num: int,
    *,
    arena_mm: float = 600.0,
    perturb_mm_s: float = 30.0,
    goal_distance_mm: tuple[float, float] = (20.0, 600.0),
) -> States:
    """Random states whose firing strengths come from the population's rule base.

    Poses are uniform in ``[0, arena_mm]^2 x [-pi, pi)``. For ``"avoid"`` the
    target is uniform in the arena and the readings uniform in ``[0, range]``
    (the obstacle geometry is not sampled: any reading is possible). For
    ``"goal"`` the heading error is uniform in ``[-pi, pi)`` and the distance
    uniform in ``goal_distance_mm``; the target is placed accordingly, so the
    firing is the controller's at that pose. Conclusions are the rule base's
    plus independent ``N(0, perturb_mm_s^2)`` perturbations.
    """
    if population.kind not in ("avoid", "goal"):
        raise ValueError(
            f"population.kind must be avoid or goal, got {population.kind!r}"
        )
    ranges = jnp.asarray(population.input_ranges_mm or (0.0,))
    return _sample_states(
        key,
        population.rule_base,
        ranges.astype(population.rule_base.conclusions.dtype),
        population.kind,
        num,
        float(arena_mm),
        float(perturb_mm_s),
        tuple(float(d) for d in goal_distance_mm),
    )


@functools.partial(jax.jit, static_argnums=(3, 4, 5, 6, 7))
def _sample_states(
    key, rb, ranges, kind, num, arena_mm, perturb_mm_s, goal_distance_mm
) -> States:
    dtype = rb.conclusions.dtype
    k_pose, k_target, k_in, k_left, k_right = jax.random.split(key, 5)
    lo = jnp.array([0.0, 0.0, -jnp.pi], dtype)
    hi = jnp.array([arena_mm, arena_mm, jnp.pi], dtype)
    pose = jax.random.uniform(k_pose, (num, 3), dtype, lo, hi)
    if kind == "avoid":
        target = jax.random.uniform(k_target, (num, 2), dtype, 0.0, arena_mm)
        readings = jax.random.uniform(k_in, (num, ranges.shape[0]), dtype) * ranges
        firing = jax.vmap(functools.partial(fuzzy.firing_strengths, rb))(readings)
    else:
        u = jax.random.uniform(k_in, (num, 2), dtype)
        error = jnp.pi * (2.0 * u[:, 0] - 1.0)
        dist = (
            goal_distance_mm[0] + (goal_distance_mm[1] - goal_distance_mm[0]) * u[:, 1]
        )
        bearing = pose[:, 2] + error
        target = pose[:, :2] + dist[:, None] * jnp.stack(
            [jnp.cos(bearing), jnp.sin(bearing)], -1
        )

        def goal_firing(p, t):
            x = controllers.goal_inputs(Pose(p[0], p[1], p[2]), t)
            return fuzzy.firing_strengths(rb, x)

        firing = jax.vmap(goal_firing)(pose, target)
    shape = (num, rb.num_rules)
    c_left = rb.conclusions[:, 0] + perturb_mm_s * jax.random.normal(
        k_left, shape, dtype
    )
    c_right = rb.conclusions[:, 1] + perturb_mm_s * jax.random.normal(
        k_right, shape, dtype
    )
    return States(pose, target, firing, c_left, c_right)


@functools.partial(jax.jit, static_argnames="method")
def batch_gradients(
    states: States, robot: RobotParams, method: str
) -> tuple[jax.Array, jax.Array]:
    """``conclusion_gradients`` over a batch: two arrays of shape (N, R)."""
    fn = functools.partial(gradients.conclusion_gradients, robot=robot, method=method)
    return jax.vmap(fn)(*states)


@jax.jit
def batch_cost(states: States, robot: RobotParams) -> jax.Array:
    """Eq. (8) at the next pose for each state, shape (N,), mm^2."""
    return jax.vmap(functools.partial(gradients.next_step_cost, robot=robot))(*states)


def _relative_error(g: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.linalg.norm(g - ref, axis=-1) / np.maximum(
        np.linalg.norm(ref, axis=-1), _TINY
    )


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.sum(a * b, axis=-1) / np.maximum(den, _TINY)


@functools.partial(jax.jit, static_argnames="as_printed")
def _updated_cost_jit(states, grads, eps, robot, as_printed):
    update = functools.partial(gradients.online_update, eps=eps, as_printed=as_printed)
    left, right = jax.vmap(update)(states.c_left, states.c_right, grads)
    cost = functools.partial(gradients.next_step_cost, robot=robot)
    return jax.vmap(cost)(*states._replace(c_left=left, c_right=right))


def _updated_cost(states, grads, eps, robot, as_printed=False):
    """Eq. (8) after one step (9)-(10) from each state, shape (N,)."""
    eps = jnp.asarray(eps, states.c_left.dtype)
    return np.asarray(_updated_cost_jit(states, grads, eps, robot, as_printed))


def gradient_metrics(
    states: States, robot: RobotParams, eps_values: Sequence[float] = EPS_VALUES
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Compare the three methods on one batch of states.

    Returns:
        ``(metrics, arrays)``: scalar metrics by name, and per-state arrays
        (``autodiff``, ``analytic``, ``paper`` of shape (N, 2R); ``rel_err_*``,
        ``cosine`` of shape (N,)) for plots.
    """
    g = {m: batch_gradients(states, robot, m) for m in gradients.GRADIENT_METHODS}
    flat = {m: np.concatenate([np.asarray(a) for a in g[m]], -1) for m in g}
    ad, an, pa = flat["autodiff"], flat["analytic"], flat["paper"]
    n_rules = ad.shape[-1] // 2
    err_an = _relative_error(an, ad)
    err_pa = _relative_error(pa, ad)
    cos = _cosine(pa, ad)
    agree = np.sign(pa) == np.sign(ad)
    # Analytic split: dJ/dc_left = w (s + h), dJ/dc_right = w (s - h).
    speed = 0.5 * (an[:, :n_rules] + an[:, n_rules:])
    heading = 0.5 * (an[:, :n_rules] - an[:, n_rules:])
    term_ratio = np.linalg.norm(speed, axis=-1) / np.maximum(
        np.linalg.norm(heading, axis=-1), _TINY
    )
    metrics = {
        "num_states": float(ad.shape[0]),
        "num_rules": float(n_rules),
        "analytic_vs_autodiff_max_rel_err": float(np.max(err_an)),
        "analytic_vs_autodiff_median_rel_err": float(np.median(err_an)),
        "paper_vs_autodiff_median_rel_err": float(np.median(err_pa)),
        "paper_vs_autodiff_mean_rel_err": float(np.mean(err_pa)),
        "paper_vs_autodiff_max_rel_err": float(np.max(err_pa)),
        "paper_vs_autodiff_cosine_mean": float(np.mean(cos)),
        "paper_vs_autodiff_cosine_median": float(np.median(cos)),
        "paper_vs_autodiff_cosine_min": float(np.min(cos)),
        "paper_vs_autodiff_cosine_negative_fraction": float(np.mean(cos < 0)),
        "paper_vs_autodiff_sign_agreement": float(np.mean(agree)),
        "paper_vs_autodiff_sign_agreement_left": float(np.mean(agree[:, :n_rules])),
        "paper_vs_autodiff_sign_agreement_right": float(np.mean(agree[:, n_rules:])),
        "paper_to_autodiff_norm_ratio_median": float(
            np.median(np.linalg.norm(pa, axis=-1) / np.linalg.norm(ad, axis=-1))
        ),
        "speed_to_heading_term_ratio_median": float(np.median(term_ratio)),
    }
    j0 = np.asarray(batch_cost(states, robot))
    for eps in eps_values:
        after = {
            "autodiff": _updated_cost(states, g["autodiff"], eps, robot),
            "paper": _updated_cost(states, g["paper"], eps, robot),
            "autodiff_eq10_as_printed": _updated_cost(
                states, g["autodiff"], eps, robot, as_printed=True
            ),
        }
        tag = f"eps{eps:g}"
        for name, j in after.items():
            rel = (j - j0) / np.maximum(j0, _TINY)
            metrics[f"update_{tag}_mean_rel_change_J_{name}"] = float(np.mean(rel))
            metrics[f"update_{tag}_median_rel_change_J_{name}"] = float(np.median(rel))
            metrics[f"update_{tag}_frac_J_increases_{name}"] = float(np.mean(j > j0))
        gain_ad = j0 - after["autodiff"]
        gain_pa = j0 - after["paper"]
        metrics[f"update_{tag}_paper_share_of_autodiff_decrease_median"] = float(
            np.median(gain_pa / np.where(gain_ad == 0, _TINY, gain_ad))
        )
    arrays = {
        "autodiff": ad,
        "analytic": an,
        "paper": pa,
        "rel_err_analytic": err_an,
        "rel_err_paper": err_pa,
        "cosine": cos,
    }
    return metrics, arrays


def table2_scenarios(config: Config) -> scenario.Scenario:
    """The five scenarios of :func:`kdiff.paper.table2` as one batch.

    The start heading faces the target (our convention, the paper does not
    give it).
    """
    radius = float(np.asarray(config.robot.radius_mm))
    return scenario.stack(
        [
            scenario.make_scenario(
                r.start_mm, r.target_mm, [r.obstacle_mm], robot_radius_mm=radius
            )
            for r in paper.table2()
        ]
    )


def closed_loop(
    config: Config,
    scenarios: scenario.Scenario,
    eps_values: Sequence[float] = CLOSED_LOOP_EPS,
    methods: Sequence[str] = ("autodiff", "paper"),
    adapt: Adapt = ADAPTABLE,
) -> dict[str, dict[str, np.ndarray]]:
    """Online rule (9)-(10) in closed loop for each method and step size.

    Args:
        config: the configuration whose conclusions are adapted.
        scenarios: a batch of S scenarios.
        eps_values: E step sizes.
        methods: gradient methods.
        adapt: the rule bases to adapt (:class:`kdiff.optim.online.Adapt`).

    Returns:
        ``{"baseline": m0, method: m}`` where ``m0`` holds arrays of shape (S,)
        (``kdiff.sim.metrics_batch``) and ``m`` arrays of shape (E, S):
        ``path_length_mm``, ``reached``, ``collided``, ``steps``,
        ``final_distance_mm`` and ``diverged`` (a non-finite pose or conclusion:
        the update blew up).
    """
    eps = jnp.asarray(np.asarray(eps_values, dtype=float), scenarios.start.dtype)
    base = metrics_batch(config, scenarios)
    out = {"baseline": _metric_arrays(base, None, None)}
    for method in methods:

        def one(e, sc, method=method):
            return online_rollout(config, sc, e, method, adapt)

        fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None)))
        traj, metrics, ctrl = fn(eps, scenarios)
        out[method] = _metric_arrays(metrics, traj, ctrl)
    return out


def _metric_arrays(metrics, traj, ctrl) -> dict[str, np.ndarray]:
    res = {
        name: np.asarray(getattr(metrics, name))
        for name in ("path_length_mm", "reached", "collided", "steps")
    }
    res["final_distance_mm"] = np.asarray(metrics.final_distance_mm)
    if traj is None:
        res["diverged"] = np.zeros_like(res["reached"])
    else:
        finite = np.all(np.isfinite(np.asarray(traj.poses)), axis=(-2, -1))
        for leaf in (ctrl.avoid.conclusions, ctrl.goal.conclusions):
            finite &= np.all(np.isfinite(np.asarray(leaf)), axis=(-2, -1))
        res["diverged"] = ~finite
    return res


def audit_gradients(
    key: jax.Array,
    num_states: int,
    config: Config | None = None,
    *,
    long_config: Config | None = None,
    eps_values: Sequence[float] = EPS_VALUES,
    closed_loop_eps: Sequence[float] = CLOSED_LOOP_EPS,
    perturb_mm_s: float = 30.0,
    log: Callable[[str], None] | None = None,
) -> dict:
    """The whole audit: every population, the update effect, the closed loop.

    Args:
        key: PRNG key; one subkey per population.
        num_states: states per population.
        config: short-sensor configuration (default ``kdiff.preset("paper")``);
            its robot is used for the gradients and the closed loop.
        long_config: long-sensor configuration (default the paper preset with
            ``sensor="long"``).
        eps_values: step sizes of the one-step update comparison.
        closed_loop_eps: step sizes of the closed-loop comparison (empty: skip).
        perturb_mm_s: standard deviation of the conclusion perturbations.
        log: progress callback (e.g. ``print``).

    Returns:
        ``{"populations": {name: metrics}, "arrays": {name: per-state arrays},
        "closed_loop": closed_loop(...) or None, "settings": {...}}``.
    """
    log = log or (lambda _msg: None)
    config = preset("paper") if config is None else config
    pops = populations(config, long_config)
    keys = jax.random.split(key, len(pops))
    result = {"populations": {}, "arrays": {}, "closed_loop": None}
    for k, pop in zip(keys, pops, strict=True):
        log(
            f"[gradient_check] {pop.name}: {num_states} states, "
            f"{pop.rule_base.num_rules} rules"
        )
        states = sample_states(k, pop, num_states, perturb_mm_s=perturb_mm_s)
        metrics, arrays = gradient_metrics(states, config.robot, eps_values)
        result["populations"][pop.name] = metrics
        result["arrays"][pop.name] = arrays
    if closed_loop_eps:
        log(f"[gradient_check] closed loop: Table 2 x eps {tuple(closed_loop_eps)}")
        result["closed_loop"] = closed_loop(
            config, table2_scenarios(config), closed_loop_eps
        )
    result["settings"] = {
        "num_states": num_states,
        "eps_values": [float(e) for e in eps_values],
        "closed_loop_eps": [float(e) for e in closed_loop_eps],
        "perturb_mm_s": perturb_mm_s,
        "dtype": str(config.controller.avoid.conclusions.dtype),
        "dt_s": float(np.asarray(config.robot.dt_s)),
        "wheel_base_mm": float(np.asarray(config.robot.wheel_base_mm)),
        "populations": {
            p.name: {
                "kind": p.kind,
                "rules": p.rule_base.num_rules,
                "ranges_mm": list(p.input_ranges_mm),
            }
            for p in pops
        },
    }
    return result
