"""Every command of ``python -m kdiff``: simulate, optimize, sweep, emulate, drive,
calibrate.

:func:`main` parses the command line and runs one command
(:mod:`kdiff.cli.main`: ``simulate`` and ``sweep``; :mod:`kdiff.cli.optimize`:
``optimize``; :mod:`kdiff.cli.hardware`:
``emulate``, ``drive`` and ``calibrate``, over :mod:`kdiff.hardware`, which
stays a library). Bad input is a :class:`UsageError`
(:mod:`kdiff.cli.args`): one line on stderr, exit status 2, never a traceback;
Ctrl-C is one line and exit status 130.
Heavy modules (JAX) are imported only once a command runs.
"""

from kdiff.cli.args import UsageError
from kdiff.cli.main import build_parser, main

__all__ = ["UsageError", "build_parser", "main"]
