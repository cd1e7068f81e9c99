"""Pieces more than one experiment uses; no experiment imports another.

- :func:`rollout_batch`: the unoptimised rollouts of a stacked batch of
  scenarios with their speed smoothness (Table 1 and the figures);
- :func:`lower_bound_mm`: the geometric lower bound of one paper scenario
  (one 50 mm square obstacle), via
  :func:`kdiff.analysis.lower_bound.lower_bound_to_goal`;
- :data:`SAME_MM`: how close two distances must be to count as unchanged;
- :func:`display_path`: a path as the Markdown shows it (repository-relative);
- :func:`command_line`: every experiment's ``python -m experiments.<name>``
  entry point, with the parser :class:`kdiff.cli.args.OneLineParser`: a bad
  argument or a value its checks refuse is one line on stderr and exit
  status 2, never a traceback; :func:`at_least`, :func:`int_list`,
  :func:`table2_rows`, :func:`preset_list` and :func:`prepare_out` are those
  checks.
"""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

import kdiff
from kdiff import paper, validate
from kdiff.analysis import lower_bound as shortest_path
from kdiff.analysis import smoothness
from kdiff.cli.args import OneLineParser, UsageError, one_line
from kdiff.world.scenario import DEFAULT_SIDE_MM

# Distances closer than this (mm) count as "unchanged" in the summaries.
SAME_MM = 0.01
# Below this batch the batch-minor kernel's longer compile (with per-step
# rows, 1200 steps: 29 s against 10 s for the paper preset, 52 s against 10 s
# for khepera, on a loaded machine) outweighs its faster steps, so a one-shot
# small batch (Table 1's rows, the figures) runs the vmapped reference; both
# agree to float rounding (tests/sim/test_batched.py).
FAST_MIN_BATCH = 256
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def rollout_batch(cfg, scenarios):
    """Rollouts of a stacked batch of scenarios under one config, on the host.

    The rollouts run through :func:`kdiff.sim.rollout_batch` (on the
    reference below :data:`FAST_MIN_BATCH` scenarios).

    Returns:
        ``(trajectory, metrics, smoothness, switches)`` with a leading batch
        axis: :func:`kdiff.rollout`'s outputs,
        :func:`kdiff.analysis.smoothness.speed_smoothness` and
        :func:`kdiff.analysis.smoothness.controller_switches` of each run.
    """

    small = scenarios.start.shape[0] < FAST_MIN_BATCH
    trajectory, metrics = kdiff.sim.rollout_batch(
        cfg, scenarios, fast=False if small else None
    )
    return jax.device_get((trajectory, metrics) + _smoothness(trajectory, cfg))


@jax.jit
def _smoothness(trajectory, cfg):
    def one(traj):
        smooth = smoothness.speed_smoothness(traj, cfg.robot.dt_s)
        return smooth, smoothness.controller_switches(traj)

    return jax.vmap(one)(trajectory)


def lower_bound_mm(start, target, obstacle, radius_mm, tolerance_mm) -> float:
    """Shortest collision-free path from ``start`` to within the goal tolerance.

    One :data:`kdiff.world.scenario.DEFAULT_SIDE_MM` square centred at ``obstacle``
    (mm), for a body of ``radius_mm`` (0: a point robot).
    """
    return shortest_path.lower_bound_to_goal(
        start,
        target,
        np.array([obstacle], float),
        np.array([DEFAULT_SIDE_MM]),
        radius_mm,
        tolerance_mm,
    )


def display_path(path: str) -> str:
    """``path`` relative to the repository when inside it, else as given."""
    full = os.path.abspath(path)
    return os.path.relpath(full, REPO) if full.startswith(REPO + os.sep) else path


# The parser every experiment builds (its errors are UsageErrors, one line).
ArgumentParser = OneLineParser


def at_least(args, low: int, *names: str) -> None:
    """:class:`UsageError` naming the option (``--max-steps``) and its value
    unless each of ``args``' options ``names`` (attribute names) is an int
    >= ``low``."""
    for name in names:
        try:
            validate.integer("--" + name.replace("_", "-"), getattr(args, name), low)
        except ValueError as e:
            raise UsageError(str(e)) from None


def int_list(option: str, text: str, low: int = 1) -> list[int]:
    """``"1,8,64"`` as ints >= ``low``, else :class:`UsageError` naming
    ``option``."""
    values = []
    for part in text.split(","):
        try:
            values.append(int(part))
        except ValueError:
            raise UsageError(
                f"{option}: {part!r} is not an integer (in {text!r})"
            ) from None
        if values[-1] < low:
            raise UsageError(f"{option}: {values[-1]} must be >= {low} (in {text!r})")
    return values


def provenance_line(prov: dict, seed: int) -> str:
    """A report's closing line: the git revision, jax, the backend, the seed."""
    git = prov["git"]
    return (
        f"Provenance: git {git['revision']} (dirty={git['dirty']}), "
        f"jax {prov['jax']}, {prov['backend']}, seed {seed}."
    )


def table2_rows(option: str, text: str) -> list[paper.Table2Row]:
    """``"5,1"`` as rows of the paper's Table 2 (:func:`kdiff.paper.table2`,
    numbered from 1), else :class:`UsageError` naming ``option``."""
    rows_of = {r.row: r for r in paper.table2()}
    rows = int_list(option, text)
    if set(rows) - set(rows_of):
        raise UsageError(
            f"{option}: Table 2 has rows {min(rows_of)}-{max(rows_of)}, got {text!r}"
        )
    return [rows_of[r] for r in rows]


def preset_list(option: str, text: str) -> list[str]:
    """``"paper,khepera"`` as a list of preset names (:data:`kdiff.config.PRESETS`),
    else :class:`UsageError` naming ``option`` and the value."""
    names = [part.strip() for part in text.split(",")]
    unknown = [n for n in names if n not in kdiff.config.PRESETS]
    if unknown:
        raise UsageError(
            f"{option}: {unknown[0]!r} is not a preset, expected some of "
            f"{kdiff.config.PRESETS} (in {text!r})"
        )
    return names


def prepare_out(path: str) -> None:
    """Create the output folder ``--out``, or :class:`UsageError` naming it."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {path!r}: {e.strerror or e}") from None


def command_line(main, name: str) -> None:
    """Run ``main(sys.argv[1:])`` as ``python -m experiments.<name>`` does.

    An input error -- an option the parser refuses, or a value the script's
    own checks refuse (:func:`at_least`, :func:`int_list`,
    :func:`prepare_out`, each a :class:`UsageError` naming the option and
    value, raised while the run is set up) -- prints ``experiments.<name>:
    error: <one line>`` on stderr and exits with status 2, with no
    traceback. Any other exception is a bug and keeps its traceback (exit 1).
    An int returned by ``main`` is the exit status; anything else (the
    result a caller in Python gets) exits 0.
    """
    try:
        status = main(sys.argv[1:])
    except UsageError as e:
        print(f"experiments.{name}: error: {one_line(str(e))}", file=sys.stderr)
        raise SystemExit(2) from None
    raise SystemExit(status if isinstance(status, int) else 0)
