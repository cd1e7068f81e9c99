"""Files, one owner per format: provenance, atomic writes, checkpoints, conclusions,
trajectories.

:mod:`~kdiff.io.provenance` (git revision, versions, device; atomic writes
and CSV), :mod:`~kdiff.io.checkpoint` (an optimiser run's resumable state),
:mod:`~kdiff.io.conclusions` (rule-conclusion ``.npz`` files),
:mod:`~kdiff.io.controller` (whole controllers: memberships and conclusions) and
:mod:`~kdiff.io.trajectory_csv` (the trajectory CSV of ``simulate`` and
``drive``).
"""

from kdiff.io.checkpoint import FORMAT, VERSION, load, read_metadata, save
from kdiff.io.conclusions import (
    conclusion_metadata,
    conclusions_in,
    load_conclusions,
    read_arrays,
    save_conclusions,
)
from kdiff.io.controller import (
    ControllerFile,
    load_controller,
    read_controller,
    save_controller,
)
from kdiff.io.provenance import (
    atomic_path,
    csv_cell,
    git_revision,
    remove_stale_temporaries,
    write_bytes_atomic,
    write_csv_atomic,
    write_json_atomic,
    write_text_atomic,
)
from kdiff.io.trajectory_csv import (
    CSV_COLUMNS,
    read_trajectory_csv,
    trajectory_csv_rows,
    trajectory_rows,
    write_trajectory_csv,
)

__all__ = [
    "CSV_COLUMNS",
    "ControllerFile",
    "FORMAT",
    "VERSION",
    "atomic_path",
    "conclusion_metadata",
    "conclusions_in",
    "csv_cell",
    "git_revision",
    "load",
    "load_conclusions",
    "load_controller",
    "read_arrays",
    "read_controller",
    "read_metadata",
    "read_trajectory_csv",
    "remove_stale_temporaries",
    "save_conclusions",
    "save_controller",
    "save",
    "trajectory_csv_rows",
    "trajectory_rows",
    "write_bytes_atomic",
    "write_csv_atomic",
    "write_json_atomic",
    "write_text_atomic",
    "write_trajectory_csv",
]
