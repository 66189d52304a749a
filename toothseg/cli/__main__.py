"""``python -m toothseg.cli``: the same command line as ``toothseg``."""

import sys

from toothseg.cli.entry import main

if __name__ == "__main__":
    sys.exit(main())
