"""Vectorised hyper-parameter sweeps, sharded across devices and hosts.

A sweep varies numeric fields of the simulation, named by a dotted path into a
:class:`SweepTarget` (the :class:`kdiff.config.Config`, the scenario and the
settings of the online rule and of the GA), crosses every point of its design
with a set of scenarios, and evaluates each (point, scenario) pair, one *row*,
with a jitted, vmapped rollout. The result is a tidy table: one row per pair,
with the swept values and every rollout metric, written as CSV with a JSON
provenance sidecar. ``python -m kdiff sweep CONFIG.toml --out DIR`` runs a
TOML specification (:func:`load_toml`, ``experiments/sweeps/example.toml``).

The package, one step of a sweep per module:

- :mod:`~kdiff.sweep.target`: what a row reads (:class:`SweepTarget`,
  :class:`OnlineSettings`, :class:`GASettings`);
- :mod:`~kdiff.sweep.paths`: dotted field paths (:func:`parse_path`,
  :func:`resolve`, :func:`set_field`) and the derived-field hooks;
- :mod:`~kdiff.sweep.designs`: :class:`Axis` and the designs (:data:`DESIGNS`:
  grid, random, Latin hypercube);
- :mod:`~kdiff.sweep.spec` and :mod:`~kdiff.sweep.validate`: the whole
  specification (:class:`SweepSpec`), validated before anything is traced;
- :mod:`~kdiff.sweep.toml`: TOML files (:func:`load_toml`);
- :mod:`~kdiff.sweep.evaluate`: the evaluation of one row (:func:`make_row_fn`);
- :mod:`~kdiff.sweep.devices`: the device mesh, sharding, several processes;
- :mod:`~kdiff.sweep.store`: finished chunks on disk (resume);
- :mod:`~kdiff.sweep.runner`: :func:`run_sweep` (plan, compile, execute);
- :mod:`~kdiff.sweep.tables`: the table, its CSV and provenance,
  :func:`aggregate`;
- :mod:`~kdiff.sweep.plots`: heatmaps and line plots of a table.

Numeric *data* leaves are traced: a chunk of rows is one call of
``vmap(row)`` over the swept values, the scenarios and the row ids, so a batch
of configurations is the base Config whose swept leaves get a leading axis.
*Static* fields (``sim.max_steps``, ``ga.population_size``,
``ga.num_generations``...) fix array shapes or scan lengths: a sweep over one
is an outer Python loop, one compiled batch per distinct static value (the
design crosses static axes as a grid even for random or Latin-hypercube
sampling). Non-numeric fields (``robot.integrator``, ``controller.gate``) cannot
be swept.

Order of assignment in a row: first every axis outside ``controller.*``, then
the derived-field hooks (:data:`DERIVED`), then the ``controller.*`` axes. The
default hook ``"avoid_universe"`` keeps the avoidance memberships consistent
with the sensor ranges (:func:`kdiff.model.controllers.rescale_avoid_sets`): when a
range changes, the centres and widths of that input's Gaussian sets are
multiplied by ``new_range / base_range``. A width scale factor on
``controller.avoid.widths`` then multiplies the rescaled widths.

Sharding and determinism. Every chunk is split over all devices JAX sees
(``jax.devices()``, all hosts) with ``jax.shard_map`` over a 1-D
``Mesh(devices, ("batch",))``. Each device always runs ``chunk_size`` rows, a
number that depends on the sweep only, never on the device count: a chunk
holds ``chunk_size * device_count`` rows, the last one is padded with copies
of its first row, and padding is dropped. Every device therefore runs the
same program on the same shapes whatever the number of devices, and the table
is bitwise identical on 1, 2, 4... devices (tested). Random numbers (the
GA's) are keyed by the row's (point, scenario) ids, never by chunk or device.

Multi-host: call :func:`initialize_distributed` (``jax.distributed.initialize``
with gloo CPU collectives) in every process before any other JAX call, then run
the same :func:`run_sweep` in each (the CLI: ``--coordinator HOST:PORT
--num-processes N --process-id I``). Every process builds the same spec and
global input arrays; each computes the rows of its own devices; the outputs
are all-gathered; process 0 alone writes files. Tested with two processes on
loopback, two fake CPU devices each (``tests/sweep/test_sweep_sharding.py``).

Validation: a :class:`SweepSpec` is checked completely when it is built, so
a bad sweep fails before anything is traced, with one line naming the field
or axis and the value. Rows are validated like ``simulate`` validates its
scenario: if an axis moves a start or target into an obstacle, or grows an
obstacle (or the robot) over one, the spec is *rejected*, naming the axis
values and the scenario, rather than run with rows marked invalid (such a row
would read "collided after 0 steps"). A sweep whose table would not fit in
memory is refused from its counted size before anything is allocated.

Resume and progress: with ``out_dir`` every chunk is written atomically to
``out_dir/chunks/`` as soon as it is done, and one line per chunk is logged
(``on_chunk`` receives a :class:`ChunkInfo`). A restarted sweep with the same
specification (checked by a fingerprint in ``out_dir/manifest.json`` and in
every chunk) skips the rows already on disk and loses none, whatever device
count the first run used; with the same chunk size (the default depends on
the sweep alone) the table is bitwise that of an uninterrupted run. A corrupt
manifest or chunk is refused by name (nothing is unpickled), and a second
sweep into a directory in use is refused (``out_dir/sweep.lock``).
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
