"""Conclusion files: the rule conclusions of both rule bases, in mm/s, as ``.npz``.

A file holds ``avoid`` (27, 2) and ``goal`` (9, 2) arrays (left and right
wheel speed of each rule, mm/s), at the top level or under a key prefix
(``FILE:KEY`` reads ``KEY/avoid`` and ``KEY/goal``), as
``results/table2_conclusions.npz`` and the trained files store them.
"""

from __future__ import annotations

import os

import numpy as np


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
