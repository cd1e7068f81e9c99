"""Finished rows on disk, so that an interrupted sweep resumes where it stopped.

With ``out_dir`` every chunk is written atomically to ``out_dir/chunks/`` as
soon as it is done; ``out_dir/manifest.json`` records the sweep's
fingerprint. A restarted sweep with the same specification skips the rows
already on disk and loses none, whatever device count the first run used.
"""

from __future__ import annotations

import io
import json
import os
from typing import NamedTuple

import numpy as np

from kdiff import provenance
from kdiff.sweep.checks import SweepError

MANIFEST_KIND = "kdiff.sweep"


class ChunkInfo(NamedTuple):
    """Passed to ``on_chunk`` after each chunk is stored."""

    index: int  # chunk number in this run, from 0
    num_chunks: int  # chunks this run computes
    rows: np.ndarray  # global row indices of the chunk
    rows_done: int  # rows finished in total (this run and earlier ones)
    rows_total: int
    seconds: float  # wall time of the chunk


class ChunkStore:
    """Finished rows of a sweep on disk: ``manifest.json`` + ``chunks/*.npz``."""

    def __init__(self, out_dir: str, fingerprint: str, num_rows: int, writer: bool):
        self.dir = os.path.join(out_dir, "chunks")
        self.manifest = os.path.join(out_dir, "manifest.json")
        self.fingerprint = fingerprint
        self.num_rows = num_rows
        self.writer = writer
        if writer:
            os.makedirs(out_dir, exist_ok=True)
        if os.path.exists(self.manifest):
            with open(self.manifest) as fh:
                meta = json.load(fh)
            if meta.get("kind") != MANIFEST_KIND or meta.get("fingerprint") != (
                fingerprint
            ):
                raise SweepError(
                    f"{out_dir} holds another sweep (fingerprint differs); delete "
                    f"it or choose another output directory"
                )
        elif writer:
            os.makedirs(self.dir, exist_ok=True)
            provenance.write_json_atomic(
                self.manifest,
                {"kind": MANIFEST_KIND, "fingerprint": fingerprint, "rows": num_rows},
            )

    def load(self) -> dict[str, np.ndarray] | None:
        """All stored rows as columns (with ``row``), or None if there are none."""
        if not os.path.isdir(self.dir):
            return None
        parts = []
        for name in sorted(os.listdir(self.dir)):
            if name.startswith("chunk-") and name.endswith(".npz"):
                with np.load(os.path.join(self.dir, name), allow_pickle=False) as f:
                    parts.append({k: f[k] for k in f.files})
        if not parts:
            return None
        keys = parts[0].keys()
        return {k: np.concatenate([p[k] for p in parts]) for k in keys}

    def write(self, rows: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        """Store one finished chunk atomically (a reader never sees half)."""
        if not self.writer:
            return
        buf = io.BytesIO()
        np.savez(buf, row=rows, **columns)
        name = f"chunk-{int(rows[0]):09d}-{len(rows):07d}.npz"
        provenance.write_bytes_atomic(os.path.join(self.dir, name), buf.getvalue())
