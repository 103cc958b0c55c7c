"""``python -m rockpipe.campaign CONFIG OUT_DIR [--workers N] [--quiet]``."""

import sys

from .run import main

if __name__ == "__main__":
    sys.exit(main())
