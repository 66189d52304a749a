"""What every ``toothseg`` sub-command shares: the error line, the parser class, progress on
stderr, output checks and label files.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn, TextIO

from toothseg.errors import ToothSegError

MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off", ".glb", ".vtp")

STDIO = "-"


def _fail(msg: str, code: int = 2) -> int:
    print(f"toothseg: error: {msg}", file=sys.stderr)
    return code


class _Parser(argparse.ArgumentParser):
    """``argparse`` with ToothSeg's error format.

    A bad command line prints the usage of the (sub)command, then one
    ``toothseg: error: ...`` line, and exits with status 2.
    """

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        sub = self.prog.removeprefix("toothseg").strip()
        self.exit(2, f"toothseg: error: {sub + ': ' if sub else ''}{message}\n")


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    """The parser of subcommand ``name``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            sub: argparse.ArgumentParser = action.choices[name]
            return sub
    raise KeyError(name)


class Progress:
    """Stage progress on stderr, for ``pipeline.segment(progress=...)``.

    Parameters
    ----------
    stream : text stream, optional
        Where to write (default ``sys.stderr``).
    enabled : bool
        ``False`` writes nothing (``--quiet``).
    bar : bool, optional
        Draw one progress bar redrawn in place (the default when ``stream`` is a
        terminal) instead of one line per stage.
    """

    width = 30

    def __init__(
        self, stream: TextIO | None = None, enabled: bool = True, bar: bool | None = None
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        isatty = getattr(self.stream, "isatty", None)
        self.bar = bool(isatty and isatty()) if bar is None else bar
        self.t0 = time.perf_counter()
        self.open_bar = False

    def __call__(self, stage: str, fraction: float) -> None:
        """Report that ``stage`` finished, ``fraction`` (0..1) of the work done."""
        if not self.enabled:
            return
        pct = int(round(100 * min(max(fraction, 0.0), 1.0)))
        elapsed = time.perf_counter() - self.t0
        if self.bar:
            filled = int(round(self.width * pct / 100))
            self.stream.write(
                f"\r[{'#' * filled}{'.' * (self.width - filled)}] {pct:3d}% {stage:<15} "
                f"{elapsed:6.1f} s"
            )
            self.open_bar = pct < 100
            if not self.open_bar:
                self.stream.write("\n")
        else:
            self.stream.write(f"toothseg: {stage} done ({pct}%, {elapsed:.1f} s)\n")
        self.stream.flush()

    def close(self) -> None:
        """End an unfinished bar's line (after an error)."""
        if self.open_bar:
            self.stream.write("\n")
            self.stream.flush()
            self.open_bar = False


def _check_output(out: Path | None) -> None:
    """Fail before any work when ``out`` cannot be written where it is asked."""
    if out is None or str(out) == STDIO:
        return
    folder = out.parent
    if not folder.exists():
        raise ToothSegError(f"output folder {folder} does not exist")
    if not folder.is_dir():
        raise ToothSegError(f"output folder {folder} is not a folder")
    if out.is_dir():
        raise ToothSegError(f"output {out} is a folder; give a file name")


def _load_labels(path: Path) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise ToothSegError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ToothSegError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or "labels" not in doc:
        raise ToothSegError(f"{path}: not a Teeth3DS label file (no 'labels' key)")
    return doc


def _formats() -> tuple[str, ...]:
    from toothseg.io.mesh_io import SUPPORTED_FORMATS

    return SUPPORTED_FORMATS
