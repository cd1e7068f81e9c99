"""The virtual environment: an animated run -> results/animation.gif, animation.md.

The paper tested its controllers in "an immersive virtual environment" before
the real robot (abstract) but shows none of it. This renders our stand-in
(:mod:`kdiff.viz.animation`): the Khepera II body (35 mm radius) with its eight IR
beams and the paper's long-range front sensor, driving around two squares to
the target of Table 2's first row. Every frame is the simulated state itself.
This script runs the simulation and writes the provenance; its report step
(:mod:`experiments.report.animation`) renders the GIF and writes the Markdown.
Usage: ``python -m experiments.animation [--quick] [--out results]``.
"""

from __future__ import annotations

import os

import jax

import kdiff
from experiments import _common
from experiments.report import animation as report
from kdiff.io import provenance

START, TARGET = (0.0, 0.0), (300.0, 400.0)
# Table 2's obstacle (100, 100) and a second square further along the way.
OBSTACLES = ((100.0, 100.0), (215.0, 300.0))


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="a few frames (tests)")
    parser.add_argument("--preset", default="khepera", choices=kdiff.config.PRESETS)
    parser.add_argument("--sensor", default="long", choices=kdiff.config.SENSORS)
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--fps", type=int, default=12)
    parser.add_argument("--dpi", type=int, default=60)
    parser.add_argument("--max-steps", type=int, default=400)
    args = parser.parse_args(argv)
    _common.at_least(args, 1, "frames", "fps", "dpi", "max_steps")
    if args.quick:
        args.frames = 4
    cfg = kdiff.preset(args.preset, args.sensor, max_steps=args.max_steps)
    scenario = kdiff.make_scenario(
        START, TARGET, OBSTACLES, robot_radius_mm=float(cfg.robot.radius_mm)
    )
    trajectory, metrics = jax.jit(kdiff.rollout)(cfg, scenario)
    outcome = (
        "reached the target"
        if bool(metrics.reached)
        else ("collided" if bool(metrics.collided) else "timed out")
    )
    summary = (
        f"{args.preset}/{args.sensor}: {outcome} after {int(metrics.steps)} steps "
        f"({float(metrics.time_s):.2f} s), path {float(metrics.path_length_mm):.1f} "
        f"mm, min clearance {float(metrics.min_clearance_mm):.1f} mm"
    )
    path = os.path.join(args.out, "animation.gif")
    frames, size = report.gif(
        path,
        trajectory,
        scenario,
        cfg,
        num_frames=args.frames,
        fps=args.fps,
        dpi=args.dpi,
        title=f"kdiff virtual environment: {args.preset}/{args.sensor}",
    )
    prov = provenance.provenance(
        config=kdiff.config.to_dict(cfg),
        frames=frames,
        fps=args.fps,
        dpi=args.dpi,
        gif_bytes=size,
        quick=args.quick,
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "animation_provenance.json"), prov
    )
    provenance.write_text_atomic(
        os.path.join(args.out, "animation.md"),
        report.markdown(
            START,
            TARGET,
            OBSTACLES,
            summary,
            frames,
            size,
            args.fps,
            args.dpi,
            args.quick,
            prov,
        ),
    )
    print(f"[animation] {summary}; wrote {path} ({size} bytes)", flush=True)
    return {"metrics": metrics, "gif_bytes": size, "frames": frames}


if __name__ == "__main__":
    _common.command_line(main, "animation")
