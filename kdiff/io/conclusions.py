"""Conclusion files: the rule conclusions of both rule bases, in mm/s, as ``.npz``.

A file holds ``avoid`` (27, 2) and ``goal`` (9, 2) arrays (left and right
wheel speed of each rule, mm/s), at the top level or under a key prefix
(``FILE:KEY`` reads ``KEY/avoid`` and ``KEY/goal``), as
``results/table2_conclusions.npz`` and the trained files store them.
:func:`save_conclusions` writes one atomically, with more arrays (per-seed
conclusions, histories) and a JSON ``metadata`` entry beside them
(:func:`conclusion_metadata`), as ``python -m kdiff optimize --out`` does.
"""

from __future__ import annotations

import io
import json
import os

import numpy as np

from kdiff.io import provenance


def load_conclusions(spec: str):
    """``(avoid (27, 2), goal (9, 2))`` from ``FILE`` or ``FILE:KEY`` (docstring).

    Raises:
        ValueError: naming the file, key or shape.
    """
    path, key = spec, None
    if not os.path.isfile(path) and ":" in spec:
        path, key = spec.rsplit(":", 1)
    if not os.path.isfile(path):
        raise ValueError(f"no such file {path!r}")
    prefix = "" if key is None else key.rstrip("/") + "/"
    try:
        with np.load(path, allow_pickle=False) as data:
            found = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {path!r}: {e}") from None
    out = []
    for part, shape in (("avoid", (27, 2)), ("goal", (9, 2))):
        name = prefix + part
        if name not in found:
            raise ValueError(f"{path!r} has no array {name!r}")
        a = found[name]
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(
                f"{name!r} must be finite with shape {shape}, got shape {a.shape}"
            )
        out.append(a.astype(float))
    return tuple(out)


METADATA_KEY = "metadata"


def save_conclusions(
    path: str | os.PathLike,
    avoid,
    goal,
    *,
    arrays: dict | None = None,
    metadata: dict | None = None,
) -> None:
    """Write a conclusion file atomically (:func:`kdiff.io.provenance.atomic_path`).

    Args:
        path: the ``.npz`` file (used as given).
        avoid: (27, 2) conclusions of the avoidance rules, mm/s.
        goal: (9, 2) conclusions of the goal-seeking rules, mm/s.
        arrays: more arrays by name (e.g. ``seed1/avoid``, a history).
        metadata: JSON-able provenance, stored as the string array
            ``metadata`` (:func:`conclusion_metadata`); nothing is pickled.

    Raises:
        ValueError: a wrong shape or a non-finite conclusion (before writing).
    """
    out = {}
    for name, a, shape in (("avoid", avoid, (27, 2)), ("goal", goal, (9, 2))):
        a = np.asarray(a, float)
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(
                f"{name!r} must be finite with shape {shape}, got shape {a.shape}"
            )
        out[name] = a
    for name, a in (arrays or {}).items():
        if name in (*out, METADATA_KEY):
            raise ValueError(f"array name {name!r} is reserved")
        out[name] = np.asarray(a)
    if metadata is not None:
        out[METADATA_KEY] = np.array(json.dumps(metadata, allow_nan=False))
    buf = io.BytesIO()
    np.savez_compressed(buf, **out)
    provenance.write_bytes_atomic(os.fspath(path), buf.getvalue())


def conclusion_metadata(path: str | os.PathLike) -> dict:
    """The metadata :func:`save_conclusions` stored in ``path`` ({} if none)."""
    with np.load(os.fspath(path), allow_pickle=False) as data:
        if METADATA_KEY not in data.files:
            return {}
        return json.loads(str(data[METADATA_KEY]))
