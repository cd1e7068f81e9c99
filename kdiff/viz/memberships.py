"""The Gaussian memberships of a controller, learned beside the paper's.

:func:`membership_figure` draws one panel per input of both rule bases
(section 4.1: ``d_g``, ``d_a``, ``d_d`` of the avoidance controller over
``[0, R]``; heading error and distance of the goal controller), each set
``exp(-(x - c)^2 / (2 w^2))`` of the learned controller as a solid line and,
when given, those of a reference (the paper's) dashed beneath it; the
universes of :func:`kdiff.model.learnable.universes` are dotted, and the
axes extend to show a centre that moved past them. Pure presentation: no
simulation; :func:`plot_memberships` writes the PNG.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from kdiff.config import Config
from kdiff.model import learnable, sensors
from kdiff.viz.plotting import save_figure

AVOID_INPUTS = ("d_g (left) mm", "d_a (front) mm", "d_d (right) mm")
GOAL_INPUTS = ("heading error rad", "distance to target mm")


def _panel(ax, centers, widths, x, style, label):
    for i, (c, w) in enumerate(zip(centers, widths, strict=True)):
        mu = np.exp(-0.5 * ((x - c) / w) ** 2)
        ax.plot(x, mu, style, color=f"C{i % 10}", label=label if i == 0 else None)


def membership_figure(learned: Config, reference: Config | None = None):
    """A figure of ``learned``'s memberships (solid) over ``reference``'s
    (dashed; e.g. ``kdiff.preset(...)``, the paper's), one panel per input:
    three avoidance inputs on the top row, the two goal inputs below."""
    ranges = np.asarray(sensors.input_ranges(learned.sensors))
    u_avoid, u_goal = (np.asarray(u) for u in learnable.universes(ranges))
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5))
    rows = (
        ("avoid", u_avoid, AVOID_INPUTS, axes[0]),
        ("goal", u_goal, GOAL_INPUTS, axes[1]),
    )
    for name, universe, labels, row in rows:
        for k, label in enumerate(labels):
            ax = row[k]
            lo, hi = universe[k]
            drawn = [(learned, "-", "learned")]
            if reference is not None:
                drawn.insert(0, (reference, "--", "reference"))
            sets = [getattr(cfg.controller, name) for cfg, _, _ in drawn]
            every = np.concatenate([np.asarray(v.centers)[k] for v in sets])
            x = np.linspace(min(lo, every.min()), max(hi, every.max()), 400)
            for v, (_, style, legend) in zip(sets, drawn, strict=True):
                c, w = np.asarray(v.centers)[k], np.asarray(v.widths)[k]
                _panel(ax, c, w, x, style, legend)
            for edge in (lo, hi):  # the universe of discourse
                ax.axvline(edge, color="0.5", lw=0.8, ls=":")
            ax.set_xlabel(label)
            ax.set_ylim(0, 1.05)
            ax.grid(alpha=0.3)
        row[0].set_ylabel(f"{name} membership")
    axes[1, 2].axis("off")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def plot_memberships(learned: Config, reference: Config | None, path: str) -> str:
    """:func:`membership_figure` written as a PNG at ``path`` (atomically)."""
    return save_figure(membership_figure(learned, reference), path)
