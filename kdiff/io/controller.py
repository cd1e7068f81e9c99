"""Controller files: a whole fuzzy controller, memberships and conclusions, as ``.npz``.

One file holds both rule bases of section 4.1 (any number of Gaussian sets
per input, :mod:`kdiff.model.partitions`), in physical units:

- ``format`` = :data:`FORMAT`, ``version`` = :data:`VERSION`;
- ``avoid/centers_mm``, ``avoid/widths_mm`` (3, n): the sets of
  ``(d_g, d_a, d_d)``; ``avoid/conclusions_mm_s`` (n**3, 2): ``(vL, vR)``;
- ``goal/heading_centers_rad``, ``goal/heading_widths_rad`` (n,),
  ``goal/distance_centers_mm``, ``goal/distance_widths_mm`` (n,);
  ``goal/conclusions_mm_s`` (n**2, 2);
- optionally ``metadata``, a JSON string (provenance), nothing pickled.

Keys may sit under a prefix (``FILE:KEY`` reads ``KEY/format``...).
:func:`read_controller` also accepts the older conclusions-only files of
:mod:`kdiff.io.conclusions` (it delegates to their loader): they carry no
memberships, so :func:`load_controller` keeps the configuration's own.
:func:`save_controller` writes atomically, after the checks the loader
makes (finite, widths > 0, shapes consistent), so what is saved loads.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from kdiff.config import Config, check
from kdiff.io import conclusions as conclusion_files
from kdiff.io import provenance
from kdiff.model import fuzzy
from kdiff.model.controllers import ControllerParams

FORMAT = "kdiff-controller"
VERSION = 1
METADATA_KEY = "metadata"


class ControllerFile(NamedTuple):
    """What a controller file holds (float64 NumPy arrays).

    Attributes:
        avoid_conclusions: (n**3, 2) mm/s.
        goal_conclusions: (n**2, 2) mm/s.
        avoid_sets: ``(centers, widths)`` (3, n) mm, or None (an old
            conclusions-only file).
        goal_sets: ``(centers, widths)`` (2, n), rows (heading rad,
            distance mm), or None.
        metadata: the stored JSON ({} if none).
    """

    avoid_conclusions: np.ndarray
    goal_conclusions: np.ndarray
    avoid_sets: tuple[np.ndarray, np.ndarray] | None
    goal_sets: tuple[np.ndarray, np.ndarray] | None
    metadata: dict


def _arrays(controller: ControllerParams) -> dict[str, np.ndarray]:
    a, g = controller.avoid, controller.goal
    gc, gw = np.asarray(g.centers, float), np.asarray(g.widths, float)
    return {
        "avoid/centers_mm": np.asarray(a.centers, float),
        "avoid/widths_mm": np.asarray(a.widths, float),
        "avoid/conclusions_mm_s": np.asarray(a.conclusions, float),
        "goal/heading_centers_rad": gc[0],
        "goal/heading_widths_rad": gw[0],
        "goal/distance_centers_mm": gc[1],
        "goal/distance_widths_mm": gw[1],
        "goal/conclusions_mm_s": np.asarray(g.conclusions, float),
    }


def _check(name: str, centers, widths, conclusions, n_inputs: int) -> None:
    """ValueError naming the rule base unless its arrays form one."""
    if centers.shape != widths.shape or centers.shape[:1] != (n_inputs,):
        raise ValueError(
            f"{name}: centers and widths must have shape ({n_inputs}, n_sets), "
            f"got {centers.shape} and {widths.shape}"
        )
    try:
        fuzzy.check_params(fuzzy.FuzzyParams(centers, widths, conclusions), name)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None


def save_controller(
    path: str | os.PathLike,
    controller: ControllerParams | Config,
    *,
    metadata: dict | None = None,
) -> None:
    """Write ``controller`` (or a config's) atomically as a controller file.

    Raises:
        ValueError: a rule base that is not one (before writing).
    """
    if isinstance(controller, Config):
        controller = controller.controller
    out = _arrays(controller)
    for name, n_inputs in (("avoid", 3), ("goal", 2)):
        rb = getattr(controller, name)
        _check(name, *(np.asarray(v, float) for v in dataclasses.astuple(rb)), n_inputs)
    out["format"] = np.array(FORMAT)
    out["version"] = np.array(VERSION)
    if metadata is not None:
        out[METADATA_KEY] = np.array(json.dumps(metadata, allow_nan=False))
    buf = io.BytesIO()
    np.savez_compressed(buf, **out)
    provenance.write_bytes_atomic(os.fspath(path), buf.getvalue())


def _split(spec: str) -> tuple[str, str]:
    path, key = spec, None
    if not os.path.isfile(path) and ":" in spec:
        path, key = spec.rsplit(":", 1)
    if not os.path.isfile(path):
        raise ValueError(f"no such file {path!r}")
    return path, "" if key is None else key.rstrip("/") + "/"


def read_controller(spec: str) -> ControllerFile:
    """The controller in ``FILE`` or ``FILE:KEY`` (a controller file, or an
    older conclusions-only file: then the sets are None).

    Raises:
        ValueError: naming the file, key, version or shape.
    """
    path, prefix = _split(spec)
    try:
        with np.load(path, allow_pickle=False) as data:
            found = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {path!r}: {e}") from None
    if prefix + "format" not in found:
        avoid, goal = conclusion_files.load_conclusions(spec)
        return ControllerFile(avoid, goal, None, None, {})
    if str(found[prefix + "format"]) != FORMAT:
        raise ValueError(
            f"{path!r}: format {found[prefix + 'format']!r} is not {FORMAT!r}"
        )
    version = int(found.get(prefix + "version", -1))
    if version != VERSION:
        raise ValueError(
            f"{path!r}: controller file version {version}, expected {VERSION}"
        )

    def get(name):
        if prefix + name not in found:
            raise ValueError(f"{path!r} has no array {prefix + name!r}")
        return np.asarray(found[prefix + name], float)

    avoid = (get("avoid/centers_mm"), get("avoid/widths_mm"))
    goal = (
        np.stack([get("goal/heading_centers_rad"), get("goal/distance_centers_mm")]),
        np.stack([get("goal/heading_widths_rad"), get("goal/distance_widths_mm")]),
    )
    avoid_c, goal_c = get("avoid/conclusions_mm_s"), get("goal/conclusions_mm_s")
    _check(f"{path!r} avoid", *avoid, avoid_c, 3)
    _check(f"{path!r} goal", *goal, goal_c, 2)
    meta = found.get(prefix + METADATA_KEY)
    metadata = {} if meta is None else json.loads(str(meta))
    return ControllerFile(avoid_c, goal_c, avoid, goal, metadata)


def load_controller(spec: str, config: Config) -> Config:
    """``config`` with the controller of ``spec`` (its gate and options kept).

    A controller file replaces both rule bases whole (its partition may be
    finer than the config's); a conclusions-only file replaces the
    conclusions and keeps ``config``'s memberships. Raises ValueError as
    :func:`read_controller`, or where the result fails
    :func:`kdiff.config.check`.
    """
    f = read_controller(spec)
    dtype = np.asarray(config.controller.avoid.conclusions).dtype
    ctrl = config.controller
    parts = {}
    for name, sets, table in (
        ("avoid", f.avoid_sets, f.avoid_conclusions),
        ("goal", f.goal_sets, f.goal_conclusions),
    ):
        own = getattr(ctrl, name)
        if sets is None:
            sets = (own.centers, own.widths)
        parts[name] = fuzzy.FuzzyParams(
            *(jnp.asarray(np.asarray(v, dtype)) for v in (*sets, table))
        )
    cfg = dataclasses.replace(config, controller=dataclasses.replace(ctrl, **parts))
    check(cfg)
    return cfg
