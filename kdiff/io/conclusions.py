"""Conclusion files: the rule conclusions of both rule bases, in mm/s, as ``.npz``.

A file holds ``avoid`` (27, 2) and ``goal`` (9, 2) arrays (left and right
wheel speed of each rule, mm/s), at the top level or under a key prefix
(``FILE:KEY`` reads ``KEY/avoid`` and ``KEY/goal``), as
``results/table2_conclusions.npz`` and the trained files store them.
:func:`save_conclusions` writes one atomically, with more arrays (per-seed
conclusions, histories) and a JSON ``metadata`` entry beside them
(:func:`conclusion_metadata`), as ``python -m kdiff optimize --out`` does.

:func:`load_conclusions` is the one loader of these files: an archive that
is not readable (empty, truncated, bit-flipped, a plain ``.npy``, pickled
objects) or an array that is not real floats of its shape, finite in
float32 (:func:`kdiff.validate.check_array`), is refused in one line
naming the file (:func:`read_arrays` reads any ``.npz`` so).
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import zipfile
import zlib

import numpy as np

from kdiff import validate
from kdiff.io import provenance

SHAPES = {"avoid": (27, 2), "goal": (9, 2)}  # the arrays of a conclusion file
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
# What reading a damaged archive raises (zipfile, zlib, numpy's header parser).
_CORRUPT = (
    OSError,
    EOFError,
    ValueError,
    KeyError,
    SyntaxError,
    OverflowError,
    MemoryError,
    RecursionError,
    NotImplementedError,
    zipfile.BadZipFile,
    zlib.error,
    struct.error,
)


MAX_MEMBER_BYTES = 2**30  # one array of a conclusion file: 1 GiB at most


def read_arrays(path: str) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` archive at ``path``, read whole and checked.

    Nothing is unpickled. A file that is not a readable archive of plain
    arrays (missing, a directory, empty, a plain ``.npy``, another format,
    truncated, bit-flipped, an object array, a header claiming more data
    than the archive holds) is refused with a ValueError of one line naming
    ``path`` and the fault; the caller checks dtypes and shapes
    (:func:`kdiff.validate.check_array`).
    """
    if not os.path.exists(path):
        raise ValueError(f"no such file {path!r}")
    if os.path.isdir(path):
        raise ValueError(f"{path!r} is a directory, not an .npz file")
    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
    except OSError as e:
        raise ValueError(f"cannot read {path!r}: {e.strerror or e}") from None
    if not magic:
        raise ValueError(f"{path!r} is empty, not an .npz file")
    if magic == _NPY_MAGIC:
        raise ValueError(
            f"{path!r} is a plain .npy array, not an .npz archive "
            "(save both arrays with np.savez(path, avoid=..., goal=...))"
        )
    if not magic.startswith(_ZIP_MAGIC):
        raise ValueError(f"{path!r} is not an .npz archive (no zip header)")
    try:
        return _read_zip(path)
    except _CORRUPT as e:
        first = str(e).splitlines()[0][:120] if str(e) else ""
        if "pickle" in first:
            raise ValueError(
                f"{path!r} holds object arrays (pickled data is never loaded)"
            ) from None
        detail = f"{type(e).__name__}: {first}" if first else type(e).__name__
        raise ValueError(
            f"{path!r} is a corrupt or truncated .npz file ({detail})"
        ) from None


def _read_zip(path: str) -> dict[str, np.ndarray]:
    """Each member read whole (so its CRC is checked), then parsed."""
    out = {}
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            name = info.filename.removesuffix(".npy")
            if info.file_size > MAX_MEMBER_BYTES:
                raise ValueError(f"{name!r} is larger than {MAX_MEMBER_BYTES} bytes")
            fh = io.BytesIO(archive.read(info))
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            if dtype.hasobject:
                raise ValueError("object arrays need pickle")
            if math.prod(shape) * dtype.itemsize > info.file_size:
                raise ValueError(f"{name!r} claims more data than the file holds")
            fh.seek(0)
            out[name] = np.lib.format.read_array(fh, allow_pickle=False)
    return out


def load_conclusions(spec: str):
    """``(avoid (27, 2), goal (9, 2))`` float64 arrays from ``FILE`` or
    ``FILE:KEY`` (module docstring).

    The one loader of conclusion files (``simulate``, ``optimize``, ``drive``
    and the experiments read through it): the archive is read by
    :func:`read_arrays`, each array checked by
    :func:`kdiff.validate.check_array` (real floats, the shape, finite in
    float32: 1e39 is refused, not run as inf).

    Raises:
        ValueError: one line naming the file and the key, shape, dtype or value.
    """
    path, key = spec, None
    if not os.path.isfile(path) and ":" in spec:
        path, key = spec.rsplit(":", 1)
    return conclusions_in(read_arrays(path), path, key)


def conclusions_in(arrays: dict, path: str, key: str | None = None):
    """``(avoid, goal)`` under ``key`` (None: top level) of the arrays
    :func:`read_arrays` read from ``path``, checked as :func:`load_conclusions`
    checks them (ValueError naming ``path`` and the array)."""
    prefix = "" if key is None else key.rstrip("/") + "/"
    out = []
    for part, shape in SHAPES.items():
        name = prefix + part
        if name not in arrays:
            raise ValueError(f"{path!r} has no array {name!r}")
        out.append(validate.check_array(f"{path!r}: {name!r}", arrays[name], shape))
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
        ValueError: a conclusion array :func:`kdiff.validate.check_array`
            refuses (before writing).
    """
    out = {}
    for (name, shape), a in zip(SHAPES.items(), (avoid, goal), strict=True):
        out[name] = validate.check_array(repr(name), a, shape)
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
    arrays = read_arrays(os.fspath(path))
    if METADATA_KEY not in arrays:
        return {}
    return json.loads(str(arrays[METADATA_KEY]))
