"""The ``toothseg`` parser and dispatch, and the two commands that hand their arguments on
(``train``, ``serve``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from toothseg import __version__
from toothseg.cli.common import _fail, _Parser, _subparser
from toothseg.cli.ct import add_ct_parser, add_reconstruct_parser, cmd_ct, cmd_reconstruct
from toothseg.cli.partition import (
    _points_as_options,
    _UsageError,
    add_partition_parser,
    cmd_partition,
)
from toothseg.cli.segment import (
    add_evaluate_parser,
    add_segment_parser,
    cmd_evaluate,
    cmd_segment,
)
from toothseg.errors import ToothSegError


def cmd_train(args: argparse.Namespace, rest: Sequence[str]) -> int:
    """`toothseg train`: hand the remaining arguments to :mod:`toothseg.training.train`."""
    try:
        from toothseg.training.train import main as train_main
    except ImportError as exc:
        return _fail(f"training needs the 'train' extra (pip install 'toothseg[train]'): {exc}")
    return int(train_main(list(rest)) or 0)


def cmd_serve(rest: Sequence[str]) -> int:
    """`toothseg serve`: start the HTTP service (the server extra) with the remaining arguments."""
    try:
        from toothseg.serve import check_server_extra
        from toothseg.serve import main as serve_main

        check_server_extra()
    except ImportError as exc:
        missing = f"no module {exc.name!r}" if exc.name else str(exc).splitlines()[0]
        return _fail(
            f"'toothseg serve' needs the 'server' extra ({missing}): pip install 'toothseg[server]'"
        )
    return int(serve_main(list(rest)) or 0)


def build_parser() -> argparse.ArgumentParser:
    """The `toothseg` argument parser with every sub-command."""
    p = _Parser(prog="toothseg", description="Tooth segmentation of intraoral scans.")
    p.add_argument("--version", action="version", version=f"toothseg {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    add_segment_parser(sub)
    add_partition_parser(sub)
    add_evaluate_parser(sub)
    sub.add_parser(
        "train", help="train a U-Net on labelled scans (see 'toothseg train -h')", add_help=False
    )
    sub.add_parser("serve", help="run the HTTP API (see 'toothseg serve -h')", add_help=False)
    add_ct_parser(sub)  # toothseg ct (issue 13)
    add_reconstruct_parser(sub)  # toothseg reconstruct (issue 14)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `toothseg` command; returns the exit status (bad input: one line,
    status 2).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] in ("train", "serve"):
        try:
            return (
                cmd_train(argparse.Namespace(), argv[1:])
                if argv[0] == "train"
                else cmd_serve(argv[1:])
            )
        except ToothSegError as exc:
            return _fail(str(exc))
        except KeyboardInterrupt:
            return 130
    if argv and argv[0] == "partition":
        try:
            args, extra = parser.parse_known_args(_points_as_options(argv))
            if extra:
                raise _UsageError(f"unrecognized arguments: {' '.join(extra)}")
        except _UsageError as exc:
            return _fail(f"partition: {exc}")
    else:
        args, extra = parser.parse_known_args(argv)
        if extra:
            # argparse would report it with the top-level usage: use the command's own
            _subparser(parser, args.command).error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        if args.command == "segment":
            return cmd_segment(args)
        if args.command == "partition":
            return cmd_partition(args)
        if args.command == "evaluate":
            return cmd_evaluate(args)
        if args.command == "ct":  # toothseg ct (issue 13)
            return cmd_ct(args)
        if args.command == "reconstruct":  # toothseg reconstruct (issue 14)
            return cmd_reconstruct(args)
    except ToothSegError as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except MemoryError:
        return _fail("out of memory while processing the scan")
    except BrokenPipeError:  # `-o - | head`: the reader left; say nothing more
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        return _fail(f"{exc.filename or ''}: {exc.strerror or exc}".strip(": "))
    return _fail(f"unknown command {args.command}")
