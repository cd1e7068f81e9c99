"""Long-horizon gradients: per-sample norms and directions, stabilised or not.

For each preset (short sensor), ``--perturbations`` antithetic points
``theta_0 +- sigma w`` around the default conclusions, each the gradient of
the mean episode cost over ``--tasks`` random tasks (drawn as
:func:`kdiff.optim.distribution.random_tasks` draws the distribution fit's),
through each gate of ``--gates`` (straight-through, as the first-order
distribution fit takes it, and hard), at every horizon of ``--horizons``:

1. the distribution of the per-sample gradient norms (median, p99, max),
   plain and with each option of :class:`kdiff.sim.GradientOptions`
   (truncation windows, temporal decay); per-sample clipping
   (``max_sample_norm`` of :mod:`kdiff.optim.estimators`) caps the norms, so
   its row gives the share of samples it clips;
2. the cosine to the smoothed cost's gradient (the estimator probe's
   reference: the zeroth-order estimate of the hard-gate cost from
   ``--reference-samples`` perturbations of the same sigma), of the
   per-sample gradients (median) and of their mean (the smoothed
   first-order estimate, clipping applied where it is the option);
3. a short first-order distribution fit per option
   (:func:`kdiff.optim.distribution_adam.distribution_adam`, smoothed
   first-order estimate), judged on held-out tasks: success and mean path
   excess over the geometric lower bound, against the plain fit.

One compiled program per preset and measurement serves every horizon and
option: the horizons are views of one rollout of the longest horizon (its
first H steps are an H-step rollout's: :func:`horizon_costs`), and the
options are traced values (a window of the whole horizon and a decay of 1
are the plain gradient, tests/sim/test_backprop.py).

Writes results/gradient_horizon.md, gradient_horizon.csv (one row per
preset, horizon and option), gradient_horizon_fit.csv and
gradient_horizon_provenance.json. Usage: ``python -m
experiments.gradient_horizon [--quick] [--out results]``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import kdiff
from experiments import _common
from kdiff import sim
from kdiff.analysis.outcomes import lower_bounds, summarise
from kdiff.config import with_gradient_gate
from kdiff.io import provenance
from kdiff.model.controllers import Conclusions
from kdiff.optim import distribution as dist
from kdiff.optim import estimators
from kdiff.optim.distribution_adam import distribution_adam
from kdiff.optim.objective import ObjectiveWeights, episode_cost
from kdiff.world.geometry import safe_norm

COLUMNS = (
    "preset",
    "gate",
    "horizon",
    "option",
    "norm_median",
    "norm_p99",
    "norm_max",
    "max_over_median",
    "clipped_share",
    "cosine_median",
    "cosine_mean_gradient",
)
GATES = ("straight_through", "hard", "smooth")
FIT_COLUMNS = (
    "preset",
    "option",
    "n",
    "success_rate",
    "success_lo",
    "success_hi",
    "mean_excess_pct",
    "excess_lo",
    "excess_hi",
    "validation_cost",
    "skipped_steps",
)


@dataclasses.dataclass(frozen=True)
class Option:
    """One way of taking the gradient: a window, a decay or a clipping bound."""

    name: str
    window: int | None = None
    decay: float | None = None
    clip: float | None = None

    def traced(self, horizon: int):
        """``(window, decay, clip)`` as arrays; off is the plain gradient."""
        window = horizon if self.window is None else self.window
        decay = 1.0 if self.decay is None else self.decay
        clip = np.inf if self.clip is None else self.clip
        return jnp.int32(window), jnp.float32(decay), jnp.float32(clip)


def options(args) -> list[Option]:
    out = [Option("plain")]
    out += [Option(f"window {w}", window=w) for w in args.windows]
    out += [Option(f"decay {g:g}", decay=g) for g in args.decays]
    out += [Option(f"clip {c:g}", clip=c) for c in args.clips]
    return out


def horizon_costs(trajectory, metrics, scenarios, horizons, dt_s, tol, weights):
    """Mean episode cost (P,) over the tasks at each horizon, (len(horizons), P).

    ``trajectory``/``metrics``: a population's rollout of ``max(horizons)``
    steps, leading axes (P, B). Its first H steps are those of an H-step
    rollout, so the H-step episode is the view that ends at pose
    ``min(steps, H)``: the path up to there, the flags if the episode ended
    by then, the rows up to H; its cost is
    :func:`kdiff.optim.objective.episode_cost` of that view.
    """
    poses = trajectory.poses  # (P, B, S + 1, 3)
    moves = safe_norm(poses[..., 1:, :2] - poses[..., :-1, :2])  # (P, B, S)
    out = []
    for h in horizons:
        steps = jnp.minimum(metrics.steps, h)
        ended = metrics.steps <= h
        k = jnp.arange(h)
        path = jnp.sum(jnp.where(k < steps[..., None], moves[..., :h], 0.0), -1)
        at = jnp.broadcast_to(steps[..., None, None], steps.shape + (1, 2))
        last = jnp.take_along_axis(poses[..., :2], at, axis=-2)[..., 0, :]
        rows = jax.tree_util.tree_map(lambda r, h=h: r[:, :, : h + 1], trajectory)
        valid = jnp.arange(h + 1) <= steps[..., None]
        rows = rows._replace(valid=valid)
        time_s = steps * dt_s
        reached = metrics.reached & ended
        view = sim.Metrics(
            path_length_mm=path,
            reached=reached,
            collided=metrics.collided & ended,
            steps=steps,
            time_s=time_s,
            time_to_target_s=jnp.where(reached, time_s, jnp.inf),
            min_clearance_mm=jnp.min(
                jnp.where(valid, rows.clearance_mm, jnp.inf), axis=-1
            ),
            mean_speed_mm_s=path / jnp.maximum(time_s, dt_s),
            final_distance_mm=safe_norm(last - scenarios.target[None]),
        )
        per_task = jax.vmap(episode_cost, in_axes=(0, 0, None, None))
        cost = jax.vmap(per_task, in_axes=(0, 0, None, None))
        out.append(jnp.mean(cost(rows, view, weights, tol), axis=-1))
    return jnp.stack(out)


def _costs_fn(cfg, tasks, horizons, gradient=None):
    weights = ObjectiveWeights()

    def costs(pop):
        traj, m = sim.rollout_batch(cfg, tasks, pop, gradient=gradient)
        return horizon_costs(
            traj,
            m,
            tasks,
            horizons,
            cfg.robot.dt_s,
            cfg.sim.goal_tolerance_mm,
            weights,
        )

    return costs


@functools.partial(jax.jit, static_argnames=("horizons",))
def per_sample_gradients(cfg, tasks, points, window, decay, horizons):
    """Costs (H, P) and per-sample gradients (H, P, D) at every horizon."""
    gradient = sim.GradientOptions(window=window, decay=decay)
    costs, pullback = jax.vjp(_costs_fn(cfg, tasks, horizons, gradient), points)
    eye = jnp.eye(len(horizons), dtype=costs.dtype)[:, :, None]
    cts = jnp.broadcast_to(eye, (len(horizons),) + costs.shape)
    (grads,) = jax.vmap(pullback)(cts)
    flat = jax.vmap(jax.vmap(lambda g: ravel_pytree(g)[0]))(grads)
    return costs, flat


@functools.partial(jax.jit, static_argnames=("horizons",))
def forward_costs(cfg, tasks, points, horizons):
    return _costs_fn(cfg, tasks, horizons)(points)


def reference_gradients(key, cfg, tasks, x0, args, horizons):
    """The zeroth-order estimate of the smoothed hard-gate cost per horizon,
    (H, D), and the cosine between the estimates of its two halves of pairs
    (H,): how far the reference itself is from its own limit."""
    n, chunk = args.reference_samples, args.perturbations
    points = estimators.batch_points(
        "zeroth_order", key, x0, num_samples=n, sigma=args.sigma
    )
    costs = []
    for i in range(0, n, chunk):
        part = jax.tree_util.tree_map(lambda a, i=i: a[i : i + chunk], points)
        costs.append(forward_costs(cfg, tasks, part, horizons))
    costs = np.asarray(jnp.concatenate(costs, axis=1), np.float64)  # (H, n)
    flat = np.asarray(jax.vmap(lambda p: ravel_pytree(p)[0])(points), np.float64)
    m = n // 2
    w = (flat[:m] - np.asarray(ravel_pytree(x0)[0])) / args.sigma  # (M, D)
    out, halves = [], []
    for h in range(len(horizons)):
        est = estimators.zeroth_order(
            key,
            x0,
            estimators.replay(jnp.asarray(costs[h], jnp.float32)),
            num_samples=n,
            sigma=args.sigma,
        )
        out.append(np.asarray(ravel_pytree(est.grad)[0], np.float64))
        per_pair = ((costs[h, :m] - costs[h, m:]) / (2 * args.sigma))[:, None] * w
        halves.append(_cosine(per_pair[: m // 2].mean(0), per_pair[m // 2 :].mean(0)))
    return np.stack(out), np.array(halves)


def _cosine(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b) + 1e-300
    return (a @ b) / den


def norm_rows(preset, key, cfg, tasks, x0, args, opts):
    """The CSV rows of one preset: every horizon x option."""
    horizons = tuple(args.horizons)
    k_points, k_ref = jax.random.split(key)
    points = estimators.batch_points(
        "smoothed_first_order",
        k_points,
        x0,
        num_samples=args.perturbations,
        sigma=args.sigma,
    )
    t0 = time.perf_counter()
    ref, halves = reference_gradients(k_ref, cfg, tasks, x0, args, horizons)
    print(f"  reference in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for gate in args.gates:
        rows += _gate_rows(preset, gate, cfg, tasks, points, ref, args, opts)
    for h, horizon in enumerate(horizons):
        cells = [preset, "", horizon, "reference halves"] + [""] * 6
        rows.append(cells + [f"{halves[h]:.3f}"])
    return rows


def _gate_rows(preset, gate, cfg, tasks, points, ref, args, opts):
    horizons = tuple(args.horizons)
    surrogate = with_gradient_gate(cfg, gate)
    plain, rows = None, []
    for opt in opts:
        t0 = time.perf_counter()
        if opt.clip is None or plain is None:
            window, decay, _ = opt.traced(max(horizons))
            _, flat = per_sample_gradients(
                surrogate, tasks, points, window, decay, horizons
            )
            flat = np.asarray(flat, np.float64)
            plain = flat if opt.name == "plain" else plain
        else:
            flat = plain
        for h, horizon in enumerate(horizons):
            g = flat[h]
            norms = np.asarray(estimators.sample_norms(jnp.asarray(g)))
            clipped_share = ""
            if opt.clip is not None:
                clipped_share = f"{np.mean(norms > opt.clip):.4g}"
                g = np.asarray(estimators.clip_per_sample(jnp.asarray(g), opt.clip))
                norms = np.minimum(norms, opt.clip)
            med = float(np.median(norms))
            cos = _cosine(g, ref[h])
            rows.append(
                [
                    preset,
                    gate,
                    horizon,
                    opt.name,
                    f"{med:.4g}",
                    f"{np.percentile(norms, 99):.4g}",
                    f"{norms.max():.4g}",
                    f"{norms.max() / max(med, 1e-300):.3g}",
                    clipped_share,
                    f"{np.median(cos):.3f}",
                    f"{_cosine(g.mean(axis=0), ref[h]):.3f}",
                ]
            )
        print(f"  {gate} {opt.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


@functools.partial(
    jax.jit,
    static_argnames=("steps", "num_samples", "batch_size", "sigma", "rate", "gate"),
)
def _fit(cfg, pool, validation, key, x0, window, decay, clip, **kw):
    """A first-order distribution fit with traced options (one compilation)."""
    opt = distribution_adam(
        cfg,
        pool,
        validation,
        batch_size=kw["batch_size"],
        num_samples=kw["num_samples"],
        sigma_mm_s=kw["sigma"],
        learning_rate=kw["rate"],
        decay_steps=kw["steps"] + 1,
        estimator="smoothed_first_order",
        gradient_gate=kw["gate"],
        gradient=sim.GradientOptions(window=window, decay=decay),
        max_sample_norm=clip,
    )

    def step(state, k):
        state, info = opt.step(k, state)
        return state, info.nan_gradient

    state = opt.init(key, x0)
    keys = jax.random.split(key, kw["steps"] + 1)
    state, bad = jax.lax.scan(step, state, keys)
    return state.best, state.best_cost, jnp.sum(bad)


def fit_rows(preset, key, cfg, x0, args, opts):
    k_pool, k_val, k_test, k_run = jax.random.split(key, 4)
    pool = dist.random_tasks(k_pool, args.pool_n)
    validation = dist.random_tasks(k_val, args.validation_n)
    test = dist.random_tasks(k_test, args.test_n)
    kw = dict(
        steps=args.fit_steps,
        num_samples=args.fit_samples,
        batch_size=args.fit_batch,
        sigma=args.sigma,
        rate=args.fit_rate,
        gate=args.gates[0],
    )
    variants = {"default": (x0, float("nan"), 0)}
    for opt in opts:
        t0 = time.perf_counter()
        best, cost, bad = _fit(
            cfg, pool, validation, k_run, x0, *opt.traced(cfg.sim.max_steps), **kw
        )
        variants[opt.name] = (best, float(cost), int(bad))
        print(
            f"  fit {opt.name}: validation {float(cost):.1f} "
            f"in {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
    pop = jax.tree_util.tree_map(
        lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
        *(v[0] for v in variants.values()),
    )
    metrics = jax.device_get(sim.metrics_batch(cfg, test, pop))
    sub = dist.take(test, slice(0, args.lb_subsample))
    bound = lower_bounds(
        sub, float(cfg.robot.radius_mm), float(cfg.sim.goal_tolerance_mm)
    )
    rows = []
    for i, (name, (_, cost, bad)) in enumerate(variants.items()):
        m = {f: np.asarray(v[i]) for f, v in metrics._asdict().items()}
        row = summarise(jax.random.fold_in(k_test, i), m, bound)
        succ, excess = row["success"], row["excess"]
        rows.append(
            [
                preset,
                name,
                row["n"],
                f"{succ.estimate:.4f}",
                f"{succ.lo:.4f}",
                f"{succ.hi:.4f}",
                "" if excess is None else f"{excess.estimate:.3f}",
                "" if excess is None else f"{excess.lo:.3f}",
                "" if excess is None else f"{excess.hi:.3f}",
                "" if name == "default" else f"{cost:.2f}",
                "" if name == "default" else bad,
            ]
        )
    return rows


def _table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return lines


def report(rows, fit, prov, args, wall_s) -> str:
    norm_cols = ("preset", "gate", "horizon", "option", "median", "p99", "max")
    norm_cols += ("max/median",)
    norm_cols += ("clipped", "cosine (median)", "cosine (mean)")
    fit_cols = ("preset", "variant", "held-out n", "success", "mean path excess %")
    fit_cols += ("validation cost", "skipped steps")
    fit_cells = [
        [r[0], r[1], r[2], f"{r[3]} [{r[4]}, {r[5]}]"]
        + [f"{r[6]} [{r[7]}, {r[8]}]" if r[6] else "", r[9], r[10]]
        for r in fit
    ]
    lines = [
        "# Long-horizon gradients: norms, directions and a first-order fit",
        "",
        f"{args.perturbations} antithetic perturbations of sigma {args.sigma:g} mm/s "
        "around the default conclusions; each sample is the gradient (all 72 "
        f"conclusions, through the gates {', '.join(args.gates)}) of the mean "
        "episode cost over "
        f"{args.tasks} random tasks of the distribution fit's distribution. "
        "Every horizon is a view of one "
        f"{max(args.horizons)}-step rollout (its first H steps). Options: "
        "`kdiff.sim.GradientOptions` (window W: truncated backpropagation; "
        "decay: the pose's tangent scaled per step) and `max_sample_norm` "
        "(clip: each sample's gradient clipped before the mean). The reference "
        f"is the zeroth-order estimate of the smoothed hard-gate cost from "
        f"{args.reference_samples} perturbations (the estimator probe's).",
        "",
        "## Per-sample gradient norms and cosines against horizon",
        "",
        "Norms in cost (mm) per mm/s of conclusion. A clip row gives the "
        "norms after clipping and the share of samples clipped. Cosines: of "
        "each sample (median) and of their mean (the smoothed first-order "
        "estimate) to the reference; the `reference halves` rows give the "
        "cosine between the reference's estimates from two halves of its "
        "pairs, the scale of the reference's own noise.",
        "",
        *_table(norm_cols, rows),
        "",
        "## A short first-order distribution fit with each option",
        "",
        f"`distribution_adam`, smoothed first-order estimate through the "
        f"{args.gates[0]} gate, {args.fit_samples} "
        f"perturbations x {args.fit_batch} tasks per step, {args.fit_steps} steps "
        f"of {max(args.horizons)}-step rollouts, Adam from rate "
        f"{args.fit_rate:g} mm/s, best of a {args.validation_n}-task validation "
        f"batch; judged on {args.test_n} held-out tasks (mean path excess over "
        f"the geometric lower bound on the first {args.lb_subsample}, successful "
        "runs; 95% intervals).",
        "",
        *_table(fit_cols, fit_cells),
        "",
        f"Wall time {wall_s:.0f} s. " + _common.provenance_line(prov, args.seed),
    ]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--presets", default="paper,khepera")
    parser.add_argument("--horizons", default="50,100,200,400")
    parser.add_argument("--perturbations", type=int, default=256)
    parser.add_argument("--tasks", type=int, default=16)
    parser.add_argument("--sigma", type=float, default=10.0)
    # The gates the gradients are taken through; the fit takes the first
    # (straight-through: distribution_adam's default).
    parser.add_argument("--gates", default="straight_through,hard")
    parser.add_argument("--reference-samples", type=int, default=1024)
    # A window must not divide a shorter horizon: the one-rollout view would
    # cut that horizon's last pose, which its own rollout never does.
    parser.add_argument("--windows", default="32")
    parser.add_argument("--decays", default="0.9")
    parser.add_argument("--clips", default="10")
    parser.add_argument("--fit-steps", type=int, default=40)
    parser.add_argument("--fit-samples", type=int, default=16)
    parser.add_argument("--fit-batch", type=int, default=16)
    parser.add_argument("--fit-rate", type=float, default=2.0)
    parser.add_argument("--pool-n", type=int, default=2048)
    parser.add_argument("--validation-n", type=int, default=128)
    parser.add_argument("--test-n", type=int, default=1024)
    parser.add_argument("--lb-subsample", type=int, default=512)
    args = parser.parse_args(argv)
    if args.quick:
        args.presets, args.horizons = "paper", "10,20"
        args.perturbations, args.tasks, args.reference_samples = 8, 2, 16
        args.windows, args.decays, args.clips = "7", "0.9", "50"
        args.gates = "straight_through"
        args.fit_steps, args.fit_samples, args.fit_batch = 2, 4, 2
        args.pool_n, args.validation_n, args.test_n, args.lb_subsample = 16, 4, 8, 4
    _common.at_least(args, 1, "tasks", "fit_steps", "fit_batch")
    _common.at_least(args, 2, "perturbations", "fit_samples", "validation_n")
    _common.at_least(args, 2, "pool_n", "test_n", "lb_subsample")
    args.horizons = _common.int_list("--horizons", args.horizons)
    args.windows = _common.int_list("--windows", args.windows) if args.windows else []
    args.decays = _floats("--decays", args.decays, 0.0, 1.0)
    args.clips = _floats("--clips", args.clips, 0.0, np.inf)
    for w in args.windows:
        if any(h % w == 0 and h < max(args.horizons) for h in args.horizons):
            raise _common.UsageError(
                f"--windows: {w} divides a horizon of {args.horizons} below the "
                "longest (its boundary would cut that horizon's last pose)"
            )
    for name in ("perturbations", "reference_samples", "fit_samples"):
        if getattr(args, name) % 2:
            raise _common.UsageError(f"--{name.replace('_', '-')} must be even")
    if args.reference_samples % args.perturbations:
        raise _common.UsageError(
            "--reference-samples must be a multiple of --perturbations"
        )
    args.gates = [g.strip() for g in args.gates.split(",")]
    bad = [g for g in args.gates if g not in GATES]
    if bad:
        raise _common.UsageError(
            f"--gates: {bad[0]!r} is not a gate, expected some of {GATES}"
        )
    presets = _common.preset_list("--presets", args.presets)
    args.lb_subsample = min(args.lb_subsample, args.test_n)
    _common.prepare_out(args.out)
    t_start = time.perf_counter()
    key = jax.random.key(args.seed)
    k_tasks, k_fit = jax.random.split(key)
    tasks = dist.random_tasks(k_tasks, args.tasks)
    opts = options(args)
    rows, fit, timings = [], [], {}
    for preset in presets:
        cfg = kdiff.preset(preset, "short", max_steps=max(args.horizons))
        x0 = Conclusions.of(cfg.controller)
        print(f"[gradient_horizon] {preset}", flush=True)
        t0 = time.perf_counter()
        rows += norm_rows(
            preset, jax.random.fold_in(key, 1), cfg, tasks, x0, args, opts
        )
        timings[f"{preset}/norms"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit += fit_rows(preset, k_fit, cfg, x0, args, opts)
        timings[f"{preset}/fit"] = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    timings["total"] = wall
    prov = provenance.provenance(seed=args.seed, settings=vars(args), timings_s=timings)
    provenance.write_csv_atomic(
        os.path.join(args.out, "gradient_horizon.csv"), COLUMNS, rows
    )
    provenance.write_csv_atomic(
        os.path.join(args.out, "gradient_horizon_fit.csv"), FIT_COLUMNS, fit
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "gradient_horizon.md"),
        report(rows, fit, prov, args, wall),
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "gradient_horizon_provenance.json"), prov
    )
    print(f"[gradient_horizon] wrote {args.out}/gradient_horizon.* in {wall:.0f} s")
    return 0


def _floats(option, text, low, high):
    if not text:
        return []
    out = []
    for part in text.split(","):
        try:
            v = float(part)
        except ValueError:
            raise _common.UsageError(f"{option}: {part!r} is not a number") from None
        if not (low < v <= high) or not np.isfinite(v):
            raise _common.UsageError(f"{option}: {v} must be in ({low:g}, {high:g}]")
        out.append(v)
    return out


if __name__ == "__main__":
    _common.command_line(main, "gradient_horizon")
