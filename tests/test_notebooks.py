"""Every notebook executes top to bottom at toy size and is stored clean.

Each ``notebooks/*.ipynb`` (a glob: notebooks added later are picked up) runs
with nbclient in a kernel whose interpreter is this test's own
(``sys.executable``, i.e. the project's virtualenv), with ``KDIFF_QUICK=1``
and ``MPLBACKEND=Agg`` set in the kernel's environment. The kernelspec is
written to a temporary directory, so neither a user-level nor a venv-level
``python3`` spec (whose ``argv`` may name another ``python``) is used.
"""

from __future__ import annotations

import json
import pathlib
import sys

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL_NAME = "kdiff-test-venv"
CELL_TIMEOUT_S = 300
QUICK_LINE = 'QUICK = os.environ.get("KDIFF_QUICK") == "1"'


@pytest.fixture(scope="module")
def kernel_spec_manager(tmp_path_factory) -> KernelSpecManager:
    """A kernelspec running ``sys.executable`` with the toy-size environment."""
    root = tmp_path_factory.mktemp("kernels")
    spec_dir = root / KERNEL_NAME
    spec_dir.mkdir()
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "kdiff test kernel",
        "language": "python",
        "env": {"KDIFF_QUICK": "1", "MPLBACKEND": "Agg"},
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    return KernelSpecManager(kernel_dirs=[str(root)], ensure_native_kernel=False)


def execute(nb, kernel_spec_manager, cwd: pathlib.Path):
    km = KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=kernel_spec_manager)
    client = NotebookClient(
        nb,
        km=km,
        kernel_name=KERNEL_NAME,
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(cwd)}},
    )
    return client.execute()


def code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def stream_text(cell) -> str:
    return "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")


def test_there_are_notebooks_to_test():
    assert NOTEBOOKS, f"no notebooks under {NOTEBOOK_DIR}"


def test_the_kernel_runs_this_interpreter_with_the_toy_size_flag(
    kernel_spec_manager, tmp_path
):
    nb = nbformat.v4.new_notebook(
        cells=[
            nbformat.v4.new_code_cell(
                "import os, sys\nprint(sys.executable)\n"
                "print(os.environ.get('KDIFF_QUICK'), os.environ.get('MPLBACKEND'))"
            )
        ]
    )
    out = stream_text(code_cells(execute(nb, kernel_spec_manager, tmp_path))[0])
    executable, flags = out.strip().splitlines()
    assert pathlib.Path(executable).resolve() == pathlib.Path(sys.executable).resolve()
    assert flags == "1 Agg"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(code_cells(nb)):
        assert cell.outputs == [], f"{path.name} code cell {i} has stored outputs"
        assert cell.execution_count is None, (
            f"{path.name} code cell {i} has execution_count {cell.execution_count}"
        )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_reads_the_quick_flag_in_its_first_code_cell(path):
    cells = code_cells(nbformat.read(path, as_version=4))
    assert cells, f"{path.name} has no code cells"
    assert QUICK_LINE in cells[0].source, f"{path.name}: first code cell lacks QUICK"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes_top_to_bottom_at_toy_size(path, kernel_spec_manager):
    nb = nbformat.read(path, as_version=4)
    executed = execute(nb, kernel_spec_manager, path.parent)
    errors = [
        o for c in code_cells(executed) for o in c.outputs if o.output_type == "error"
    ]
    assert not errors, f"{path.name}: {errors[0].ename}: {errors[0].evalue}"
