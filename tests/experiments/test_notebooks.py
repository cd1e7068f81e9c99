"""Every notebook executes top to bottom at toy size and is stored compact.

The notebooks are stored with their outputs (written by the ``notebooks``
stage of ``make reproduce``, :mod:`experiments.notebooks`); here each runs
through that same stage code at toy size (``KDIFF_QUICK=1``) in a kernel
running this test's own interpreter, and the stored copy is checked to be
valid, error-free and small. The glob picks up notebooks added later.

Every kernel started here is shut down and its client's channels closed when
its notebook is done (:func:`_shut_down_kernels`): given a kernel manager,
nbclient otherwise leaves both running until the test process exits.
"""

from __future__ import annotations

import contextlib
import pathlib
import sys

import nbclient
import nbformat
import pytest

from experiments import notebooks as stage

NOTEBOOKS = stage.notebooks()
QUICK_LINE = 'QUICK = os.environ.get("KDIFF_QUICK") == "1"'


@pytest.fixture(scope="module", autouse=True)
def _shut_down_kernels():
    """``NotebookClient.execute`` with ``cleanup_kc=True``, as if it owned the km."""
    execute = nbclient.NotebookClient.execute

    def execute_and_clean_up(self, **kwargs):
        kwargs.setdefault("cleanup_kc", True)
        return execute(self, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(nbclient.NotebookClient, "execute", execute_and_clean_up)
        yield


@pytest.fixture(scope="module")
def spec_manager(tmp_path_factory):
    return stage.kernel_spec_manager(tmp_path_factory.mktemp("kernels"), quick=True)


def kernel_children() -> list[int]:
    """Pids of this process's children running ``ipykernel_launcher`` (Linux)."""
    pids = []
    for children in pathlib.Path("/proc/self/task").glob("*/children"):
        for pid in children.read_text().split():
            with contextlib.suppress(OSError):
                cmd = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes()
                if b"ipykernel_launcher" in cmd:
                    pids.append(int(pid))
    return pids


def code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def test_there_are_notebooks_to_test():
    assert NOTEBOOKS, f"no notebooks under {stage.NOTEBOOK_DIR}"


def test_the_kernel_runs_this_interpreter_with_the_toy_size_flag(
    spec_manager, tmp_path
):
    nb = nbformat.v4.new_notebook(
        cells=[
            nbformat.v4.new_code_cell(
                "import os, sys\nprint(sys.executable)\n"
                "print(os.environ['KDIFF_QUICK'])"
            )
        ]
    )
    cell = code_cells(stage.execute(nb, spec_manager, tmp_path))[0]
    out = "".join(o.get("text", "") for o in cell.outputs)
    executable, flag = out.strip().splitlines()
    assert pathlib.Path(executable).resolve() == pathlib.Path(sys.executable).resolve()
    assert flag == "1"
    if pathlib.Path("/proc/self/task").is_dir():
        assert kernel_children() == [], "a kernel outlived its notebook"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_stored_notebook_is_valid_error_free_and_compact(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert path.stat().st_size < stage.MAX_NOTEBOOK_BYTES
    assert stage.errors(nb) == [], f"{path.name} is stored with an error output"
    assert all(n <= stage.MAX_IMAGE_BYTES for _, n in stage.image_sizes(nb))
    assert "widgets" not in nb.metadata


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_reads_the_quick_flag_in_its_first_code_cell(path):
    cells = code_cells(nbformat.read(path, as_version=4))
    assert cells, f"{path.name} has no code cells"
    assert QUICK_LINE in cells[0].source, f"{path.name}: first code cell lacks QUICK"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
@pytest.mark.slow
def test_notebook_executes_top_to_bottom_at_toy_size(path, spec_manager, tmp_path):
    # stage.run raises on an error output or an oversized notebook or image.
    size = stage.run(path, tmp_path / path.name, spec_manager)
    executed = nbformat.read(tmp_path / path.name, as_version=4)
    assert size == (tmp_path / path.name).stat().st_size
    assert any(c.outputs for c in code_cells(executed))
