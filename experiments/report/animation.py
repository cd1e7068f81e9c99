"""Report step of experiments/animation.py: results/animation.gif and its text.

:func:`gif` renders the recorded run with :func:`kdiff.viz.animation.animate`
(the top-down stand-in for the paper's "immersive virtual environment") and
refuses a GIF over :data:`MAX_GIF_BYTES`; :func:`markdown` writes the
fragment results/animation.md.
"""

from __future__ import annotations

import matplotlib.pyplot as plt

from kdiff.viz import animation

MAX_GIF_BYTES = 1_000_000


def gif(path, trajectory, scenario, cfg, *, num_frames, fps, dpi, title):
    """Write the animated run to ``path``; returns ``(frames, bytes)``.

    Raises:
        RuntimeError: when the GIF is over :data:`MAX_GIF_BYTES`.
    """
    anim, fig = animation.animate(
        trajectory, scenario, cfg, num_frames=num_frames, title=title
    )
    frames = len(animation.frame_indices(trajectory.valid, num_frames))
    size = animation.save_gif(anim, path, fps=fps, dpi=dpi)
    plt.close(fig)
    if size > MAX_GIF_BYTES:
        raise RuntimeError(
            f"{path} is {size} bytes (> {MAX_GIF_BYTES}); lower --frames or --dpi"
        )
    return frames, size


def markdown(
    start, target, obstacles, summary, frames, size, fps, dpi, quick, prov
) -> str:
    """results/animation.md: what the animation shows and the run it shows."""
    return "\n".join(
        [
            "## The virtual environment",
            "",
            *(["**QUICK toy-size run: a few frames only.**", ""] if quick else []),
            'The paper ran its simulation in "an immersive virtual '
            'environment" before the real robot (abstract) but shows none of '
            "it. Our stand-in (`kdiff.viz.animation`) is a top-down 2-D view of "
            "the simulated state, not a 3-D scene: the body (green, with its "
            "heading), every sensor ray (orange where it sees a square, grey "
            "at full range), the path so far (red where the avoidance "
            "controller acted) and a readout of time, wheel speeds and the "
            "active controller. The rays are recomputed from the recorded "
            "poses with the simulator's own sensor functions.",
            "",
            f"Start {start} facing the target, target {target}, squares "
            f"{list(obstacles)} (side 50 mm): {summary}. "
            f"{frames} frames at {fps} fps, dpi {dpi}, "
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
    )
