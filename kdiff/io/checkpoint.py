"""Atomic checkpoints of pytrees as ``.npz`` files.

A checkpoint holds the flattened leaves of one pytree (``leaf_00000``,
``leaf_00001``, ... in ``jax.tree_util`` order) and one JSON entry,
``__kdiff_checkpoint__``, with the treedef string, each leaf's dtype and shape,
and the caller's metadata. Loading needs a pytree of the same structure
(``like_pytree``): the structure, every dtype and every shape are checked, so a
checkpoint of another run fails loudly instead of being silently reinterpreted.

PRNG key arrays (``jax.random.key``) are stored as their raw ``key_data`` plus the
implementation's name and come back as key arrays. Dtypes that numpy cannot
name (``bfloat16`` and the other ``ml_dtypes``) are stored as unsigned integers
of the same width and viewed back on load.

Writes are atomic: the file is written to a temporary file in the destination
directory, flushed and fsynced, then moved over ``path`` with ``os.replace``.
A reader therefore sees either the previous checkpoint or the new one, never a
half-written file, even if the writer crashes. A file that is not a readable
checkpoint (empty, truncated, garbage) is refused by name with a ValueError;
nothing is ever unpickled.
"""

from __future__ import annotations

import contextlib
import json
import os
import zipfile
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.io import provenance

FORMAT = "kdiff.io.checkpoint"
VERSION = 1
_META_KEY = "__kdiff_checkpoint__"


def _leaf_name(i: int) -> str:
    return f"leaf_{i:05d}"


def _is_key_dtype(dtype: Any) -> bool:
    return jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _encode_leaf(leaf: Any) -> tuple[np.ndarray, dict]:
    """Returns the array to store for ``leaf`` and its description."""
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and _is_key_dtype(dtype):
        data = np.asarray(jax.random.key_data(leaf))
        info = {"kind": "key", "impl": str(jax.random.key_impl(leaf))}
        return data, info | {"dtype": str(dtype), "shape": list(leaf.shape)}
    array = np.asarray(leaf)
    if array.dtype.kind in "OSUmM":  # objects, strings, dates: not numbers
        raise TypeError(
            f"cannot checkpoint a leaf of type {type(leaf).__name__} "
            f"(dtype {array.dtype}): leaves must be numeric arrays or numbers"
        )
    info = {"kind": "array", "dtype": str(array.dtype), "shape": list(array.shape)}
    if np.dtype(array.dtype.str) != array.dtype:
        # ml_dtypes (bfloat16, float8_*) are saved by numpy as opaque void bytes.
        array = array.view(f"u{array.dtype.itemsize}")
        info["stored_as"] = str(array.dtype)
    return array, info


def save(path: str | os.PathLike, pytree: Any, metadata: dict | None = None) -> None:
    """Writes ``pytree`` (and JSON-able ``metadata``) to ``path`` atomically.

    ``path`` is used as given (no ``.npz`` suffix is appended). Its directory
    must exist. Nothing is written if a leaf or the metadata cannot be encoded.

    Args:
        path: destination file.
        pytree: any pytree whose leaves are arrays, numbers or PRNG key arrays.
        metadata: a JSON-serialisable dict returned by :func:`load`.

    Raises:
        TypeError: a leaf is not an array or the metadata is not JSON-able.
    """
    path = os.fspath(path)
    leaves, treedef = jax.tree_util.tree_flatten(pytree)
    arrays, infos = {}, []
    for i, leaf in enumerate(leaves):
        arrays[_leaf_name(i)], info = _encode_leaf(leaf)
        infos.append(info)
    header = {
        "format": FORMAT,
        "version": VERSION,
        "treedef": str(treedef),
        "leaves": infos,
        "metadata": {} if metadata is None else dict(metadata),
    }
    arrays[_META_KEY] = np.array(json.dumps(header))  # raises before any write

    with provenance.atomic_path(path, suffix=".tmp") as tmp_path:
        with open(tmp_path, "wb") as f:
            np.savez(f, **arrays)


@contextlib.contextmanager
def _open(path: str):
    """``np.load(path)`` that refuses a file that is not a readable archive.

    numpy's own error for a non-archive mentions loading pickled data, which
    a checkpoint never needs (and which would run arbitrary code): the file is
    named and refused instead.
    """
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except IsADirectoryError:
        raise ValueError(f"{path} is a directory, not a kdiff checkpoint") from None
    if magic != b"PK\x03\x04":
        raise ValueError(
            f"{path} is not a kdiff checkpoint (not an .npz archive: empty, "
            "truncated or another format); delete it to start over"
        )
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise ValueError(
            f"{path} is a corrupt or truncated kdiff checkpoint "
            f"({type(error).__name__}); delete it to start over"
        ) from None
    try:
        yield data
    except (OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as error:
        raise ValueError(
            f"{path} is a corrupt or truncated kdiff checkpoint "
            f"({type(error).__name__}); delete it to start over"
        ) from None
    finally:
        data.close()


def _read_header(data: Any, path: str) -> dict:
    if _META_KEY not in data.files:
        raise ValueError(f"{path} is not a kdiff checkpoint (no {_META_KEY} entry)")
    try:
        header = json.loads(str(data[_META_KEY][()]))
    except (json.JSONDecodeError, ValueError) as error:
        raise ValueError(
            f"{path} is a corrupt kdiff checkpoint (unreadable header: "
            f"{type(error).__name__}); delete it to start over"
        ) from None
    if not isinstance(header, dict):
        raise ValueError(f"{path} is a corrupt kdiff checkpoint (header not a dict)")
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise ValueError(
            f"{path}: unsupported checkpoint format {header.get('format')!r} "
            f"version {header.get('version')!r} (expected {FORMAT!r} {VERSION})"
        )
    return header


def read_metadata(path: str | os.PathLike) -> dict:
    """Returns the metadata stored by :func:`save`, without loading leaves."""
    path = os.fspath(path)
    with _open(path) as data:
        return _read_header(data, path)["metadata"]


def _decode_leaf(stored: np.ndarray, info: dict, like: Any, name: str) -> Any:
    like_dtype = getattr(like, "dtype", None)
    if like_dtype is None:  # Python scalar
        like_dtype = np.asarray(like).dtype
    like_shape = tuple(np.shape(like))
    if str(like_dtype) != info["dtype"]:
        raise ValueError(
            f"leaf {name}: checkpoint has dtype {info['dtype']}, expected {like_dtype}"
        )
    if like_shape != tuple(info["shape"]):
        raise ValueError(
            f"leaf {name}: checkpoint has shape {tuple(info['shape'])}, expected "
            f"{like_shape}"
        )
    if info["kind"] == "key":
        return jax.random.wrap_key_data(jnp.asarray(stored), impl=info["impl"])
    if "stored_as" in info:
        stored = stored.view(jnp.dtype(info["dtype"]))
    if isinstance(like, np.ndarray | np.generic):
        return np.asarray(stored)
    if isinstance(like, bool | int | float | complex):
        return type(like)(stored.item())
    return jnp.asarray(stored)


def load(path: str | os.PathLike, like_pytree: Any) -> tuple[Any, dict]:
    """Restores a checkpoint into the structure of ``like_pytree``.

    Leaves come back as the type of the corresponding ``like_pytree`` leaf:
    numpy leaves as numpy arrays, Python numbers as Python numbers, everything
    else (``jax.Array``, ``jax.ShapeDtypeStruct``) as ``jax.Array``; key arrays
    as key arrays.

    Args:
        path: a file written by :func:`save`.
        like_pytree: a pytree with the saved structure, dtypes and shapes (its
            values are ignored).

    Returns:
        ``(pytree, metadata)``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the structure, a dtype or a shape differs from
            ``like_pytree``, or the file is not a kdiff checkpoint.
    """
    path = os.fspath(path)
    like_with_paths, treedef = jax.tree_util.tree_flatten_with_path(like_pytree)
    with _open(path) as data:
        header = _read_header(data, path)
        infos = header["leaves"]
        if len(infos) != len(like_with_paths) or header["treedef"] != str(treedef):
            raise ValueError(
                f"{path}: checkpoint structure differs from like_pytree.\n"
                f"  checkpoint ({len(infos)} leaves): {header['treedef']}\n"
                f"  expected ({len(like_with_paths)} leaves): {treedef}"
            )
        leaves = [
            _decode_leaf(
                data[_leaf_name(i)],
                info,
                like,
                jax.tree_util.keystr(key_path) or "<root>",
            )
            for i, (info, (key_path, like)) in enumerate(
                zip(infos, like_with_paths, strict=True)
            )
        ]
    return jax.tree_util.tree_unflatten(treedef, leaves), header["metadata"]
