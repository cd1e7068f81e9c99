"""Vectorised hyper-parameter sweeps, sharded across devices and hosts.

A sweep varies numeric fields of the simulation, named by a dotted path into a
:class:`SweepTarget` (the :class:`kdiff.config.Config`, the scenario and the
settings of the online rule and of the GA), crosses every point of its design
with a set of scenarios, and evaluates each (point, scenario) pair, one *row*,
with a jitted, vmapped rollout. The result is a tidy table: one row per pair,
with the swept values and every rollout metric, written as CSV with a JSON
provenance sidecar. ``python -m kdiff sweep CONFIG.toml --out DIR`` runs a
TOML specification (:func:`load_toml`, ``experiments/sweeps/example.toml``).

Numeric *data* leaves are traced: a chunk of rows is one call of
``vmap(row)``, so a batch of configurations is the base Config whose swept
leaves get a leading axis. *Static* fields (``sim.max_steps``,
``ga.population_size``...) are an outer Python loop, one compiled batch per
distinct value; non-numeric fields (``robot.integrator``, ``controller.gate``)
cannot be swept. The table is bitwise identical on 1, 2, 4... devices and
after a resume.

The package, one step of a sweep per module:

- :mod:`~kdiff.sweep.target`: what a row reads (:class:`SweepTarget`,
  :class:`OnlineSettings`, :class:`GASettings`);
- :mod:`~kdiff.sweep.paths`: dotted field paths (:func:`parse_path`,
  :func:`resolve`, :func:`set_field`), the order of assignment in a row and
  the derived-field hooks;
- :mod:`~kdiff.sweep.designs`: :class:`Axis` and the designs (:data:`DESIGNS`:
  grid, random, Latin hypercube);
- :mod:`~kdiff.sweep.spec` and :mod:`~kdiff.sweep.spec_checks`: the whole
  specification (:class:`SweepSpec`), validated before anything is traced;
- :mod:`~kdiff.sweep.toml`: TOML files (:func:`load_toml`);
- :mod:`~kdiff.sweep.evaluate`: the evaluation of one row (:func:`make_row_fn`);
- :mod:`~kdiff.sweep.devices`: the device mesh, sharding, several processes;
- :mod:`~kdiff.sweep.store`: finished chunks on disk (resume);
- :mod:`~kdiff.sweep.runner`: :func:`run_sweep` (plan, compile, execute) and
  its determinism;
- :mod:`~kdiff.sweep.tables`: the table, its CSV and provenance,
  :func:`aggregate`;
- :mod:`~kdiff.sweep.plots`: heatmaps and line plots of a table.
"""

from kdiff.sweep import plots  # noqa: F401 - kdiff.sweep.plots on import
from kdiff.sweep.checks import SweepError
from kdiff.sweep.designs import (
    DESIGNS,
    Axis,
    design,
    grid,
    latin_hypercube,
    random_design,
)
from kdiff.sweep.devices import (
    MESH_AXIS,
    check_coordinator,
    initialize_distributed,
    make_mesh,
    sharded_batch_fn,
)
from kdiff.sweep.evaluate import (
    EVALUATORS,
    METRIC_COLUMNS,
    make_row_fn,
    robot_steps_per_row,
    rollouts_in_flight,
)
from kdiff.sweep.paths import (
    DERIVED,
    MODES,
    FieldInfo,
    FieldPath,
    keep_avoid_universe,
    parse_path,
    resolve,
    set_field,
)
from kdiff.sweep.runner import (
    DEFAULT_ROLLOUTS_PER_DEVICE,
    TARGET_CHUNKS,
    SweepResult,
    run_sweep,
)
from kdiff.sweep.spec import SweepSpec
from kdiff.sweep.store import ChunkInfo, ChunkStore, check_out_dir
from kdiff.sweep.tables import (
    aggregate,
    csv_text,
    format_value,
    read_csv,
    write_outputs,
)
from kdiff.sweep.target import ROOTS, GASettings, OnlineSettings, SweepTarget
from kdiff.sweep.toml import load_toml, spec_from_toml

__all__ = [
    "Axis",
    "ChunkInfo",
    "ChunkStore",
    "DEFAULT_ROLLOUTS_PER_DEVICE",
    "DERIVED",
    "DESIGNS",
    "EVALUATORS",
    "FieldInfo",
    "FieldPath",
    "GASettings",
    "MESH_AXIS",
    "METRIC_COLUMNS",
    "MODES",
    "OnlineSettings",
    "ROOTS",
    "SweepError",
    "SweepResult",
    "SweepSpec",
    "SweepTarget",
    "TARGET_CHUNKS",
    "aggregate",
    "check_coordinator",
    "check_out_dir",
    "csv_text",
    "design",
    "format_value",
    "grid",
    "initialize_distributed",
    "keep_avoid_universe",
    "latin_hypercube",
    "load_toml",
    "make_mesh",
    "make_row_fn",
    "parse_path",
    "random_design",
    "read_csv",
    "resolve",
    "robot_steps_per_row",
    "rollouts_in_flight",
    "run_sweep",
    "set_field",
    "sharded_batch_fn",
    "spec_from_toml",
    "write_outputs",
]
