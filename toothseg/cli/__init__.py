"""Command line: ``toothseg segment | partition | evaluate | train | serve | ct | reconstruct``.

Also runs as ``python -m toothseg`` (and ``python -m toothseg.cli``).  Errors on bad input
print one readable line to stderr (``toothseg: error: ...``) and exit with status 2, no
traceback; a bad command line prints the command's usage first.  ``segment`` reports
progress on stderr (one line per stage, or a bar on a terminal; ``--quiet`` silences it),
reads the scan from standard input when it is ``-`` and writes the JSON to standard output
with ``-o -``.

One module per sub-command group: :mod:`toothseg.cli.segment` (``segment``, ``evaluate``),
:mod:`toothseg.cli.partition`, :mod:`toothseg.cli.ct` (``ct``, ``reconstruct``);
:mod:`toothseg.cli.entry` builds the parser, dispatches, and hands ``train`` and ``serve``
their arguments; :mod:`toothseg.cli.common` holds what they share.  ``toothseg.cli:main``
is the console entry point.
"""

from toothseg.cli.common import MESH_SUFFIXES, STDIO, Progress
from toothseg.cli.ct import cmd_ct, cmd_reconstruct
from toothseg.cli.entry import build_parser, cmd_serve, cmd_train, main
from toothseg.cli.partition import cmd_partition
from toothseg.cli.segment import cmd_evaluate, cmd_segment

__all__ = [
    "MESH_SUFFIXES",
    "STDIO",
    "Progress",
    "build_parser",
    "cmd_ct",
    "cmd_evaluate",
    "cmd_partition",
    "cmd_reconstruct",
    "cmd_segment",
    "cmd_serve",
    "cmd_train",
    "main",
]
