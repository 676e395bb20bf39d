"""``python -m visiodometry``: the command line (:mod:`visiodometry.app.cli`)."""

import sys

from visiodometry.app.cli import main

if __name__ == "__main__":
    sys.exit(main())
