"""``python -m kdiff emulate``, ``drive`` and ``calibrate``.

- ``emulate (--pty | --listen HOST:PORT)`` starts a Khepera II emulator
  (:mod:`kdiff.hardware.emulator`) in the scenario ``simulate``'s options give,
  with its imperfections (``--noise LEVEL``, one option per parameter of
  :class:`kdiff.hardware.emulator.EmulatorParams`), and prints its address
  (:func:`run_emulate`).
- ``drive --port PORT --target X,Y`` runs the controllers on the robot at
  ``PORT`` (a pyserial URL) in real time (:func:`kdiff.hardware.runner.drive`),
  with ``simulate``'s options, optional ``--conclusions`` (mm/s) and an IR
  calibration; exit status 0 when the target was reached, 1 otherwise, 2 for
  bad input (:func:`run_drive`).
- ``calibrate --port PORT --out FILE.json`` records an IR sweep against a white
  wall (:func:`kdiff.hardware.ir.record_sweep`) and saves
  :func:`kdiff.hardware.ir.fit_ir_model`'s fit for ``drive --ir-calibration``
  (:func:`run_calibrate`).

Every option is described in the three functions' docstrings.
"""

from __future__ import annotations

import math
import signal
import sys
import threading

from kdiff import validate
from kdiff.cli import args as kcli
from kdiff.cli import interrupt
from kdiff.cli.args import (
    UsageError,
    add_controller_options,
    apply_controller,
    parse_numbers,
)
from kdiff.io import trajectory_csv
from kdiff.io.provenance import write_csv_atomic

EMULATOR_OPTIONS = (
    ("--lag-s", "lag_s", "speed-controller time constant, s"),
    ("--slip-sd", "slip_sd", "relative sd of wheel slip"),
    ("--encoder-noise-ticks", "encoder_noise_ticks", "counter noise per 10 ms"),
    ("--ir-noise-counts", "ir_noise_counts", "IR noise sd, counts"),
    ("--ir-ambient-counts", "ir_ambient_counts", "IR ambient floor, counts"),
    ("--ir-gain-spread", "ir_gain_spread", "relative sd of IR gains"),
    ("--ir-refresh-s", "ir_refresh_s", "proximity refresh period, s"),
    ("--speed-unit-mm-s", "speed_unit_mm_s", "true speed of one D unit"),
)


def _scene_options(p, start_required: bool) -> None:
    p.add_argument(
        "--start",
        required=start_required,
        default=None if start_required else "0,0",
        help="X,Y[,HEADING_DEG] in mm (and deg)",
    )
    p.add_argument("--preset", choices=("paper", "khepera"), default="paper")
    p.add_argument("--sensor", choices=("short", "long"), default="short")


def add_parsers(sub) -> None:
    """Add ``emulate`` and ``drive`` to :func:`kdiff.cli.build_parser`'s subparsers."""
    em = sub.add_parser("emulate", help="serve a Khepera II emulator")
    where = em.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="on a pseudo-terminal")
    where.add_argument("--listen", metavar="HOST:PORT", help="on a TCP socket")
    _scene_options(em, start_required=True)
    em.add_argument("--target", help="X,Y in mm (sets the default heading)")
    kcli.add_scene_options(em)
    em.add_argument("--noise", default="0", help="noise level (0 ideal, 1 realistic)")
    for option, _, text in EMULATOR_OPTIONS:
        em.add_argument(option, default=None, help=text)
    em.add_argument("--baud", default=None, help="line rate for the latency (0 none)")
    em.add_argument("--seed", default="0", help="seed of the noise")
    em.add_argument("--time-scale", default="1", help="clock speed-up factor")

    ca = sub.add_parser("calibrate", help="fit the IR curve from a wall sweep")
    ca.add_argument("--port", required=True, help="pyserial URL of the robot")
    ca.add_argument("--out", required=True, metavar="FILE.json", help="the fit")
    ca.add_argument("--sweep", metavar="FILE.csv", help="also write the sweep log")
    ca.add_argument("--step-mm", default="5", help="back-off per step")
    ca.add_argument("--steps", default="16", help="number of steps")
    ca.add_argument("--samples", default="5", help="readings per step")
    ca.add_argument("--baud", default="38400", help="serial line rate")

    dr = sub.add_parser("drive", help="run the controllers on a robot")
    dr.add_argument("--port", required=True, help="pyserial URL of the robot")
    dr.add_argument("--target", required=True, help="X,Y in mm")
    _scene_options(dr, start_required=False)
    dr.add_argument("--gate", choices=("hard", "smooth"), default="hard")
    dr.add_argument("--dt", default="0.05", help="sample period T in s")
    dr.add_argument("--max-steps", default="1200", help="step budget")
    add_controller_options(dr)
    dr.add_argument("--ir-calibration", metavar="FILE.json", help="IR calibration")
    dr.add_argument(
        "--floor-samples", default="0", help="measure the IR floor first (N reads)"
    )
    dr.add_argument("--trajectory", metavar="FILE.csv", help="write the trajectory")
    dr.add_argument("--log", metavar="FILE.csv", help="command/reply log")
    dr.add_argument("--baud", default="38400", help="serial line rate")
    dr.add_argument("--timeout-s", default="0.2", help="reply timeout")
    dr.add_argument("--retries", default="2", help="resends per command")
    dr.add_argument("--time-scale", default="1", help="clock speed-up (emulators)")
    dr.add_argument("--json", action="store_true", help="print one JSON object")


def _nonnegative(option: str, text: str) -> float:
    v = parse_numbers(option, text, (1,))[0]
    if v < 0:
        raise UsageError(f"{option}: must be >= 0, got {text!r}")
    return v


def _scenario(args, cfg, target):
    from kdiff.world.scenario import make_scenario

    start = parse_numbers("--start", args.start, (2, 3))
    obstacles, arena = kcli.scene_options(args)
    heading = math.radians(start[2]) if len(start) == 3 else None
    if heading is None and target is None:
        heading = 0.0
    try:
        return make_scenario(
            start[:2],
            target if target is not None else start[:2],
            obstacles,
            heading_rad=heading,
            robot_radius_mm=float(cfg.robot.radius_mm),
            arena_mm=arena,
        )
    except ValueError as e:
        raise UsageError(f"{kcli.scenario_option(str(e))}: {e}") from None


def _emulator_params(args):
    from kdiff.hardware import emulator, emulator_params

    level = _nonnegative("--noise", args.noise)
    if level > emulator_params.NOISE_MAX:
        bound = f"[0, {emulator_params.NOISE_MAX:g}]"
        raise UsageError(f"--noise: must be in {bound}, got {args.noise!r}")
    seed = kcli.int_option("--seed", args.seed, 0)
    overrides = {}
    options = {"baud": "--baud"}
    for option, field, _ in EMULATOR_OPTIONS:
        options[field] = option
        text = getattr(args, field)
        if text is not None:
            overrides[field] = _nonnegative(option, text)
    if args.baud is not None:
        overrides["baud"] = _nonnegative("--baud", args.baud)
    try:
        return emulator.noisy_params(level, seed=seed, **overrides)
    except ValueError as e:  # "EmulatorParams.FIELD must be ...": name the option
        field = str(e).partition(" ")[0].rpartition(".")[2]
        raise UsageError(f"{options.get(field, '--noise')}: {e}") from None


def run_emulate(args) -> int:
    """``emulate``: serve a Khepera II emulator until a signal.

    ``emulate (--pty | --listen HOST:PORT)`` starts a Khepera II emulator
    (:mod:`kdiff.hardware.emulator`) in the scenario ``simulate``'s options give
    (``--start``, ``--obstacle`` squares or rectangles, ``--arena`` walls, which
    the IR sensors read and the body stalls against, ``--preset``, ``--sensor``;
    ``--target`` only sets the default start heading, facing it) and prints its
    address on one line of stdout: the pseudo-terminal's device path, or
    ``socket://HOST:PORT``. It serves one client at a time until SIGINT or
    SIGTERM. The imperfections are ``--noise LEVEL``
    (:func:`kdiff.hardware.emulator.noisy_params`: 0 ideal, 1 a realistic Khepera
    II) and one option per parameter of
    :class:`kdiff.hardware.emulator.EmulatorParams` (``--lag-s``, ``--slip-sd``,
    ``--encoder-noise-ticks``, ``--ir-noise-counts``, ``--ir-ambient-counts``,
    ``--ir-gain-spread``, ``--ir-refresh-s``, ``--baud``, ``--speed-unit-mm-s``,
    ``--seed``), which override the level's value (``--baud`` at any level, 0
    included); ``--time-scale S`` runs its clock S times faster than real time.
    Each option is range-checked before anything starts (the level in [0, 10],
    the time scale in [0.01, 100], the baud rate 0 or 300-1000000, each
    parameter as :data:`kdiff.hardware.emulator_params.RANGES` says): one line
    naming it, exit status 2. ``--listen`` takes an IPv6 address in brackets
    (``[::1]:10020``); port 0 is any free one. A misbehaving client ends only
    its own session (:mod:`kdiff.hardware.transport`).
    """
    from kdiff.config import preset
    from kdiff.hardware import emulator, transport
    from kdiff.hardware.clock import RealClock

    params = _emulator_params(args)
    scale = _time_scale_option(args.time_scale)
    target = (
        None if args.target is None else parse_numbers("--target", args.target, (2,))
    )
    host, port = (None, None) if args.listen is None else _listen(args.listen)
    try:
        cfg = preset(args.preset, args.sensor)
    except ValueError as e:
        raise UsageError(str(e)) from None
    scenario = _scenario(args, cfg, target)
    emu = emulator.KheperaEmulator(cfg, scenario, params, RealClock(scale))
    if args.pty:
        server = transport.serve_pty(emu)
        print(server.path, flush=True)
    else:
        try:
            server = transport.serve_tcp(emu, host, port)
        except OSError as e:
            raise UsageError(
                f"--listen: cannot listen on {args.listen!r}: {e}"
            ) from None
        print(server.url, flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):
        if not server.thread.is_alive():
            break
    server.stop()
    if server.error is not None:  # a bug, not a client's doing: say so
        error = f"the emulator stopped: {server.error!r}"
        print(f"kdiff: internal error: {error}", file=sys.stderr)
        return 1
    return 0


def _listen(text: str) -> tuple[str, int]:
    """``--listen HOST:PORT`` (IPv6 in brackets, ``[::1]:PORT``; port 0: any
    free one) as ``(host, port)``, or a UsageError naming the option."""
    host, sep, port_text = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        if ":" not in host:
            raise UsageError(f"--listen: {text!r}: brackets are for IPv6 addresses")
    elif ":" in host:
        raise UsageError(
            f"--listen: {text!r}: an IPv6 address goes in brackets, [::1]:PORT"
        )
    if not sep or not host:
        raise UsageError(f"--listen: expected HOST:PORT, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise UsageError(f"--listen: port {port_text!r} is not an integer") from None
    if not 0 <= port <= 65535:
        raise UsageError(f"--listen: port {port} is outside 0-65535 (0: any free)")
    return host, port


def run_drive(args) -> int:
    """``drive``: run the controllers on a robot in real time; the exit status.

    ``drive --port PORT --target X,Y`` runs the controllers on the robot at
    ``PORT`` (a pyserial URL: ``/dev/ttyUSB0``, ``socket://HOST:PORT``, a pty
    path) in real time (:func:`kdiff.hardware.runner.drive`), with ``simulate``'s
    options: ``--start`` (the odometry's origin; default ``0,0`` facing the
    target), ``--preset``, ``--sensor``, ``--gate``, ``--dt``, ``--max-steps``,
    ``--json``, ``--trajectory FILE.csv`` (``simulate``'s format), and
    ``--conclusions FILE[:KEY]``: an npz with arrays ``avoid`` (27, 2) and
    ``goal`` (9, 2) in mm/s, or, with ``:KEY``, the arrays ``KEY/avoid`` and
    ``KEY/goal`` of a keyed file such as results/table2_conclusions.npz
    (``results/table2_conclusions.npz:paper/row1/full_horizon_gradient``).
    ``--ir-calibration FILE.json`` is a fit from
    :func:`kdiff.hardware.ir.fit_ir_model`; ``--floor-samples N`` first
    re-measures the IR floor from N readings (nothing may be within 5 cm of the
    robot at the start: :func:`kdiff.hardware.ir.calibrate_floor`);
    ``--log LOG.csv`` gets every command and reply with its time (columns
    ``t_s,kind,line``; default: next to the trajectory, ``FILE.csv.log.csv``).
    ``--baud``, ``--timeout-s`` and ``--retries`` set the link; ``--time-scale S``
    runs the runner's clock S times faster than real time, to match an emulator
    started with the same option (leave it at 1 for a robot). Every output path
    is checked before the robot moves. The motors stop on arrival, on any error,
    on a quiet link and on SIGINT, SIGTERM or SIGHUP (:mod:`kdiff.cli.interrupt`:
    a second signal does not cut the stop or the files short). The exit status
    is 0 when the target was reached, 1 otherwise, 2 for bad input (one line on
    stderr); on a signal the log and the trajectory so far are written
    (atomically: each file is whole or absent), one line says so, and the
    status is 128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM).
    """
    from kdiff.hardware import client as client_mod
    from kdiff.hardware import protocol, runner
    from kdiff.hardware.clock import RealClock

    target = parse_numbers("--target", args.target, (2,))
    dt_s = kcli.in_range_option(
        "--dt", kcli.positive_option("--dt", args.dt), *validate.DT_RANGE_S, unit="s"
    )
    max_steps = kcli.int_option("--max-steps", args.max_steps, 1, validate.MAX_STEPS)
    baud = _baud_option(args.baud)
    timeout_s = kcli.positive_option("--timeout-s", args.timeout_s)
    retries = kcli.int_option("--retries", args.retries, 0)
    scale = _time_scale_option(args.time_scale)
    floor_samples = kcli.int_option("--floor-samples", args.floor_samples, 0)
    log_path = args.log or (args.trajectory + ".log.csv" if args.trajectory else None)
    option = "--log" if args.log else "--trajectory"
    for name, path in (("--trajectory", args.trajectory), (option, log_path)):
        if path is not None:
            kcli.check_output_path(name, path)
    cfg = _drive_config(args, dt_s, max_steps)
    ir_model = _load_ir_model(args.ir_calibration)
    scenario = _scenario(args, cfg, target)
    try:
        import serial  # noqa: F401
    except ImportError:
        raise UsageError(
            "drive needs pyserial: pip install 'kdiff[hardware]'"
        ) from None
    log = client_mod.CommandLog()
    with interrupt.stop_signals() as signals:
        try:
            client = client_mod.KheperaClient.open(
                args.port, baud, timeout_s=timeout_s, retries=retries, log=log
            )
        except protocol.ProtocolError as e:
            raise UsageError(f"--port: {e}") from None
        error = None
        try:
            with client:
                result = runner.drive(
                    client,
                    cfg,
                    [float(v) for v in scenario.start],
                    target,
                    ir_model,
                    clock=RealClock(scale),
                    on_overrun=_overrun_warning(dt_s),
                    floor_samples=floor_samples,
                )
                signals.hold()  # the motors are stopped: nothing cuts the files
        except protocol.ProtocolError as e:
            error, result = e, None
        finally:
            signals.hold()
            if log_path:
                _write_output(option, log_path, log.write)
    if error is not None:
        print(f"kdiff: error: {error}; {_stop_state(error)}", file=sys.stderr)
        return 1
    interrupted = result.outcome == "interrupted"
    if not interrupted:
        _print_drive_summary(result, args.json)
    if args.trajectory:
        _write_output(
            "--trajectory",
            args.trajectory,
            lambda path: trajectory_csv.write_trajectory_csv(path, result),
        )
    if interrupted:
        e = result.error
        print(
            f"kdiff: interrupted ({e or 'SIGINT'}) after {result.steps} steps; "
            f"{_stop_state(e)}",
            file=sys.stderr,
        )
        return getattr(e, "exit_status", 130)
    return 0 if result.outcome == "reached" else 1


def _stop_state(error) -> str:
    """What a run that ended on ``error`` left the motors doing, in words."""
    if getattr(error, "motors_stopped", False):
        return "motors stopped"
    return "the stop D,0,0 was not acknowledged: the robot may still move"


def _write_output(option: str, path: str, write) -> None:
    """``write(path)``, or a UsageError naming ``option`` (a disk that filled
    or a directory that went away after :func:`kdiff.cli.args.check_output_path`)."""
    try:
        write(path)
    except OSError as e:
        raise UsageError(
            f"{option}: cannot write {path!r}: {e.strerror or e}"
        ) from None


def _baud_option(text: str) -> int:
    """``--baud`` of ``drive`` and ``calibrate``: an integer line rate in
    :data:`kdiff.hardware.protocol.BAUD_MIN` .. ``BAUD_MAX``."""
    from kdiff.hardware import protocol

    return kcli.int_option("--baud", text, protocol.BAUD_MIN, protocol.BAUD_MAX)


def _time_scale_option(text: str) -> float:
    """``--time-scale`` in :data:`kdiff.hardware.clock.TIME_SCALE_RANGE`."""
    from kdiff.hardware.clock import TIME_SCALE_RANGE

    scale = kcli.positive_option("--time-scale", text)
    return kcli.in_range_option("--time-scale", scale, *TIME_SCALE_RANGE, unit="")


def _load_ir_model(path):
    """``--ir-calibration``: the IR model saved at ``path``, or None (default)."""
    from kdiff.hardware import ir

    if not path:
        return None
    try:
        return ir.load_ir_model(path)
    except ValueError as e:
        raise UsageError(f"--ir-calibration: {e}") from None


def _overrun_warning(dt_s: float):
    """``drive``'s ``on_overrun``: one warning line a late cycle, on stderr."""

    def overrun(k, late_s):
        print(
            f"kdiff: warning: cycle {k} ended {late_s * 1e3:.1f} ms after its "
            f"deadline (T = {dt_s * 1e3:.0f} ms)",
            file=sys.stderr,
        )

    return overrun


def _drive_config(args, dt_s: float, max_steps: int):
    """``drive``'s configuration: the preset, with ``--conclusions`` or
    ``--controller`` if given."""
    from kdiff.config import preset

    try:
        cfg = preset(
            args.preset, args.sensor, gate=args.gate, dt_s=dt_s, max_steps=max_steps
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    return apply_controller(args, cfg)


def _print_drive_summary(result, as_json: bool) -> None:
    """One line: the outcome, odometry path, steps and timing (or JSON)."""
    import json

    summary = {
        "outcome": result.outcome,
        "steps": result.steps,
        "path_length_mm": result.path_length_mm,
        "overruns": result.overruns,
        "worst_cycle_s": result.worst_cycle_s,
        "final_pose": list(result.rows[-1][1:4]) if result.rows else None,
    }
    if as_json:
        print(json.dumps(summary))
    else:
        print(
            f"{result.outcome}: odometry path {result.path_length_mm:.2f} mm in "
            f"{result.steps} steps, {result.overruns} overrun(s), worst cycle "
            f"{result.worst_cycle_s * 1e3:.1f} ms"
        )


def run_calibrate(args) -> int:
    """``calibrate``: record an IR sweep and save its fit.

    ``calibrate --port PORT --out FILE.json`` runs
    :func:`kdiff.hardware.ir.record_sweep` (the robot starts touching a white
    wall with its front, backs off ``--steps`` steps of ``--step-mm``, reading
    ``--samples`` times at each; the last steps must be beyond 50 mm) and saves
    :func:`kdiff.hardware.ir.fit_ir_model`'s fit for ``drive --ir-calibration``;
    ``--sweep FILE.csv`` also keeps the readings (``distance_mm,ir0..ir7``).
    Both paths are checked before the robot moves. A sweep in which no sensor
    rose above its floor (no wall in view) is refused (exit 1, no fit
    written). The motors stop at the end, on any error and on SIGINT, SIGTERM
    or SIGHUP, which write nothing and exit with 128 + the signal's number
    after one line (:mod:`kdiff.cli.interrupt`).
    """
    from kdiff.hardware import client as client_mod
    from kdiff.hardware import ir, protocol

    step_mm = kcli.positive_option("--step-mm", args.step_mm)
    steps = kcli.int_option("--steps", args.steps, 1)
    samples = kcli.int_option("--samples", args.samples, 1)
    baud = _baud_option(args.baud)
    for option, path in (("--out", args.out), ("--sweep", args.sweep)):
        if path is not None:
            kcli.check_output_path(option, path)
    with interrupt.stop_signals() as signals:
        try:
            client = client_mod.KheperaClient.open(args.port, baud)
        except protocol.ProtocolError as e:
            raise UsageError(f"--port: {e}") from None
        try:
            with client:
                d, r = ir.record_sweep(client, step_mm, steps, samples)
        except protocol.ProtocolError as e:
            print(f"kdiff: error: {e}; {_stop_state(e)}", file=sys.stderr)
            return 1
        except KeyboardInterrupt as e:
            signals.hold()
            print(
                f"kdiff: interrupted ({e or 'SIGINT'}) during the sweep, nothing "
                f"written; {_stop_state(e)}",
                file=sys.stderr,
            )
            return getattr(e, "exit_status", 130)
        signals.hold()  # the motors are stopped: nothing cuts the files
    if args.sweep:
        _write_output(
            "--sweep",
            args.sweep,
            lambda path: write_csv_atomic(
                path,
                ("distance_mm", *(f"ir{i}" for i in range(protocol.NUM_IR))),
                (
                    [f"{x:.3f}", *(str(int(v)) for v in row)]
                    for x, row in zip(d, r, strict=True)
                ),
            ),
        )
    try:
        model = ir.fit_ir_model(d, r)
    except ValueError as e:
        print(f"kdiff: error: sweep: {e}", file=sys.stderr)
        return 1
    _write_output("--out", args.out, lambda path: ir.save_ir_model(model, path))
    print(f"calibration of {len(d)} readings -> {args.out}")
    return 0


COMMANDS = {"emulate": run_emulate, "drive": run_drive, "calibrate": run_calibrate}
