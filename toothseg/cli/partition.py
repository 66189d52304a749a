"""``toothseg partition``: cut one tooth off a scan with two clicks (paper 001)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from toothseg.cli.common import STDIO, _check_output, _Parser
from toothseg.errors import ToothSegError


class _UsageError(Exception):
    """A bad ``toothseg partition`` command line (reported as one line, exit 2)."""


def _raise_usage(message: str) -> None:
    raise _UsageError(message)


def _points_as_options(argv: list[str]) -> list[str]:
    """``--points A B`` -> ``--points=A --points=B``, so that negative coordinates
    (``-10.5,2,3``) are not taken for options.
    """
    out: list[str] = []
    taking = False
    argv = list(argv)
    single: list[str] = []
    k = 0
    while k < len(argv):  # --inside X,Y,Z / --outside X,Y,Z: one point each
        tok = argv[k]
        if tok in ("--inside", "--outside") and k + 1 < len(argv) and "," in argv[k + 1]:
            single.append(f"{tok}={argv[k + 1]}")
            k += 2
            continue
        single.append(tok)
        k += 1
    for tok in single:
        if tok == "--points":
            taking = True
            continue
        if taking and "," in tok and not tok.startswith("--"):
            out.append("--points=" + tok)
            continue
        if taking and not any(o.startswith("--points=") for o in out):
            out.append("--points")  # nothing point-like followed: let argparse say so
        taking = False
        out.append(tok)
    if taking and not any(o.startswith("--points=") for o in out):
        out.append("--points")
    return out


def _parse_point(text: str, option: str = "--points") -> list[float]:
    import math

    parts = text.split(",")
    try:
        xyz = [float(p) for p in parts]
    except ValueError:
        xyz = []
    if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz):
        raise ToothSegError(
            f"{option}: {text!r} is not x,y,z (three finite numbers separated by commas)"
        )
    return xyz


def cmd_partition(args: argparse.Namespace) -> int:
    """`toothseg partition`: the two-click partition of one tooth; returns the exit status."""
    from toothseg.errors import ModelError
    from toothseg.interactive.context import prepare_partition
    from toothseg.interactive.partition import partition_tooth
    from toothseg.io.mesh_io import load_mesh

    given = args.points or []
    if len(given) != 2:
        raise ToothSegError(
            "--points takes exactly two clicks (x,y,z x,y,z, at the gaps either side "
            f"of one tooth), got {len(given)}"
        )
    points = [_parse_point(p) for p in given]
    if args.inside is not None and args.outside is not None:
        raise ToothSegError("give --inside or --outside, not both (one third click)")
    inside = None if args.inside is None else _parse_point(args.inside, "--inside")
    outside = None if args.outside is None else _parse_point(args.outside, "--outside")
    out = Path(args.output) if args.output and args.output != STDIO else None
    if out is not None and out.suffix.lower() != ".json":
        raise ToothSegError(f"output must end in .json, got {out.name}")
    _check_output(out)
    t0 = time.perf_counter()
    mesh = load_mesh(Path(args.scan))
    auto_labels, jaw = None, None
    if not args.no_auto:
        from toothseg.auto.pipeline import load_model, segment

        try:
            model = load_model(args.model)
        except ModelError as exc:
            if args.model:
                raise
            print(f"toothseg: note: no FDI suggestion ({exc})", file=sys.stderr)
            model = None
        if model is not None:
            try:
                seg = segment(mesh, model=model)
                auto_labels, jaw = seg.labels, seg.jaw
            except ToothSegError as exc:
                # the partition may still work; the scan check below decides
                print(
                    f"toothseg: note: no FDI suggestion (automatic segmentation failed: {exc})",
                    file=sys.stderr,
                )
    ctx = prepare_partition(mesh, auto_labels=auto_labels, jaw=jaw)
    part = partition_tooth(
        ctx, points, refine_lingual=args.refine_lingual, inside=inside, outside=outside
    )
    text = json.dumps(part.to_dict())
    if out is None:
        print(text)
        return 0
    out.write_text(text + "\n", encoding="utf-8")
    print(
        f"{args.scan}: tooth {part.fdi or '?'}, {len(part.vertices)} vertices, "
        f"{(time.perf_counter() - t0):.2f} s -> {out}"
    )
    return 0


def add_partition_parser(sub: argparse._SubParsersAction[_Parser]) -> None:
    """Add the `partition` sub-command to ``sub``."""
    pt = sub.add_parser(
        "partition",
        help="cut one tooth off a scan with two clicks at its interproximal gaps",
        description="Cut one tooth off with two clicks (x,y,z in mm, on the scan) at the gaps "
        "either side of it, and optionally a third click --inside or --outside it; writes "
        "{boundary, vertices, fdi, elapsed_ms, level, refined_lingual, confidence, "
        "checks_failed} as JSON.",
    )
    pt.add_argument("scan", help="STL, PLY, OBJ, OFF, GLB or VTP file, in millimetres")
    pt.add_argument(
        "--points",
        action="append",
        metavar="X,Y,Z",
        required=True,
        help="the two clicks, e.g. --points -10.6,17.5,4.9 -15.3,14.8,4.8",
    )
    pt.add_argument(
        "--inside", metavar="X,Y,Z", help="optional third click on the tooth (steers a hard tooth)"
    )
    pt.add_argument(
        "--outside",
        metavar="X,Y,Z",
        help="optional third click off the tooth (steers a hard tooth)",
    )
    pt.add_argument("-o", "--output", help="OUT.json (default: stdout)")
    pt.add_argument(
        "--refine-lingual", action="store_true", help="replace a flat lingual boundary by a spline"
    )
    pt.add_argument(
        "--no-auto", action="store_true", help="skip the automatic segmentation (no FDI suggestion)"
    )
    pt.add_argument("--model", help="ONNX model for the FDI suggestion (default: the shipped one)")
    pt.error = _raise_usage  # type: ignore[method-assign,assignment]
