"""``python -m kdiff``: see :mod:`kdiff.cli`."""

import sys

from kdiff.cli import main

if __name__ == "__main__":
    sys.exit(main())
