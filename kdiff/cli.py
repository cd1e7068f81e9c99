"""Command line: ``python -m kdiff simulate ...`` and ``python -m kdiff sweep ...``.

``simulate`` runs one scenario and prints a summary, or with ``--json`` one
JSON object with the metrics and the full resolved configuration (the same as
``kdiff.config.to_dict(kdiff.preset(...))``). ``--trajectory FILE.csv`` writes
one row per step taken plus the final pose: row k holds pose k, the sensor
distances measured there and the wheel speeds commanded from them (which take
the robot to row k+1), and which controller acted. Angles are degrees on the
command line and radians everywhere else. The output is standard JSON: an
infinite value (``min_clearance_mm`` with no obstacle) is ``null``, and a NaN
is never printed (it would be a bug: exit 1 with one line). The summary is
printed before the CSV is written (atomically), so a CSV that cannot be
written (exit 2, one line) does not lose the result.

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
[Y0, Y1]`` (:func:`kdiff.scenario.arena_walls`). The sensors read the walls
and a body that touches one has collided; a start or target outside the
arena, or whose body touches a wall, is refused (``--start``/``--target``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from kdiff import validate
from kdiff.provenance import write_csv_atomic

CSV_COLUMNS = (
    "t_s",
    "x_mm",
    "y_mm",
    "heading_rad",
    "v_left_mm_s",
    "v_right_mm_s",
    "d_left_mm",
    "d_front_mm",
    "d_right_mm",
    "controller",
)


class UsageError(Exception):
    """A user input error: reported in one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are a :class:`UsageError` (reported in one line)
    instead of the usage text and the message (also the experiments' parser)."""

    def error(self, message):  # one line instead of usage + message
        raise UsageError(message)


def parse_numbers(option: str, text: str, counts: tuple[int, ...]) -> tuple[float, ...]:
    """Parse ``"a,b[,c]"`` into finite floats, naming ``option`` on failure."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise UsageError(
            f"{option}: expected {want} comma-separated numbers, got {text!r}"
        )
    values = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise UsageError(f"{option}: {p!r} is not a number (in {text!r})") from None
        if not math.isfinite(v):
            raise UsageError(f"{option}: {p!r} is not a finite number (in {text!r})")
        values.append(v)
    return tuple(values)


def add_scene_options(parser) -> None:
    """``--obstacle`` (repeatable) and ``--arena``, shared with ``emulate``."""
    parser.add_argument(
        "--obstacle",
        action="append",
        default=[],
        help="X,Y[,SIDE] (square) or X,Y,W,H (rectangle) in mm (repeatable)",
    )
    parser.add_argument(
        "--arena", help="W,H (walls around [0,W]x[0,H]) or X0,Y0,X1,Y1, in mm"
    )


def scene_options(args) -> tuple[list[tuple[float, ...]], tuple[float, ...] | None]:
    """The parsed ``--obstacle`` list and ``--arena`` (None without walls)."""
    obstacles = [
        parse_numbers("--obstacle", o, (2, 3, 4)) for o in getattr(args, "obstacle", [])
    ]
    arena = getattr(args, "arena", None)
    return obstacles, None if arena is None else parse_numbers("--arena", arena, (2, 4))


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m kdiff", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(
        dest="command", required=True, parser_class=OneLineParser
    )
    sim = sub.add_parser("simulate", help="run one scenario")
    sim.add_argument("--start", required=True, help="X,Y[,HEADING_DEG] in mm (and deg)")
    sim.add_argument("--target", required=True, help="X,Y in mm")
    add_scene_options(sim)
    sim.add_argument("--preset", choices=("paper", "khepera"), default="paper")
    sim.add_argument("--sensor", choices=("short", "long"), default="short")
    sim.add_argument("--gate", choices=("hard", "smooth"), default="hard")
    sim.add_argument("--integrator", choices=("paper", "arc"), default="paper")
    sim.add_argument("--dt", default="0.05", help="sample period T in s")
    sim.add_argument("--max-steps", default="1200", help="step budget")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.add_argument("--trajectory", metavar="FILE.csv", help="write the trajectory")
    sim.add_argument("--conclusions", metavar="FILE[:KEY]", help="optimised rules")
    sw = sub.add_parser("sweep", help="run a TOML sweep specification")
    sw.add_argument("config", metavar="CONFIG.toml", help="sweep specification")
    sw.add_argument("--out", required=True, metavar="DIR", help="output directory")
    sw.add_argument("--quiet", action="store_true", help="no progress lines")
    sw.add_argument("--coordinator", metavar="HOST:PORT", help="multi-process run")
    sw.add_argument("--num-processes", default="1", help="processes (multi-process)")
    sw.add_argument("--process-id", default="0", help="this process (multi-process)")
    from kdiff.hardware import cli as hardware_cli

    hardware_cli.add_parsers(sub)  # emulate, drive
    return parser


def positive_option(option: str, text: str, kind=float):
    """A number option that must be finite and > 0 (UsageError naming it)."""
    try:
        v = kind(text)
    except ValueError:
        raise UsageError(f"{option}: {text!r} is not a valid {kind.__name__}") from None
    if not (math.isfinite(v) and v > 0):
        raise UsageError(f"{option}: must be > 0, got {text!r}")
    return v


def in_range_option(option: str, value: float, low: float, high: float, unit: str):
    """``value`` if in ``[low, high]`` (:func:`kdiff.validate.number`), else a
    UsageError naming ``option``."""
    try:
        return validate.number(option, value, low, high, unit=unit)
    except ValueError as e:
        raise UsageError(str(e)) from None


def trajectory_rows(trajectory, steps: int, dt_s: float):
    """CSV rows (see :data:`CSV_COLUMNS`) for rows ``0..steps`` of a trajectory."""
    import numpy as np

    poses = np.asarray(trajectory.poses, dtype=float)
    speeds = np.asarray(trajectory.wheel_speeds, dtype=float)
    readings = np.asarray(trajectory.readings, dtype=float)
    avoid = np.asarray(trajectory.avoid_weight) > 0.5
    for k in range(steps + 1):
        yield (
            f"{k * dt_s:.6g}",
            *(f"{v:.6f}" for v in poses[k]),
            *(f"{v:.6f}" for v in speeds[k]),
            *(f"{v:.6f}" for v in readings[k]),
            "avoid" if avoid[k] else "goal",
        )


def json_safe(value):
    """``value`` with every infinite float replaced by None (standard JSON).

    NaN is never a result: it raises (a bug to report, not to hide).
    """
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        if math.isnan(value):
            raise RuntimeError("the simulation produced NaN (a bug: please report)")
        return None
    return value


def _check_trajectory_path(path: str) -> None:
    """Refuse a ``--trajectory`` path that cannot be written, before simulating."""
    if "\0" in path or not path:
        raise UsageError(f"--trajectory: {path!r} is not a valid file name")
    directory = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise UsageError(f"--trajectory: {path!r} is a directory")
    if not os.path.isdir(directory):
        what = "is not a directory" if os.path.exists(directory) else "does not exist"
        raise UsageError(f"--trajectory: directory of {path!r} {what}")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise UsageError(f"--trajectory: directory of {path!r} is not writable")


def _scenario_option(message: str) -> str:
    """The option a :func:`kdiff.make_scenario` error is about."""
    for field, option in (
        ("target", "--target"),
        ("obstacle", "--obstacle"),
        ("arena", "--arena"),
        ("num_slots", "--obstacle"),
    ):
        if message.startswith(field):
            return option
    return "--start"


def run_simulate(args) -> int:
    start = parse_numbers("--start", args.start, (2, 3))
    target = parse_numbers("--target", args.target, (2,))
    obstacles, arena = scene_options(args)
    (dt_s,) = parse_numbers("--dt", args.dt, (1,))
    dt_s = in_range_option("--dt", dt_s, *validate.DT_RANGE_S, unit="s")
    max_steps = int_option("--max-steps", args.max_steps, 1, validate.MAX_STEPS)
    heading = None
    if len(start) == 3:
        limit = math.degrees(validate.HEADING_LIMIT_RAD)
        deg = in_range_option("--start heading", start[2], -limit, limit, unit="deg")
        heading = math.radians(deg)
    if args.trajectory:
        _check_trajectory_path(args.trajectory)

    import jax

    import kdiff
    from kdiff import config as config_mod

    try:
        cfg = kdiff.preset(
            args.preset,
            args.sensor,
            gate=args.gate,
            integrator=args.integrator,
            dt_s=dt_s,
            max_steps=max_steps,
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.conclusions:
        from kdiff.controllers import Conclusions
        from kdiff.hardware.cli import load_conclusions

        avoid, goal = load_conclusions(args.conclusions)
        cfg = config_mod.with_conclusions(cfg, Conclusions(avoid=avoid, goal=goal))
    try:
        scenario = kdiff.make_scenario(
            start[:2],
            target,
            obstacles,
            heading_rad=heading,
            robot_radius_mm=float(cfg.robot.radius_mm),
            arena_mm=arena,
        )
    except ValueError as e:
        raise UsageError(f"{_scenario_option(str(e))}: {e}") from None
    trajectory, metrics = jax.jit(kdiff.rollout)(cfg, scenario)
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
    return 0


def _print_summary(result: dict, steps: int, as_json: bool) -> None:
    """``simulate``'s one line (or one JSON object) of the metrics."""
    if as_json:
        print(json.dumps(json_safe(result), allow_nan=False), flush=True)
    else:
        outcome = (
            "reached"
            if result["reached"]
            else ("collided" if result["collided"] else "timeout")
        )
        print(
            f"{outcome}: path {result['path_length_mm']:.2f} mm in {steps} steps "
            f"({result['time_s']:.2f} s), min clearance "
            f"{result['min_clearance_mm']:.2f} mm, mean speed "
            f"{result['mean_speed_mm_s']:.1f} mm/s",
            flush=True,
        )


def int_option(option: str, text: str, minimum: int, maximum: int | None = None):
    try:
        v = int(text)
    except ValueError:
        raise UsageError(f"{option}: {text!r} is not an integer") from None
    if v < minimum or (maximum is not None and v > maximum):
        bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise UsageError(f"{option}: must be {bound}, got {text!r}")
    return v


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


def one_line(message: str) -> str:
    """``message`` with line breaks and other control characters escaped, so
    an error naming a user's raw argument stays one line."""
    return "".join(
        ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii")
        for ch in message
    )


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        from kdiff.hardware.cli import COMMANDS as HARDWARE_COMMANDS

        commands = {"simulate": run_simulate, "sweep": run_sweep_command}
        return {**commands, **HARDWARE_COMMANDS}[args.command](args)
    except UsageError as e:
        print(f"kdiff: error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a bug (NaN in a result): one line, not hidden
        print(f"kdiff: internal error: {e}", file=sys.stderr)
        return 1
