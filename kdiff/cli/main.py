"""Command line: ``python -m kdiff simulate ...`` and ``python -m kdiff sweep ...``.

``simulate`` runs one scenario and prints a summary, or with ``--json`` one
JSON object with the metrics and the full resolved configuration (the same as
``kdiff.config.to_dict(preset(...))``). ``--trajectory FILE.csv`` writes
one row per step taken plus the final pose: row k holds pose k, the sensor
distances measured there and the wheel speeds commanded from them (which take
the robot to row k+1), and which controller acted. Angles are degrees on the
command line and radians everywhere else. The output is standard JSON: an
infinite value (``min_clearance_mm`` with no obstacle) is ``null``, and a NaN
is never printed (it would be a bug: exit 1 with one line). The summary is
printed before the CSV is written (atomically), so a CSV that cannot be
written (exit 2, one line) does not lose the result. ``--plot FILE.png``
draws the run (:func:`kdiff.viz.runs.run_figure`), atomically.

``sweep CONFIG.toml --out DIR`` runs the sweep a TOML file declares
(:func:`kdiff.sweep.load_toml`; example: ``experiments/sweeps/example.toml``)
over every device JAX sees and writes ``DIR/sweep.csv`` (one row per
configuration x scenario, identical whatever the device count) and its
provenance ``DIR/sweep.json``; finished chunks are kept in ``DIR/chunks/``, so
running the same command again after an interruption resumes where it
stopped. Progress goes to stderr, one line per chunk. For several hosts, start
the same command in every process with ``--coordinator HOST:PORT
--num-processes N --process-id I``.

Errors in the input (a malformed or non-finite number, a value outside the
supported ranges of :mod:`kdiff.validate` -- coordinates within +-65536 mm,
where float32 still resolves one step, ``--dt`` in [0.01, 1] s,
``--max-steps`` in [1, 100000], headings within +-58670 deg -- a start or
target inside or touching an obstacle, a bad option, a bad TOML field, an
unwritable ``--trajectory``) exit with status 2 and one line on stderr naming
the offending option or field and value.

The scene: ``--obstacle X,Y`` is a 50 mm square, ``X,Y,SIDE`` a square and
``X,Y,W,H`` a W-wide (along x), H-high rectangle centred at (X, Y)
(repeatable); ``--arena W,H`` puts walls around ``[0, W] x [0, H]`` (a lab's
arena measured from its corner), ``--arena X0,Y0,X1,Y1`` around ``[X0, X1] x
[Y0, Y1]`` (:func:`kdiff.world.scenario.arena_walls`). The sensors read the walls
and a body that touches one has collided; a start or target outside the
arena, or whose body touches a wall, is refused (``--start``/``--target``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from kdiff.cli.args import (
    OneLineParser,
    UsageError,
    add_simulation_options,
    check_output_path,
    int_option,
    json_safe,
    one_line,
    parse_scene,
    parse_timing,
    simulation_config,
    simulation_scenario,
    viz_runs,
    write_plot,
)
from kdiff.cli.interrupt import check_interrupted, remembered_interrupts
from kdiff.io.provenance import write_csv_atomic
from kdiff.io.trajectory_csv import CSV_COLUMNS, trajectory_rows


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m kdiff", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(
        dest="command", required=True, parser_class=OneLineParser
    )
    sim = sub.add_parser("simulate", help="run one scenario")
    add_simulation_options(sim)
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.add_argument("--trajectory", metavar="FILE.csv", help="write the trajectory")
    sim.add_argument("--plot", metavar="FILE.png", help="draw the run")
    sw = sub.add_parser("sweep", help="run a TOML sweep specification")
    sw.add_argument("config", metavar="CONFIG.toml", help="sweep specification")
    sw.add_argument("--out", required=True, metavar="DIR", help="output directory")
    sw.add_argument("--quiet", action="store_true", help="no progress lines")
    sw.add_argument("--coordinator", metavar="HOST:PORT", help="multi-process run")
    sw.add_argument("--num-processes", default="1", help="processes (multi-process)")
    sw.add_argument("--process-id", default="0", help="this process (multi-process)")
    from kdiff.cli import hardware as hardware_cli
    from kdiff.cli import optimize as optimize_cli

    hardware_cli.add_parsers(sub)  # emulate, drive
    optimize_cli.add_parser(sub)
    return parser


def run_simulate(args) -> int:
    scene = parse_scene(args)
    dt_s, max_steps = parse_timing(args)
    for option, path in (("--trajectory", args.trajectory), ("--plot", args.plot)):
        if path:
            check_output_path(option, path)

    import jax

    from kdiff import config as config_mod
    from kdiff.sim import rollout

    cfg = simulation_config(args, dt_s, max_steps)
    scenario = simulation_scenario(scene, cfg)
    trajectory, metrics = jax.jit(rollout)(cfg, scenario)
    steps = int(metrics.steps)
    result = {
        "path_length_mm": float(metrics.path_length_mm),
        "reached": bool(metrics.reached),
        "collided": bool(metrics.collided),
        "steps": steps,
        "time_s": float(metrics.time_s),
        "time_to_target_s": float(metrics.time_to_target_s)
        if metrics.reached
        else None,
        "min_clearance_mm": float(metrics.min_clearance_mm),
        "mean_speed_mm_s": float(metrics.mean_speed_mm_s),
        "final_distance_mm": float(metrics.final_distance_mm),
        "config": config_mod.to_dict(cfg),
    }
    # The summary first: a CSV that cannot be written must not lose the result.
    _print_summary(result, steps, args.json)
    if args.trajectory:
        try:
            write_csv_atomic(
                args.trajectory, CSV_COLUMNS, trajectory_rows(trajectory, steps, dt_s)
            )
        except OSError as e:
            raise UsageError(
                f"--trajectory: cannot write {args.trajectory!r}: {e.strerror or e}"
            ) from None
    if args.plot:
        write_plot(args.plot, _run_figure(cfg, scenario, trajectory, result))
    return 0


def _run_figure(cfg, scenario, trajectory, result):
    """``simulate --plot``'s figure (:func:`kdiff.viz.runs.run_figure`)."""
    runs = viz_runs()
    outcome = _outcome(result)
    title = (
        f"{cfg.preset} preset: {outcome}, {result['path_length_mm']:.1f} mm "
        f"in {result['steps']} steps"
    )
    return runs.run_figure(cfg, scenario, trajectory, title)


def _print_summary(result: dict, steps: int, as_json: bool) -> None:
    """``simulate``'s one line (or one JSON object) of the metrics."""
    if as_json:
        print(json.dumps(json_safe(result), allow_nan=False), flush=True)
    else:
        print(
            f"{_outcome(result)}: path {result['path_length_mm']:.2f} mm in "
            f"{steps} steps "
            f"({result['time_s']:.2f} s), min clearance "
            f"{result['min_clearance_mm']:.2f} mm, mean speed "
            f"{result['mean_speed_mm_s']:.1f} mm/s",
            flush=True,
        )


def _outcome(result: dict) -> str:
    if result["reached"]:
        return "reached"
    return "collided" if result["collided"] else "timeout"


def run_sweep_command(args) -> int:
    """``sweep CONFIG.toml --out DIR``: see the module docstring."""
    num_processes = int_option("--num-processes", args.num_processes, 1)
    process_id = int_option("--process-id", args.process_id, 0)
    if process_id >= num_processes:
        raise UsageError(
            f"--process-id: must be < --num-processes ({num_processes}), "
            f"got {args.process_id!r}"
        )
    if num_processes > 1 and not args.coordinator:
        raise UsageError("--coordinator: required with --num-processes > 1")
    if not os.path.isfile(args.config):
        raise UsageError(f"CONFIG.toml: no such file {args.config!r}")
    from kdiff import sweep

    try:
        sweep.check_out_dir(args.out)
    except sweep.SweepError as e:
        raise UsageError(f"--out: {e}") from None
    if args.coordinator:
        # Before any other JAX call: the spec below already uses JAX.
        try:
            sweep.initialize_distributed(args.coordinator, num_processes, process_id)
        except sweep.SweepError as e:
            raise UsageError(f"--coordinator: {e}") from None
    try:
        spec = sweep.load_toml(args.config)
    except (sweep.SweepError, OSError) as e:
        raise UsageError(f"{args.config}: {e}") from None

    def log(line):
        check_interrupted()  # a Ctrl-C Python dropped stops at the next chunk
        print(line, file=sys.stderr, flush=True)

    try:
        result = sweep.run_sweep(spec, args.out, progress=not args.quiet, log=log)
    except sweep.SweepError as e:
        raise UsageError(str(e)) from None
    info = result.info
    if not args.quiet and process_id == 0:
        log(
            f"sweep: {info['rows']} rows ({info['rows_resumed']} resumed) on "
            f"{info['devices']} device(s) in {info['wall_s']:.1f} s -> "
            f"{os.path.join(args.out, 'sweep.csv')}"
        )
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        from kdiff.cli.hardware import COMMANDS as HARDWARE_COMMANDS
        from kdiff.cli.optimize import run_optimize

        commands = {
            "simulate": run_simulate,
            "sweep": run_sweep_command,
            "optimize": run_optimize,
        }
        if args.command in commands:
            with remembered_interrupts():  # no Ctrl-C lost in a gc callback
                return commands[args.command](args)
        return HARDWARE_COMMANDS[args.command](args)
    except UsageError as e:
        print(f"kdiff: error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C: one quiet line, nothing half-written
        detail = f": {e}" if str(e) else ""
        print(f"kdiff: interrupted{one_line(detail)}", file=sys.stderr)
        return getattr(e, "exit_status", 130)  # kdiff.cli.interrupt: 128 + signal
    except RuntimeError as e:  # a bug (NaN in a result): one line, not hidden
        print(f"kdiff: internal error: {e}", file=sys.stderr)
        return 1
