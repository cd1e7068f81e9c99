"""Finished rows on disk, so that an interrupted sweep resumes where it stopped.

With ``out_dir`` every chunk is written atomically to
``out_dir/chunks/chunk-FIRSTROW-ROWS.npz`` as soon as it is done, and
``out_dir/manifest.json`` records the sweep's fingerprint
(:meth:`kdiff.sweep.spec.SweepSpec.fingerprint`). A restarted sweep with the
same specification skips the rows already on disk and loses none, whatever
device count the first run used.

Nothing on disk is trusted blindly:

- every chunk carries the fingerprint of its sweep too, so a directory that
  lost its manifest never lends its rows to another configuration;
- a manifest that is not JSON, or a chunk that is truncated or not an
  ``.npz`` of this layout, is refused by name with one line (chunks are read
  with ``allow_pickle=False``; nothing is ever unpickled);
- the process that writes holds an exclusive lock on ``out_dir/sweep.lock``
  (``fcntl.flock``, released by the kernel when the process ends, even by
  ``kill -9``), so a second sweep into the same directory is refused at once
  instead of computing every row again.

One line per chunk is logged (``on_chunk`` receives a :class:`ChunkInfo`);
with the same chunk size (the default depends on the sweep alone) a resumed
table is bitwise that of an uninterrupted run.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from typing import NamedTuple

import numpy as np

from kdiff.io import provenance
from kdiff.sweep.checks import SweepError

MANIFEST_KIND = "kdiff.sweep"
LOCK_NAME = "sweep.lock"
_FINGERPRINT = "fingerprint"  # the chunks' own record of their sweep


class ChunkInfo(NamedTuple):
    """Passed to ``on_chunk`` after each chunk is stored."""

    index: int  # chunk number in this run, from 0
    num_chunks: int  # chunks this run computes
    rows: np.ndarray  # global row indices of the chunk
    rows_done: int  # rows finished in total (this run and earlier ones)
    rows_total: int
    seconds: float  # wall time of the chunk


def check_out_dir(out_dir: str) -> None:
    """Raise SweepError unless ``out_dir`` is a directory or could be made one.

    Walks up to the first path that exists: it must be a directory that we
    may write into. Cheap; the CLI calls it before doing anything else.
    """
    path = os.path.abspath(out_dir)
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise SweepError(f"{out_dir!r} exists and is not a directory")
        return
    parent = os.path.dirname(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise SweepError(f"{out_dir!r} is below {parent!r}, which is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise SweepError(f"{out_dir!r}: cannot create it, {parent!r} is not writable")


def _make_dirs(path: str) -> None:
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise SweepError(f"{path!r}: cannot create it ({e.strerror})") from None


def _lock(out_dir: str) -> int:
    """An exclusive lock on ``out_dir/sweep.lock``; returns its descriptor."""
    import fcntl

    path = os.path.join(out_dir, LOCK_NAME)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise SweepError(
            f"{path!r}: cannot create the lock file ({e.strerror})"
        ) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise SweepError(
            f"{out_dir} is in use by another running sweep (process {holder} "
            f"holds {path}); wait for it to finish or choose another output "
            f"directory"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _read_manifest(path: str) -> dict:
    try:
        with open(path, "rb") as fh:
            meta = json.loads(fh.read().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        meta = None
    except OSError as e:
        raise SweepError(f"{path}: cannot read the manifest ({e.strerror})") from None
    if not isinstance(meta, dict):
        raise SweepError(
            f"{path} is corrupt (not a sweep manifest); delete the output "
            f"directory or choose another one"
        )
    return meta


class ChunkStore:
    """Finished rows of a sweep on disk: ``manifest.json`` + ``chunks/*.npz``.

    The writer (process 0) holds the directory's lock from construction to
    :meth:`close`; use the store as a context manager.
    """

    def __init__(self, out_dir: str, fingerprint: str, num_rows: int, writer: bool):
        self.out_dir = out_dir
        self.dir = os.path.join(out_dir, "chunks")
        self.manifest = os.path.join(out_dir, "manifest.json")
        self.fingerprint = fingerprint
        self.num_rows = num_rows
        self.writer = writer
        self._lock_fd = None
        if writer:
            _make_dirs(out_dir)
            self._lock_fd = _lock(out_dir)
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        """Check the manifest and every chunk; then claim the directory."""
        has_manifest = os.path.exists(self.manifest)
        if has_manifest:
            meta = _read_manifest(self.manifest)
            if meta.get("kind") != MANIFEST_KIND or meta.get("fingerprint") != (
                self.fingerprint
            ):
                raise SweepError(
                    f"{self.out_dir} holds another sweep (fingerprint differs); "
                    f"delete it or choose another output directory"
                )
        # Before a manifest is written: chunks left without one must be ours.
        self._stored = self._load_chunks()
        if self.writer:
            _make_dirs(self.dir)
        if not has_manifest and self.writer:
            meta = {"kind": MANIFEST_KIND, "fingerprint": self.fingerprint}
            self._write(
                self.manifest,
                (json.dumps(meta | {"rows": self.num_rows}, indent=2) + "\n").encode(),
            )

    def close(self) -> None:
        """Release the directory's lock (the lock file itself stays)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None

    def __enter__(self) -> ChunkStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read_chunk(self, path: str) -> dict[str, np.ndarray]:
        """One chunk's columns, checked against this sweep."""
        try:
            with np.load(path, allow_pickle=False) as f:
                cols = {k: f[k] for k in f.files}
        except (OSError, EOFError, ValueError, zipfile.BadZipFile, KeyError):
            cols = None  # numpy's own messages may suggest unpickling: not ours
        if cols is not None and _FINGERPRINT in cols:
            if str(cols.pop(_FINGERPRINT)) != self.fingerprint:
                raise SweepError(
                    f"{path} belongs to another sweep (its fingerprint differs); "
                    f"delete {self.out_dir} or choose another output directory"
                )
        elif cols is not None:
            raise SweepError(
                f"{path} carries no sweep fingerprint (written by an older kdiff?); "
                f"delete {self.out_dir} or choose another output directory"
            )
        rows = None if cols is None else cols.get("row")
        if (
            rows is None
            or rows.ndim != 1
            or not np.issubdtype(rows.dtype, np.integer)
            or np.any((rows < 0) | (rows >= self.num_rows))
            or any(np.shape(c)[:1] != rows.shape for c in cols.values())
        ):
            raise SweepError(
                f"{path} is not a readable chunk of this sweep (truncated or "
                f"corrupt); delete it and its rows are computed again"
            )
        return cols

    def load(self) -> dict[str, np.ndarray] | None:
        """All stored rows as columns (with ``row``), or None if there are none.

        The chunks on disk when the store was opened (all checked then).
        """
        return self._stored

    def _load_chunks(self) -> dict[str, np.ndarray] | None:
        if not os.path.isdir(self.dir):
            return None
        parts = []
        for name in sorted(os.listdir(self.dir)):
            if name.startswith("chunk-") and name.endswith(".npz"):
                path = os.path.join(self.dir, name)
                parts.append((path, self._read_chunk(path)))
        if not parts:
            return None
        keys = set(parts[0][1])
        for path, cols in parts:
            if set(cols) != keys:
                raise SweepError(
                    f"{path} has other columns than {parts[0][0]}: not a chunk of "
                    f"this sweep; delete it and its rows are computed again"
                )
        return {k: np.concatenate([c[k] for _, c in parts]) for k in parts[0][1]}

    def _write(self, path: str, data: bytes) -> None:
        try:
            provenance.write_bytes_atomic(path, data)
        except OSError as e:
            raise SweepError(f"{path}: cannot write it ({e.strerror})") from None

    def write(self, rows: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        """Store one finished chunk atomically (a reader never sees half)."""
        if not self.writer:
            return
        buf = io.BytesIO()
        fingerprint = np.array(self.fingerprint)
        np.savez(buf, row=rows, **columns, **{_FINGERPRINT: fingerprint})
        name = f"chunk-{int(rows[0]):09d}-{len(rows):07d}.npz"
        self._write(os.path.join(self.dir, name), buf.getvalue())
