"""The virtual environment: an animated run -> results/animation.gif, animation.md.

The paper tested its controllers in "an immersive virtual environment" before
the real robot (abstract) but shows none of it. This renders our stand-in
(:mod:`kdiff.animation`): the Khepera II body (35 mm radius) with its eight IR
beams and the paper's long-range front sensor, driving around two squares to
the target of Table 2's first row. Every frame is the simulated state itself.
Usage: ``python -m experiments.animation [--quick] [--out results]``.
"""

from __future__ import annotations

import argparse
import os

import jax
import matplotlib.pyplot as plt

import kdiff
from kdiff import animation, provenance

START, TARGET = (0.0, 0.0), (300.0, 400.0)
# Table 2's obstacle (100, 100) and a second square further along the way.
OBSTACLES = ((100.0, 100.0), (215.0, 300.0))
MAX_GIF_BYTES = 1_000_000


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="a few frames (tests)")
    parser.add_argument("--preset", default="khepera")
    parser.add_argument("--sensor", default="long")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--fps", type=int, default=12)
    parser.add_argument("--dpi", type=int, default=60)
    parser.add_argument("--max-steps", type=int, default=400)
    args = parser.parse_args(argv)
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
    anim, fig = animation.animate(
        trajectory,
        scenario,
        cfg,
        num_frames=args.frames,
        title=f"kdiff virtual environment: {args.preset}/{args.sensor}",
    )
    frames = len(animation.frame_indices(trajectory.valid, args.frames))
    path = os.path.join(args.out, "animation.gif")
    size = animation.save_gif(anim, path, fps=args.fps, dpi=args.dpi)
    plt.close(fig)
    if size > MAX_GIF_BYTES:
        raise RuntimeError(
            f"{path} is {size} bytes (> {MAX_GIF_BYTES}); lower --frames or --dpi"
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
        "\n".join(
            [
                "## The virtual environment",
                "",
                *(
                    ["**QUICK toy-size run: a few frames only.**", ""]
                    if args.quick
                    else []
                ),
                'The paper ran its simulation in "an immersive virtual '
                'environment" before the real robot (abstract) but shows none of '
                "it. Our stand-in (`kdiff.animation`) is a top-down 2-D view of "
                "the simulated state, not a 3-D scene: the body (green, with its "
                "heading), every sensor ray (orange where it sees a square, grey "
                "at full range), the path so far (red where the avoidance "
                "controller acted) and a readout of time, wheel speeds and the "
                "active controller. The rays are recomputed from the recorded "
                "poses with the simulator's own sensor functions.",
                "",
                f"Start {START} facing the target, target {TARGET}, squares "
                f"{list(OBSTACLES)} (side 50 mm): {summary}. "
                f"{frames} frames at {args.fps} fps, dpi {args.dpi}, "
                f"{size / 1024:.0f} KiB.",
                "",
                "![the virtual environment](animation.gif)",
                "",
                "The live, interactive version (sliders for the obstacle and the "
                "target that re-run the jitted simulation) is "
                "`notebooks/03_virtual_environment.ipynb`.",
                "",
                f"Provenance: git {prov['git']['revision']}, jax {prov['jax']}, "
                f"{prov['device']}.",
                "",
            ]
        ),
    )
    print(f"[animation] {summary}; wrote {path} ({size} bytes)", flush=True)
    return {"metrics": metrics, "gif_bytes": size, "frames": frames}


if __name__ == "__main__":
    main()
