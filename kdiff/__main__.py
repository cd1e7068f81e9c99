"""``python -m kdiff``: see :mod:`kdiff.cli`."""

import signal
import sys

from kdiff.cli import main

if __name__ == "__main__":
    # Ctrl-C is a KeyboardInterrupt again (kdiff/__init__.py quiets start-up).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.exit(main())
