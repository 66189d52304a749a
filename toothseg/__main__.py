"""``python -m toothseg``: the same command line as ``toothseg``."""

import sys

from toothseg.cli import main

if __name__ == "__main__":
    sys.exit(main())
