"""Writing results: provenance, atomic writes and CSV tables, in one module.

Everything kdiff and experiments/ write to disk goes through here (the CLI
only parses arguments):

- :func:`provenance` returns the record kept next to every number in results/:
  the git revision (and whether tracked files outside results/ had
  uncommitted changes), the jax/jaxlib/numpy/optax versions, the device JAX
  runs on, the host's CPU count, the command line and a UTC timestamp.
- :func:`atomic_path` is the one atomic-write primitive: a temporary file
  beside the destination, fsync, ``os.replace``, so a reader never sees half a
  file. :func:`write_bytes_atomic`, :func:`write_text_atomic`,
  :func:`write_json_atomic` and :func:`write_csv_atomic` are built on it.
- :func:`csv_cell` formats one table cell the way every results/ CSV does.
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile


def git_revision(cwd: str | None = None) -> dict:
    """``{"revision": sha or None, "dirty": bool or None}`` of the checkout.

    ``dirty``: tracked files outside ``results/`` differ from the revision.
    A run rewrites ``results/`` itself, so changes there do not count: they
    are the run's own outputs, not code the numbers might come from.
    """
    cwd = cwd or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def run(*args):
        return subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10
        )

    try:
        rev = run("rev-parse", "HEAD")
        if rev.returncode != 0:
            return {"revision": None, "dirty": None}
        status = run(
            "status",
            "--porcelain",
            "--untracked-files=no",
            "--",
            ".",
            ":(exclude)results",
        )
        return {"revision": rev.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None, "dirty": None}


def provenance(**extra) -> dict:
    """A JSON-ready provenance record; ``extra`` (config, seed, ...) is merged in."""
    import jax
    import jaxlib
    import numpy as np

    try:
        import optax

        optax_version = optax.__version__
    except ImportError:  # pragma: no cover - optax is a dependency
        optax_version = None
    devices = jax.devices()
    record = {
        "git": git_revision(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "optax": optax_version,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "device": str(devices[0].device_kind),
        "device_count": len(devices),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "x64": bool(jax.config.read("jax_enable_x64")),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        "argv": sys.argv,
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    record.update(extra)
    return record


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ""):
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    The one atomic-write primitive of kdiff: whatever the body writes to the
    yielded path (a figure, an archive, a CSV) becomes ``path`` by a rename,
    with the permissions of an ordinary file (0644), after an fsync; if the
    body raises, the temporary file is removed and ``path`` is untouched. A
    run killed mid-write therefore leaves the old file or none, never a
    truncated one. The temporary file is named after ``path`` and the
    writer's process id; one left by a writer that was killed (kill -9 gives no
    chance to clean up) is removed by the next write of ``path``
    (:func:`remove_stale_temporaries`).
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(
        dir=directory, prefix=_temporary_prefix(path), suffix=suffix
    )
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_directory(directory)


def _temporary_prefix(path: str, pid: int | None = None) -> str:
    pid = os.getpid() if pid is None else pid
    return f".tmp-{os.path.basename(path)}.{pid}."


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[str]:
    """Removes temporaries of ``path`` left by writers that no longer run.

    Returns the removed paths. A temporary of a live process (a concurrent
    writer) is left alone.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    head = f".tmp-{os.path.basename(path)}."
    try:
        names = os.listdir(directory)
    except OSError:
        return []
    removed = []
    for name in names:
        if not name.startswith(head):
            continue
        pid_text = name[len(head) :].split(".", 1)[0]
        if not pid_text.isdigit() or _process_alive(int(pid_text)):
            continue
        stale = os.path.join(directory, name)
        with contextlib.suppress(OSError):
            os.unlink(stale)
            removed.append(stale)
    return removed


def _fsync_directory(directory: str) -> None:
    # Makes the rename itself durable; not possible on every platform.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_bytes_atomic(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def write_text_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str, obj) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2, default=str) + "\n")


def csv_cell(value) -> str:
    """A table cell: '' for None, true/false, floats to 4 decimals, else str."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.4f}"
    return str(value)


def write_csv_atomic(path: str, header, rows) -> None:
    """Write a CSV (``header`` then ``rows``) atomically (see :func:`atomic_path`).

    Rows end in ``\\r\\n`` (the :mod:`csv` default), as in every results/ table.
    """
    with atomic_path(path, suffix=".csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(header)
            writer.writerows(rows)
