"""Execute the notebooks and store them with their outputs -> notebooks/*.ipynb

So that a reader on a code host sees the plots, every ``notebooks/*.ipynb`` is
kept with its outputs, written by this stage of ``make reproduce``: each runs
top to bottom with nbclient in a kernel whose interpreter is this process's
own (``sys.executable``, the project's virtualenv; the kernelspec lives in a
temporary directory, so no user-level ``python3`` spec is used), with
plots rendered inline as PNG. Outputs are kept compact: no timing metadata,
no widget state (the sliders of notebook 03 need a live kernel anyway), and
an image over :data:`MAX_IMAGE_BYTES` or a notebook over
:data:`MAX_NOTEBOOK_BYTES` is an error.

Full size writes the executed notebooks back in place. ``--quick`` runs them
at toy size (``KDIFF_QUICK=1``, as the tests do) and writes the executed
copies to ``OUT/notebooks/`` instead, leaving notebooks/ untouched.
Usage: ``python -m experiments.notebooks [--quick] [--out results]``.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
KERNEL_NAME = "kdiff-venv"
CELL_TIMEOUT_S = 900
MAX_NOTEBOOK_BYTES = 500_000
MAX_IMAGE_BYTES = 200_000  # one PNG/GIF/JPEG output, base64-decoded


def notebooks() -> list[pathlib.Path]:
    """Every ``notebooks/*.ipynb``, in name order."""
    return sorted(NOTEBOOK_DIR.glob("*.ipynb"))


def kernel_spec_manager(root: str, quick: bool, extra_env: dict | None = None):
    """A kernelspec under ``root`` running ``sys.executable``.

    Its environment has this checkout first on ``PYTHONPATH``,
    ``KDIFF_QUICK=1`` when ``quick`` and ``MPLBACKEND`` set to the inline
    backend, plus ``extra_env``.
    """
    from jupyter_client.kernelspec import KernelSpecManager

    spec_dir = pathlib.Path(root) / KERNEL_NAME
    spec_dir.mkdir(parents=True, exist_ok=True)
    # The notebooks run in notebooks/: put this checkout's kdiff first, not
    # whichever one the virtualenv has installed.
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    env = {
        "PYTHONPATH": path,
        "KDIFF_QUICK": "1" if quick else "0",
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
        **(extra_env or {}),
    }
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "kdiff venv",
        "language": "python",
        "env": env,
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    return KernelSpecManager(kernel_dirs=[str(root)], ensure_native_kernel=False)


def execute(nb, spec_manager, cwd: pathlib.Path, timeout_s: int = CELL_TIMEOUT_S):
    """Run ``nb`` (an nbformat notebook) in place in ``cwd``; returns it."""
    from jupyter_client.manager import KernelManager
    from nbclient import NotebookClient

    km = KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=spec_manager)
    client = NotebookClient(
        nb,
        km=km,
        kernel_name=KERNEL_NAME,
        timeout=timeout_s,
        record_timing=False,
        resources={"metadata": {"path": str(cwd)}},
    )
    # With a caller's kernel manager nbclient leaves the kernel running
    # unless asked: shut it down and close its client when the run ends.
    return client.execute(cleanup_kc=True)


def errors(nb) -> list[str]:
    """``"ename: evalue"`` of every error output of ``nb``."""
    return [
        f"{o.ename}: {o.evalue}"
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
        if o.output_type == "error"
    ]


IMAGE_TYPES = ("image/png", "image/gif", "image/jpeg")


def image_sizes(nb) -> list[tuple[str, int]]:
    """``("cell i", bytes)`` of every PNG, GIF or JPEG output of ``nb``."""
    import base64

    return [
        (f"cell {i}", len(base64.b64decode(o.data[kind])))
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code"
        for o in c.outputs
        for kind in IMAGE_TYPES
        if kind in o.get("data", {})
    ]


def run(path: pathlib.Path, dest: pathlib.Path, spec_manager) -> int:
    """Execute the notebook at ``path`` and write it to ``dest``; its size.

    Raises:
        RuntimeError: a cell raised, an image output is over
            :data:`MAX_IMAGE_BYTES` or the notebook over
            :data:`MAX_NOTEBOOK_BYTES`.
    """
    import nbformat

    from kdiff.io import provenance

    nb = execute(nbformat.read(path, as_version=4), spec_manager, path.parent)
    failed = errors(nb)
    if failed:
        raise RuntimeError(f"{path.name}: {failed[0]}")
    # Widget state (the sliders' models and their captured plots) is dropped:
    # it needs a live kernel, and storing it would double the figures.
    nb.metadata.pop("widgets", None)
    for name, image_bytes in image_sizes(nb):
        if image_bytes > MAX_IMAGE_BYTES:
            raise RuntimeError(
                f"{path.name} {name}: a {image_bytes}-byte image "
                f"(> {MAX_IMAGE_BYTES}); lower its figsize, dpi or frames"
            )
    text = nbformat.writes(nb) + "\n"
    size = len(text.encode())
    if size > MAX_NOTEBOOK_BYTES:
        raise RuntimeError(
            f"{path.name} is {size} bytes with its outputs (> {MAX_NOTEBOOK_BYTES});"
            " make its figures smaller"
        )
    provenance.write_text_atomic(str(dest), text)
    return size


def main(argv=None) -> int:
    from experiments import _common  # here: importing this module stays jax-free

    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="toy size, to OUT")
    args = parser.parse_args(argv)
    dest_dir = pathlib.Path(args.out) / "notebooks" if args.quick else NOTEBOOK_DIR
    dest_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as root:
        spec_manager = kernel_spec_manager(root, args.quick)
        for path in notebooks():
            t0 = time.perf_counter()
            size = run(path, dest_dir / path.name, spec_manager)
            print(
                f"[notebooks] {path.name}: {size / 1024:.0f} KiB in "
                f"{time.perf_counter() - t0:.1f} s -> {dest_dir / path.name}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    from experiments import _common

    _common.command_line(main, "notebooks")
