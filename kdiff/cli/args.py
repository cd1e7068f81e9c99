"""What every command shares: one-line usage errors and option parsers.

A :class:`UsageError` is a user's input error, reported in one line with
exit status 2 (:class:`OneLineParser` turns argparse's errors into one);
the option helpers parse and range-check a value and name the option in
the error. Degrees only here, at the command line; mm, s, rad inside.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from typing import NamedTuple

from kdiff import validate
from kdiff.io import conclusions as conclusion_files


class UsageError(Exception):
    """A user input error: reported in one line, exit status 2."""


# A value that starts with a minus and then a digit, a point or inf/nan is a
# negative number (list), never an option: ``--start -100,0``, ``--dt -.5``.
NEGATIVE_NUMBER = re.compile(r"^-(\.?\d|inf|nan)", re.IGNORECASE)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are a :class:`UsageError` (reported in one line)
    instead of the usage text and the message (also the experiments' parser).

    A value that looks like a negative number or a list of them
    (:data:`NEGATIVE_NUMBER`: ``-100,0``, ``-1e3``) is taken as an option's
    value, as ``--start -100,0`` means, where argparse alone knows only a
    lone negative number and reads ``-100,0`` as an unknown option.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER  # argparse's own hook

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


def add_simulation_options(
    parser, *, scenario_required: bool = True, max_steps: str | None = "1200"
) -> None:
    """``simulate``'s scenario and configuration options, shared with
    ``optimize``: ``--start``, ``--target``, the scene (:func:`add_scene_options`),
    ``--preset``, ``--sensor``, ``--gate``, ``--integrator``, ``--dt``,
    ``--max-steps`` (default ``max_steps``), ``--conclusions`` and
    ``--controller`` (:func:`add_controller_options`)."""
    parser.add_argument(
        "--start", required=scenario_required, help="X,Y[,HEADING_DEG] in mm (and deg)"
    )
    parser.add_argument("--target", required=scenario_required, help="X,Y in mm")
    add_scene_options(parser)
    parser.add_argument("--preset", choices=("paper", "khepera"), default="paper")
    parser.add_argument("--sensor", choices=("short", "long"), default="short")
    parser.add_argument("--gate", choices=("hard", "smooth"), default="hard")
    parser.add_argument("--integrator", choices=("paper", "arc"), default="paper")
    parser.add_argument("--dt", default="0.05", help="sample period T in s")
    parser.add_argument("--max-steps", default=max_steps, help="step budget")
    add_controller_options(parser)


def add_controller_options(parser) -> None:
    """``--conclusions FILE[:KEY]`` (optimised rule conclusions) and
    ``--controller FILE[:KEY]`` (a whole controller file of
    :mod:`kdiff.io.controller`, memberships and conclusions; an old
    conclusions-only file is accepted too); at most one of them."""
    parser.add_argument("--conclusions", metavar="FILE[:KEY]", help="optimised rules")
    parser.add_argument(
        "--controller",
        metavar="FILE[:KEY]",
        help="a whole controller (memberships and conclusions, .npz)",
    )


def apply_controller(args, cfg):
    """``cfg`` with ``--conclusions`` or ``--controller`` applied (neither:
    unchanged); a UsageError naming the option on any fault."""
    from kdiff import config as config_mod
    from kdiff.io.controller import load_controller
    from kdiff.model.controllers import Conclusions

    conclusions = getattr(args, "conclusions", None)
    controller = getattr(args, "controller", None)
    if conclusions and controller:
        raise UsageError("give --conclusions or --controller, not both")
    if conclusions:
        avoid, goal = load_conclusions(conclusions)
        return config_mod.with_conclusions(cfg, Conclusions(avoid=avoid, goal=goal))
    if controller:
        try:
            return load_controller(controller, cfg)
        except ValueError as e:
            raise UsageError(f"--controller: {e}") from None
    return cfg


class Scene(NamedTuple):
    """The parsed scene options of :func:`add_simulation_options` (mm, rad)."""

    start: tuple[float, float]
    target: tuple[float, float]
    heading_rad: float | None  # None: facing the target
    obstacles: list[tuple[float, ...]]
    arena: tuple[float, ...] | None


def parse_scene(args) -> Scene:
    """``--start``, ``--target``, ``--obstacle`` and ``--arena``, range-checked
    (the heading in degrees on the command line), or a UsageError naming one."""
    start = parse_numbers("--start", args.start, (2, 3))
    target = parse_numbers("--target", args.target, (2,))
    obstacles, arena = scene_options(args)
    heading = None
    if len(start) == 3:
        limit = math.degrees(validate.HEADING_LIMIT_RAD)
        deg = in_range_option("--start heading", start[2], -limit, limit, unit="deg")
        heading = math.radians(deg)
    return Scene(start[:2], target, heading, obstacles, arena)


def parse_timing(args) -> tuple[float, int]:
    """``(dt_s, max_steps)`` from ``--dt`` and ``--max-steps`` (UsageError)."""
    (dt_s,) = parse_numbers("--dt", args.dt, (1,))
    dt_s = in_range_option("--dt", dt_s, *validate.DT_RANGE_S, unit="s")
    max_steps = int_option("--max-steps", args.max_steps, 1, validate.MAX_STEPS)
    return dt_s, max_steps


def simulation_config(args, dt_s: float, max_steps: int):
    """The :class:`kdiff.config.Config` the options give: ``--preset`` and its
    variants, with ``--conclusions`` or ``--controller`` when given
    (:func:`apply_controller`; UsageError naming the option)."""
    from kdiff import config as config_mod

    try:
        cfg = config_mod.preset(
            args.preset,
            args.sensor,
            gate=args.gate,
            integrator=args.integrator,
            dt_s=dt_s,
            max_steps=max_steps,
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    return apply_controller(args, cfg)


def simulation_scenario(scene: Scene, cfg):
    """:func:`kdiff.world.make_scenario` of ``scene`` for ``cfg``'s robot, or a
    UsageError naming the option a refusal is about."""
    from kdiff.world.scenario import make_scenario

    try:
        return make_scenario(
            scene.start,
            scene.target,
            scene.obstacles,
            heading_rad=scene.heading_rad,
            robot_radius_mm=float(cfg.robot.radius_mm),
            arena_mm=scene.arena,
        )
    except ValueError as e:
        raise UsageError(f"{scenario_option(str(e))}: {e}") from None


def scene_options(args) -> tuple[list[tuple[float, ...]], tuple[float, ...] | None]:
    """The parsed ``--obstacle`` list and ``--arena`` (None without walls)."""
    obstacles = [
        parse_numbers("--obstacle", o, (2, 3, 4)) for o in getattr(args, "obstacle", [])
    ]
    arena = getattr(args, "arena", None)
    return obstacles, None if arena is None else parse_numbers("--arena", arena, (2, 4))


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


def check_output_path(option: str, path: str) -> None:
    """Refuse an output path that cannot be written, before any work is done.

    A UsageError naming ``option`` when ``path`` is empty or holds a NUL, is a
    directory or another non-regular file (a device), or its directory is
    missing, is not a directory (a path under a regular file) or cannot take
    a new file (tried: a file is created there and removed).
    """
    if "\0" in path or not path:
        raise UsageError(f"{option}: {path!r} is not a valid file name")
    directory = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise UsageError(f"{option}: {path!r} is a directory")
    if not os.path.isdir(directory):
        what = "is not a directory" if os.path.exists(directory) else "does not exist"
        raise UsageError(f"{option}: directory of {path!r} {what}")
    if os.path.exists(path) and not os.path.isfile(path):
        raise UsageError(f"{option}: {path!r} is not a regular file")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise UsageError(f"{option}: directory of {path!r} is not writable")
    probe = os.path.join(directory, f".tmp-kdiff-probe-{os.getpid()}")
    try:  # root passes os.access everywhere, /proc included: try for real
        os.close(os.open(probe, os.O_CREAT | os.O_WRONLY, 0o600))
        os.unlink(probe)
    except OSError as e:
        raise UsageError(
            f"{option}: directory of {path!r} is not writable: {e.strerror or e}"
        ) from None


def scenario_option(message: str) -> str:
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


def int_option(option: str, text: str, minimum: int, maximum: int | None = None):
    try:
        v = int(text)
    except ValueError:
        raise UsageError(f"{option}: {text!r} is not an integer") from None
    if v < minimum or (maximum is not None and v > maximum):
        bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise UsageError(f"{option}: must be {bound}, got {text!r}")
    return v


def one_line(message: str) -> str:
    """``message`` with line breaks and other control characters escaped, so
    an error naming a user's raw argument stays one line."""
    return "".join(
        ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii")
        for ch in message
    )


def load_conclusions(spec: str):
    """``(avoid (27, 2), goal (9, 2))`` from ``FILE`` or ``FILE:KEY``
    (:func:`kdiff.io.conclusions.load_conclusions`), a UsageError naming
    ``--conclusions`` on any fault."""
    try:
        return conclusion_files.load_conclusions(spec)
    except ValueError as e:
        raise UsageError(f"--conclusions: {e}") from None


def viz_runs():
    """:mod:`kdiff.viz.runs`, drawing off screen (matplotlib's Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    from kdiff.viz import runs

    return runs


def write_plot(path: str, fig, option: str = "--plot") -> None:
    """Write ``fig`` to ``path`` as a compact PNG, atomically
    (:func:`kdiff.viz.plotting.save_figure`), or a UsageError naming ``option``."""
    from kdiff.viz import plotting

    try:
        plotting.save_figure(fig, path)
    except OSError as e:
        raise UsageError(
            f"{option}: cannot write {path!r}: {e.strerror or e}"
        ) from None
