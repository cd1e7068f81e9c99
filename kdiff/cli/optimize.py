"""``python -m kdiff optimize``: optimised rule conclusions from the shell.

The problem is one scenario, given as ``simulate`` takes it (``--start``,
``--target``, ``--obstacle``, ``--arena``, ``--preset`` ...: the same parser
pieces, :func:`kdiff.cli.args.add_simulation_options`), or Table 2's row
(``--table2-row ROW``: its scenario, Table 2's 260 steps unless
``--max-steps`` says otherwise, and its seed keys), or ``--tasks N`` random
tasks (:func:`kdiff.world.random_scenarios`; the mean cost is minimised).
``--method`` is a name of :data:`kdiff.optim.OPTIMIZERS` that
:mod:`kdiff.studies.budget` can run at ``--budget ROBOT_STEPS`` (the most
steps within it, never over; the robot-steps spent are reported).

Seeds: ``--seeds N`` independent runs from the keys Table 2 gives its rows,
``kdiff.studies.compare.seed_keys(fold_in(key(--seed), ROW - 1), N)`` (ROW 1
for a scenario given by its options), so ``--table2-row 1 --method ga
--budget 371280 --seeds 5`` is Table 2's GA on its first row. With
``--tasks``, ``tasks_key, runs_key = split(key(--seed))`` draw the tasks and
the runs' keys (``seed_keys(runs_key, N)``).

``--out FILE.npz`` gets the best seed's conclusions (``avoid``, ``goal``:
``simulate --conclusions FILE``), every seed's (``seedK/avoid``...), the
histories and a JSON ``metadata`` entry (method, budget, seeds, per-seed
costs, provenance), written atomically. The runs checkpoint to
``FILE.npz.ckpt/seedK`` (:func:`kdiff.optim.run`); after Ctrl-C (exit 130,
one line, nothing half-written) ``--resume`` continues them, a checkpoint of
another run is refused (exit 2), and they are removed once ``--out`` is
written. ``--plot FILE.png`` draws the default and optimised runs and the
convergence (:func:`kdiff.viz.runs.optimisation_figure`). Progress (best
cost, robot-steps/s) goes to stderr, one summary line (or ``--json``) to
stdout; bad input exits 2 with one line naming the option, before any work.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time

from kdiff.cli import args as kcli
from kdiff.cli import interrupt
from kdiff.cli.args import UsageError

TABLE2_MAX_STEPS = "260"  # Table 2's rollouts (experiments/table2.py)
DEFAULT_MAX_STEPS = "1200"  # simulate's
CHECKPOINTS = ".ckpt"  # FILE.npz.ckpt/seedK
_SCENE_OPTIONS = ("--start", "--target", "--obstacle", "--arena")


def add_parser(sub) -> None:
    """Add ``optimize`` to :func:`kdiff.cli.build_parser`'s subparsers."""
    op = sub.add_parser("optimize", help="optimise the rule conclusions")
    kcli.add_simulation_options(op, scenario_required=False, max_steps=None)
    op.add_argument("--table2-row", metavar="ROW", help="Table 2's row ROW (1-5)")
    op.add_argument("--tasks", metavar="N", help="N random tasks instead")
    op.add_argument("--method", default="ga", help="an optimiser of the registry")
    op.add_argument("--budget", required=True, metavar="ROBOT_STEPS", help="per seed")
    op.add_argument("--seeds", default="1", help="independent runs")
    op.add_argument("--seed", default="0", help="seed of the keys (and tasks)")
    op.add_argument("--out", metavar="FILE.npz", help="write the conclusions")
    op.add_argument("--resume", action="store_true", help="continue --out's run")
    op.add_argument("--checkpoint-every", default="10", help="steps between saves")
    op.add_argument("--plot", metavar="FILE.png", help="draw the runs")
    op.add_argument("--json", action="store_true", help="print one JSON object")
    op.add_argument("--quiet", action="store_true", help="no progress bar")


def _given(args, option: str) -> bool:
    value = getattr(args, option[2:].replace("-", "_"))
    return bool(value) if isinstance(value, list) else value is not None


def _parse(args) -> dict:
    """Every option checked, no JAX work: the run's settings (UsageError)."""
    budget = kcli.int_option("--budget", args.budget, 1)
    seeds = kcli.int_option("--seeds", args.seeds, 1, 1000)
    seed = kcli.int_option("--seed", args.seed, 0, 2**32 - 1)
    every = kcli.int_option("--checkpoint-every", args.checkpoint_every, 1)
    row = tasks = scene = None
    if args.tasks is not None:
        tasks = kcli.int_option("--tasks", args.tasks, 1, 100_000)
        for option in (*_SCENE_OPTIONS, "--table2-row"):
            if _given(args, option):
                raise UsageError(f"--tasks: cannot be combined with {option}")
    elif args.table2_row is not None:
        row = kcli.int_option("--table2-row", args.table2_row, 1, 5)
        for option in _SCENE_OPTIONS:
            if _given(args, option):
                raise UsageError(f"--table2-row: cannot be combined with {option}")
    else:
        for option in ("--start", "--target"):
            if not _given(args, option):
                raise UsageError(
                    f"{option}: required (or --table2-row ROW, or --tasks N)"
                )
        scene = kcli.parse_scene(args)
    if args.max_steps is None:
        args.max_steps = TABLE2_MAX_STEPS if row else DEFAULT_MAX_STEPS
    dt_s, max_steps = kcli.parse_timing(args)
    for option, path in (("--out", args.out), ("--plot", args.plot)):
        if path is not None:
            kcli.check_output_path(option, path)
    checkpoints = None
    if args.out is not None:
        checkpoints = args.out + CHECKPOINTS
        _check_checkpoints(checkpoints, args.resume)
    elif args.resume:
        raise UsageError("--resume: needs --out (the checkpoints live beside it)")
    return dict(
        budget=budget,
        seeds=seeds,
        seed=seed,
        every=every,
        row=row,
        tasks=tasks,
        scene=scene,
        dt_s=dt_s,
        max_steps=max_steps,
        checkpoints=checkpoints,
    )


def _check_checkpoints(directory: str, resume: bool) -> None:
    """Refuse a checkpoint directory in the way, or one left by an
    interrupted run when this one does not ``--resume`` it."""
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise UsageError(f"--out: {directory!r} (the checkpoints) is not a directory")
    if resume or not os.path.isdir(directory):
        return
    if any(name.startswith("seed") for name in os.listdir(directory)):
        raise UsageError(
            f"--out: {directory!r} holds an interrupted run's checkpoints: add "
            "--resume to continue it, or delete it to start over"
        )


def _problem(args, settings):
    """``(config, scenario, keys, description)`` of the run."""
    import jax

    from kdiff import paper
    from kdiff.studies import compare
    from kdiff.world import random_scenarios

    if getattr(args, "controller", None):
        # --out is a conclusions-only file: learned memberships would be lost.
        raise kcli.UsageError(
            "--controller: optimize adapts the conclusions of the paper's "
            "controller and writes conclusions-only files; use --conclusions"
        )
    cfg = kcli.simulation_config(args, settings["dt_s"], settings["max_steps"])
    n = compare.Budgets(ga_seeds=settings["seeds"])
    key = jax.random.key(settings["seed"])
    if settings["tasks"] is not None:
        tasks_key, runs_key = jax.random.split(key)
        try:
            scenario = random_scenarios(
                tasks_key, settings["tasks"], robot_radius_mm=float(cfg.robot.radius_mm)
            )
        except (ValueError, RuntimeError) as e:
            raise UsageError(f"--tasks: {e}") from None
        return (
            cfg,
            scenario,
            compare.seed_keys(runs_key, n),
            f"{settings['tasks']} tasks",
        )
    row = settings["row"] or 1
    scene = settings["scene"]
    if scene is None:
        r = paper.table2()[row - 1]
        scene = kcli.Scene(r.start_mm, r.target_mm, None, [r.obstacle_mm], None)
    scenario = kcli.simulation_scenario(scene, cfg)
    keys = compare.seed_keys(jax.random.fold_in(key, row - 1), n)
    what = f"Table 2 row {row}" if settings["row"] else "the scenario"
    return cfg, scenario, keys, what


def run_optimize(args) -> int:
    """``optimize``: see the module docstring."""
    settings = _parse(args)
    from kdiff.studies import budget as budgets

    try:
        spec = budgets.spec_of(args.method)
    except ValueError as e:
        raise UsageError(f"--method: {e}") from None

    from kdiff import optim
    from kdiff.model.controllers import Conclusions
    from kdiff.optim.objective import ObjectiveWeights

    cfg, scenario, keys, what = _problem(args, settings)
    try:
        plan = budgets.plan(spec, cfg, scenario, settings["budget"])
    except ValueError as e:
        raise UsageError(f"--budget: {e}") from None
    weights = ObjectiveWeights()
    x0 = Conclusions.of(cfg.controller)
    opt = spec.optimizer(cfg, scenario, plan.num_steps, weights, x0=x0)
    problem = (cfg, scenario, weights)
    paths = [None] * len(keys)
    if settings["checkpoints"] is not None:
        paths = [
            os.path.join(settings["checkpoints"], f"seed{k}") for k in range(len(keys))
        ]
    done = [
        _resumable(opt, key, x0, plan, problem, path) if args.resume else 0
        for key, path in zip(keys, paths, strict=True)
    ]
    resumed = [budgets.robot_steps_after(plan, d) for d in done]
    bar = _bar(args, plan.robot_steps * len(keys), sum(resumed))
    results, t0 = [], time.perf_counter()
    try:
        for k, (key, path) in enumerate(zip(keys, paths, strict=True)):
            progress = _progress(bar, plan, k, settings["seeds"], resumed)
            results.append(
                _run_seed(optim, opt, key, x0, plan, problem, path, settings, progress)
            )
            if bar is not None:  # exact at a seed's end, whatever was resumed
                bar.update((k + 1) * plan.robot_steps + sum(resumed[k + 1 :]) - bar.n)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        where = (
            f"--resume continues from {settings['checkpoints']!r}"
            if paths[0]
            else "nothing written"
        )
        raise KeyboardInterrupt(where) from None
    if bar is not None:
        bar.close()
    wall_s = time.perf_counter() - t0
    summary = _summary(args, settings, plan, cfg, scenario, results, x0, weights)
    simulated = sum(r.robot_steps for r in results) - sum(resumed)
    summary.update(
        problem=what,
        resumed_seeds=sum(1 for d in done if d),
        wall_s=wall_s,
        robot_steps_per_s=simulated / wall_s if wall_s > 0 else None,
    )
    _report(summary, args.json)
    if args.out:
        _write_out(args.out, results, summary)
    if args.plot:
        kcli.write_plot(args.plot, _figure(cfg, scenario, results, summary))
    if settings["checkpoints"] is not None:
        _remove_checkpoints(settings["checkpoints"], paths)
    return 0


def _resumable(opt, key, x0, plan, problem, path) -> int:
    """Steps done by this run's checkpoint at ``path`` (0: none there), or a
    UsageError naming ``--resume`` for another run's or a corrupt one."""
    from kdiff import optim
    from kdiff.io import checkpoint

    if not os.path.exists(path):
        return 0
    try:
        saved = checkpoint.read_metadata(path)
    except ValueError as e:
        raise UsageError(f"--resume: {e}") from None
    expected = optim.run_fingerprint(opt, key, x0, plan.num_steps, problem)
    run = saved.get("run") if isinstance(saved.get("run"), dict) else {}
    differ = [f for f in expected if run.get(f) != expected[f]]
    if saved.get("kind") != "kdiff.optim.run" or differ:
        verb = "differs" if len(differ) == 1 else "differ"
        what = f"its {', '.join(differ)} {verb}" if differ else "not a run's"
        raise UsageError(
            f"--resume: {path!r} is another run's checkpoint ({what}); delete "
            "it or drop --resume"
        )
    return int(saved.get("done", 0))


def _bar(args, total: int, initial: int):
    """The stderr progress bar over robot-steps, or None (``--quiet``, no tqdm)."""
    if args.quiet:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(
        total=total,
        initial=initial,
        desc=args.method,
        unit="robot-step",
        unit_scale=True,
        file=sys.stderr,
        mininterval=0.5,
    )


def _progress(bar, plan, k: int, seeds: int, resumed):
    """The driver's ``on_step`` for seed ``k``: moves ``bar`` by the
    robot-steps each step spent and shows the seed and its best cost."""
    last = [None]

    def on_step(i, info):
        interrupt.check_interrupted()  # a dropped Ctrl-C stops at the next step
        steps = float(info.robot_steps)
        if last[0] is None:  # before the first step run here: init or resumed
            last[0] = 0 if i == 0 else resumed[k]
        if bar is not None:
            bar.set_postfix(
                seed=f"{k + 1}/{seeds}",
                best=f"{float(info.best_cost):.1f}",
                refresh=False,
            )
            bar.update(max(steps - last[0], 0))
        last[0] = steps

    return on_step


def _run_seed(optim, opt, key, x0, plan, problem, path, settings, on_step):
    """One seed through :func:`kdiff.optim.run` (checkpointed at ``path``)."""
    try:
        return optim.run(
            opt,
            key,
            x0,
            plan.num_steps,
            problem=problem,
            checkpoint_path=path,
            checkpoint_every=settings["every"],
            on_step=on_step,
        )
    except ValueError as e:
        if path is not None and path in str(e):  # the driver's refusal
            raise UsageError(f"--resume: {e}") from None
        raise


def _evaluate(cfg, scenario, conclusions, weights) -> dict:
    """Cost, distance (mean over tasks), success and collision rates of the
    conclusions, re-simulated as Table 2 does (:func:`compare.resimulate`)."""
    import jax
    import numpy as np

    from kdiff import sim
    from kdiff.config import with_conclusions
    from kdiff.optim.objective import conclusion_cost
    from kdiff.studies import compare

    cost = float(jax.jit(conclusion_cost)(conclusions, cfg, scenario, weights))
    if scenario.start.ndim == 1:
        m = compare.resimulate(cfg, scenario, conclusions)
    else:
        m = sim.metrics_batch(with_conclusions(cfg, conclusions), scenario)
    reached, collided = np.asarray(m.reached), np.asarray(m.collided)
    return {
        "cost": cost,
        "distance_mm": float(np.mean(m.path_length_mm)),
        "success_rate": float(np.mean(reached & ~collided)),
        "collision_rate": float(np.mean(collided)),
    }


def _summary(args, settings, plan, cfg, scenario, results, x0, weights) -> dict:
    import numpy as np

    from kdiff import config as config_mod

    per_seed = []
    for k, res in enumerate(results):
        row = {"seed": k, "best_cost": res.best_cost, "robot_steps": res.robot_steps}
        row.update(_evaluate(cfg, scenario, res.best, weights))
        per_seed.append(row)
    best = int(np.argmin([r["best_cost"] for r in per_seed]))
    distances = np.array([r["distance_mm"] for r in per_seed])
    spent = max(r.robot_steps for r in results)
    if spent > settings["budget"]:
        print(
            f"kdiff: warning: {args.method} spent {spent} robot-steps, over the "
            f"budget of {settings['budget']} (a bug: please report)",
            file=sys.stderr,
        )
    return {
        "method": args.method,
        "budget": settings["budget"],
        "robot_steps": spent,
        "robot_steps_total": sum(r.robot_steps for r in results),
        "num_steps": plan.num_steps,
        "seeds": settings["seeds"],
        "seed": settings["seed"],
        "table2_row": settings["row"],
        "tasks": settings["tasks"],
        "best_seed": best,
        "best_cost": per_seed[best]["best_cost"],
        "cost": float(np.mean([r["cost"] for r in per_seed])),
        "distance_mm": float(distances.mean()),
        "distance_std_mm": float(distances.std(ddof=1)) if len(distances) > 1 else 0.0,
        "success_rate": float(np.mean([r["success_rate"] for r in per_seed])),
        "default": _evaluate(cfg, scenario, x0, weights),
        "per_seed": per_seed,
        "out": args.out,
        "plot": args.plot,
        "config": config_mod.to_dict(cfg),
    }


def _report(summary: dict, as_json: bool) -> None:
    """The one summary line, or one JSON object, on stdout."""
    if as_json:
        print(json.dumps(kcli.json_safe(summary), allow_nan=False), flush=True)
        return
    d = summary["default"]
    out = f" -> {summary['out']}" if summary["out"] else ""
    print(
        f"{summary['method']} on {summary['problem']}: best cost "
        f"{summary['best_cost']:.2f} (default {d['cost']:.2f}), distance "
        f"{summary['distance_mm']:.2f} mm (default {d['distance_mm']:.2f}), "
        f"mean of {summary['seeds']} seed(s), {summary['robot_steps']} of "
        f"{summary['budget']} robot-steps each{out}",
        flush=True,
    )


def _write_out(path: str, results, summary: dict) -> None:
    """``--out``: the best seed's conclusions, every seed's, the histories
    and the metadata (:func:`kdiff.io.conclusions.save_conclusions`)."""
    import numpy as np

    from kdiff.io import conclusions, provenance

    arrays = {}
    for k, res in enumerate(results):
        arrays[f"seed{k}/avoid"] = res.best.avoid
        arrays[f"seed{k}/goal"] = res.best.goal
    arrays["history/robot_steps"] = results[0].history["robot_steps"]
    arrays["history/best_cost"] = np.stack([r.history["best_cost"] for r in results])
    best = results[summary["best_seed"]].best
    metadata = kcli.json_safe(
        {k: v for k, v in summary.items() if k not in ("wall_s", "robot_steps_per_s")}
    )
    metadata["provenance"] = kcli.json_safe(provenance.provenance())
    try:
        conclusions.save_conclusions(
            path, best.avoid, best.goal, arrays=arrays, metadata=metadata
        )
    except OSError as e:
        raise UsageError(f"--out: cannot write {path!r}: {e.strerror or e}") from None


def _figure(cfg, scenario, results, summary):
    """``--plot``: the default and optimised runs of the scenario (task 0 of
    ``--tasks``) and the convergence of every seed."""
    import jax
    import numpy as np

    from kdiff.config import with_conclusions
    from kdiff.sim import rollout

    runs_viz = kcli.viz_runs()
    if scenario.start.ndim == 2:
        scenario = jax.tree_util.tree_map(lambda a: a[0], scenario)
    best = results[summary["best_seed"]].best
    panels = []
    for name, c in (("default", cfg), ("optimised", with_conclusions(cfg, best))):
        trajectory, m = jax.jit(rollout)(c, scenario)
        panels.append((trajectory, f"{name}: {float(m.path_length_mm):.1f} mm"))
    history = (
        results[0].history["robot_steps"],
        np.stack([r.history["best_cost"] for r in results]),
    )
    task = " (task 0)" if summary["tasks"] else ""
    title = (
        f"{summary['method']}, {summary['robot_steps']} robot-steps a seed, "
        f"{summary['seeds']} seed(s){task}"
    )
    return runs_viz.optimisation_figure(cfg, scenario, panels, history, title)


def _remove_checkpoints(directory: str, paths) -> None:
    """This run's checkpoints, once ``--out`` holds its result."""
    from kdiff.io import provenance

    for path in paths:
        provenance.remove_stale_temporaries(path)
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)
    with contextlib.suppress(OSError):
        os.rmdir(directory)  # only when empty
