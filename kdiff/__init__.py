"""kdiff: a differentiable JAX simulator of the Khepera II fuzzy navigation paper.

Quick start::

    import kdiff
    cfg = kdiff.preset("paper")
    sc = kdiff.make_scenario(start=(0, 0), target=(300, 400), obstacles=[(100, 100)])
    traj, metrics = kdiff.rollout(cfg, sc)

The face names the everyday objects; each concept has a folder with a face
of its own (floors from the bottom, none imports a higher one):
:mod:`kdiff.model` (robot, sensors, fuzzy inference, controllers, eq. (8)-(14)
gradients), :mod:`kdiff.config` (presets), :mod:`kdiff.world` (scenarios),
:mod:`kdiff.sim` (rollouts, the batched kernel), :mod:`kdiff.io` (files),
:mod:`kdiff.analysis` (lower bounds, outcomes, statistics), :mod:`kdiff.optim`
(every optimiser, the driver, the registry), :mod:`kdiff.studies` (fair
comparisons, Table 2, the gradient audit), :mod:`kdiff.viz` (figures),
:mod:`kdiff.sweep` (vectorised sweeps), :mod:`kdiff.hardware` (the serial
robot, its emulator) and :mod:`kdiff.cli` (``python -m kdiff``).
Units: mm, s, rad inside; degrees only at the command line.
"""

import sys as _sys

_argv = [*_sys.orig_argv, "-m"]  # (the "-m" makes index() safe)
if _sys.argv[:1] == ["-m"] and _argv[_argv.index("-m") + 1 :][:1] == ["kdiff"]:
    # `python -m kdiff` is importing the package (JAX: seconds). A Ctrl-C now
    # ends it at once with one line, status 130 (nothing is open yet; an
    # import cut short can crash the interpreter's exit), not a traceback;
    # kdiff/__main__.py gives Ctrl-C back to kdiff.cli.main.
    import os as _os
    import signal as _signal

    def _interrupted(signum, frame):
        _os.write(2, b"kdiff: interrupted\n")
        _os._exit(130)

    _signal.signal(_signal.SIGINT, _interrupted)

from kdiff import xla_flags  # noqa: E402
from kdiff._version import __version__  # noqa: E402

xla_flags.apply()  # before any JAX computation: see kdiff/xla_flags.py

from kdiff.config import Config, SimParams, preset  # noqa: E402
from kdiff.model.controllers import Conclusions  # noqa: E402
from kdiff.model.learnable import Learnable  # noqa: E402
from kdiff.sim import (  # noqa: E402
    Metrics,
    Trajectory,
    metrics_batch,
    rollout,
    rollout_batch,
)
from kdiff.world import Scenario, make_scenario, random_scenarios  # noqa: E402

__all__ = [
    "__version__",
    "Conclusions",
    "Config",
    "Learnable",
    "Metrics",
    "Scenario",
    "SimParams",
    "Trajectory",
    "make_scenario",
    "metrics_batch",
    "preset",
    "random_scenarios",
    "rollout",
    "rollout_batch",
]
