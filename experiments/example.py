"""One example trajectory -> results/example_trajectory.png and example.md.

The paper preset on Table 2's first scenario (start (0, 0) facing the target,
target (300, 400), obstacle (100, 100)): the arena with the path (red where the
avoidance controller acted) above, the commanded wheel speeds below.
Usage: ``python -m experiments.example [--quick] [--out results]``.
"""

from __future__ import annotations

import os

import jax

import kdiff
from experiments import _common
from kdiff.io import provenance
from kdiff.viz import plotting

START, TARGET, OBSTACLE = (0.0, 0.0), (300.0, 400.0), (100.0, 100.0)


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    cfg = kdiff.preset("paper", max_steps=60 if args.quick else 400)
    scenario = kdiff.make_scenario(START, TARGET, [OBSTACLE])
    trajectory, metrics = jax.jit(kdiff.rollout)(cfg, scenario)
    title = (
        f"paper preset: {float(metrics.path_length_mm):.1f} mm, "
        f"{int(metrics.steps)} steps, reached={bool(metrics.reached)}"
    )
    fig = plotting.trajectory_figure(trajectory, scenario, float(cfg.robot.dt_s), title)
    plotting.save_figure(fig, os.path.join(args.out, "example_trajectory.png"))
    prov = provenance.provenance(config=kdiff.config.to_dict(cfg))
    provenance.write_text_atomic(
        os.path.join(args.out, "example.md"),
        "\n".join(
            [
                "## Example trajectory",
                "",
                f"Start {START} facing the target, target {TARGET}, obstacle "
                f"{OBSTACLE} (side 50 mm), `kdiff.preset('paper')`: {title}. Red: "
                "the avoidance controller acted; dashed: where the obstacle is "
                "within the 50 mm sensor range.",
                "",
                "![example trajectory](example_trajectory.png)",
                "",
                f"Provenance: git {prov['git']['revision']}, jax {prov['jax']}, "
                f"{prov['device']}.",
                "",
            ]
        ),
    )
    print(f"[example] {title}", flush=True)
    return metrics


if __name__ == "__main__":
    _common.command_line(main, "example")
