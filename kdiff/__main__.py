"""``python -m kdiff``: see :mod:`kdiff.cli`.

An interrupted command (exit status 130) ends without the interpreter's
teardown, which could crash with XLA's threads still compiling or running
an interrupted batch (a sweep's); its files are already whole or absent.
"""

import os
import signal
import sys

from kdiff.cli import main

if __name__ == "__main__":
    # Ctrl-C is a KeyboardInterrupt again (kdiff/__init__.py quiets start-up).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    code = main()
    if code == 130:  # interrupted: nothing half-written is left to finish
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
