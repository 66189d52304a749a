"""Command line: ``toothseg segment | partition | evaluate | train | serve``.

Also runs as ``python -m toothseg``.  Errors on bad input print one readable line to
stderr (``toothseg: error: ...``) and exit with status 2, no traceback; a bad command
line prints the command's usage first.  ``segment`` reports progress on stderr (one line
per stage, or a bar on a terminal; ``--quiet`` silences it), reads the scan from
standard input when it is ``-`` and writes the JSON to standard output with ``-o -``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn, TextIO

from toothseg import __version__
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


def _read_stdin_scan(file_type: str | None) -> bytes:
    """The scan piped into standard input (``segment -``)."""
    from toothseg.io.mesh_io import SUPPORTED_FORMATS

    if not file_type:
        raise ToothSegError(
            f"reading a scan from standard input needs --format ({', '.join(SUPPORTED_FORMATS)})"
        )
    if sys.stdin is None or sys.stdin.isatty():
        raise ToothSegError(
            "standard input is a terminal; pipe a scan in (segment - --format ply < scan.ply)"
        )
    data = sys.stdin.buffer.read()
    if not data:
        raise ToothSegError("no scan on standard input (it was empty)")
    return data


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


def _find_mesh_beside(label_path: Path) -> Path:
    for suffix in MESH_SUFFIXES:
        cand = label_path.with_suffix(suffix)
        if cand.exists():
            return cand
    raise ToothSegError(
        f"no scan found beside {label_path} (looked for {', '.join(MESH_SUFFIXES)}); pass --mesh"
    )


def cmd_segment(args: argparse.Namespace) -> int:
    """`toothseg segment`: segment one scan and write JSON / GLB; returns the exit status."""
    import numpy as np

    from toothseg.auto.fdi import validate_hints
    from toothseg.auto.pipeline import segment
    from toothseg.config import PipelineSettings
    from toothseg.export import patient_id, to_glb_bytes, to_json_bytes

    missing, dentition = validate_hints(
        args.missing_teeth, args.dentition
    )  # one line when malformed
    settings = PipelineSettings()
    overrides = {}
    if args.threads:
        overrides["onnx_threads"] = args.threads
    if args.capacity:
        overrides["capacity"] = args.capacity
    if args.no_refine:
        overrides["refine"] = False
    if overrides:
        settings = settings.model_copy(update=overrides)
    oracle = None
    if args.oracle:
        doc = _load_labels(Path(args.oracle))
        if "face_labels" not in doc:
            raise ToothSegError(f"{args.oracle}: oracle needs per-face 'face_labels'")
        oracle = np.asarray(doc["face_labels"], np.int64)
    from_stdin = args.scan == STDIO
    if args.output:
        out = Path(args.output)
    else:
        out = Path(STDIO) if from_stdin else Path(args.scan).with_suffix(".labels.json")
    to_stdout = str(out) == STDIO
    if not to_stdout and out.suffix.lower() not in (".json", ".glb"):
        raise ToothSegError(
            f"output must end in .json or .glb (or be - for JSON on stdout), got {out.name}"
        )
    _check_output(out)
    source: Path | bytes = _read_stdin_scan(args.format) if from_stdin else Path(args.scan)
    t0 = time.perf_counter()
    progress = Progress(enabled=not args.quiet)
    try:
        seg = segment(
            source,
            jaw=args.jaw,
            model=args.model,
            settings=settings,
            progress=progress,
            file_type=args.format,
            oracle_face_labels=oracle,
            missing_teeth=missing,
            dentition=dentition,
        )
    finally:
        progress.close()
    for w in seg.warnings:
        print(f"toothseg: warning: {w}", file=sys.stderr)
    pid = "" if from_stdin else patient_id(args.scan)
    if to_stdout:
        sys.stdout.buffer.write(to_json_bytes(seg, pid) + b"\n")
        sys.stdout.flush()
    else:
        data = to_glb_bytes(seg) if out.suffix.lower() == ".glb" else to_json_bytes(seg, pid)
        out.write_bytes(data)
    if not args.quiet:
        teeth = sorted(int(t) for t in np.unique(seg.labels[seg.labels > 0]))
        print(
            f"{'stdin' if from_stdin else args.scan}: {seg.jaw} jaw, {len(teeth)} teeth {teeth}, "
            f"{(time.perf_counter() - t0):.2f} s -> {'stdout' if to_stdout else out}",
            file=sys.stderr if to_stdout else sys.stdout,
        )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """`toothseg evaluate`: score a segmentation against Teeth3DS labels; returns the exit
    status.
    """
    from toothseg.eval.metrics import evaluate_labels
    from toothseg.io.mesh_io import load_mesh

    truth_p, pred_p = Path(args.truth), Path(args.pred)
    truth, pred = _load_labels(truth_p), _load_labels(pred_p)
    mesh_path = Path(args.mesh) if args.mesh else _find_mesh_beside(truth_p)
    mesh = load_mesh(mesh_path)
    for name, doc in (("truth", truth), ("prediction", pred)):
        if len(doc["labels"]) != mesh.n_vertices:
            raise ToothSegError(
                f"{name} has {len(doc['labels'])} vertex labels, {mesh_path.name} has "
                f"{mesh.n_vertices} vertices"
            )
    scores = evaluate_labels(mesh.vertices, mesh.faces, truth, pred)
    if args.json:
        print(json.dumps(scores, indent=2, default=float))
    else:
        for key, val in scores.items():
            if isinstance(val, dict):
                continue
            print(f"{key:>20}: {val:.4f}" if isinstance(val, float) else f"{key:>20}: {val}")
    return 0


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
            except (
                ToothSegError
            ) as exc:  # the partition may still work; the scan check below decides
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


def _formats() -> tuple[str, ...]:
    from toothseg.io.mesh_io import SUPPORTED_FORMATS

    return SUPPORTED_FORMATS


# --- toothseg ct (issue 13): CT / CBCT volume in, one closed mesh per tooth out -------------
def cmd_ct(args: argparse.Namespace) -> int:
    """`toothseg ct`: teeth from a CT / CBCT volume; returns the exit status."""
    from toothseg.ct.pipeline import CTSettings, reconstruct

    settings = CTSettings(
        threshold_hu=args.threshold, max_voxels=args.max_voxels, target_faces=args.faces
    )
    res = reconstruct(args.volume, jaw=args.jaw, settings=settings)
    out = Path(args.output) if args.output else Path(str(args.volume).rstrip("/\\") + ".teeth.glb")
    out.write_bytes(res.to_glb_bytes())
    if args.json:
        Path(args.json).write_bytes(res.to_json_bytes())
    fdis = " ".join(str(t.fdi) for t in sorted(res.teeth, key=lambda t: t.fdi))
    print(f"{len(res.teeth)} teeth ({fdis}) at {res.threshold_hu:.0f} HU -> {out}", file=sys.stderr)
    return 0


def add_ct_parser(sub: argparse._SubParsersAction[_Parser]) -> None:
    """Add the `ct` sub-command to ``sub``."""
    from toothseg.io.volume import MAX_VOXELS

    c = sub.add_parser(
        "ct",
        help="CT/CBCT volume -> one closed mesh per tooth (GLB) and JSON",
        description="Reconstruct every tooth (crown and root) of a CT volume as its "
        "own closed mesh in RAS+ mm, numbered in FDI.",
    )
    c.add_argument("volume", help="DICOM folder or zip, .nii, .nii.gz or .nrrd")
    c.add_argument(
        "-o", "--output", help="OUT.glb (default VOLUME.teeth.glb), one node tooth_NN per tooth"
    )
    c.add_argument(
        "--json", metavar="OUT.json", help="per-tooth measurements, threshold, spacing, timings"
    )
    c.add_argument("--jaw", choices=["upper", "lower", "both"], default="both")
    c.add_argument(
        "--threshold", type=float, help="tooth threshold in HU (default: from the histogram)"
    )
    c.add_argument(
        "--faces", type=int, default=12000, help="target faces per tooth (0: no decimation)"
    )
    c.add_argument("--max-voxels", type=int, default=MAX_VOXELS, help="refuse bigger volumes")


# --- end toothseg ct ---------------------------------------------------------------------------


# --- toothseg reconstruct (issue 14): CT roots + optical crowns, one closed mesh per tooth -----
def cmd_reconstruct(args: argparse.Namespace) -> int:
    """`toothseg reconstruct`: complete teeth from a CT volume and an optical scan; returns the
    exit status.
    """
    from toothseg.ct.complete import complete_teeth, load_landmarks
    from toothseg.ct.pipeline import CTSettings

    landmarks = load_landmarks(args.landmarks) if args.landmarks else None
    settings = CTSettings(max_voxels=args.max_voxels)
    res = complete_teeth(
        args.volume, args.optical, jaw=args.jaw, landmarks=landmarks, settings=settings
    )
    out = Path(args.output) if args.output else Path(str(args.optical) + ".complete.glb")
    out.write_bytes(res.to_glb_bytes())
    if args.json:
        Path(args.json).write_bytes(res.to_json_bytes())
    if args.stl_zip:
        Path(args.stl_zip).write_bytes(res.to_stl_zip_bytes())
    reg = res.registration
    fdis = " ".join(str(t.fdi) for t in sorted(res.teeth, key=lambda t: t.fdi))
    print(
        f"{len(res.teeth)} teeth ({fdis}), {res.jaw} jaw, registration RMS {reg.rms_mm:.3f} mm, "
        f"{100 * reg.inlier_fraction:.0f} % inliers -> {out}",
        file=sys.stderr,
    )
    return 0


def add_reconstruct_parser(sub: argparse._SubParsersAction[_Parser]) -> None:
    """Add the `reconstruct` sub-command to ``sub``."""
    from toothseg.io.volume import MAX_VOXELS

    r = sub.add_parser(
        "reconstruct",
        help="CT volume + intraoral scan -> complete teeth (optical crown, CT root)",
        description="Register the CT's teeth to the intraoral scan (7 DOF, from any pose), "
        "fuse each optical crown with its CT root into one closed mesh; outputs in the "
        "optical scan's frame.",
    )
    r.add_argument(
        "volume", help="what 'toothseg ct' reads: DICOM folder or zip, .nii, .nii.gz or .nrrd"
    )
    r.add_argument(
        "optical", help="what 'toothseg segment' reads: STL, PLY, OBJ, OFF, GLB or VTP, in mm"
    )
    r.add_argument(
        "-o", "--output", help="OUT.glb (default OPTICAL.complete.glb): nodes tooth_NN and gum"
    )
    r.add_argument(
        "--json", metavar="OUT.json", help="registration, per-tooth measurements, timings_ms"
    )
    r.add_argument("--stl-zip", metavar="OUT.zip", help="a zip of per-tooth STL files")
    r.add_argument(
        "--jaw", choices=["upper", "lower"], help="the scanned jaw (default: the better fit)"
    )
    r.add_argument(
        "--landmarks",
        metavar="PAIRS.json",
        help='optional start: {"pairs": [{"ct": [x,y,z], "optical": [x,y,z]}, ...]} (>= 3)',
    )
    r.add_argument("--max-voxels", type=int, default=MAX_VOXELS, help="refuse bigger volumes")


# --- end toothseg reconstruct ------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The `toothseg` argument parser with every sub-command."""
    p = _Parser(prog="toothseg", description="Tooth segmentation of intraoral scans.")
    p.add_argument("--version", action="version", version=f"toothseg {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("segment", help="segment one scan into FDI-labelled teeth")
    s.add_argument(
        "scan", help="STL, PLY, OBJ, OFF, GLB or VTP file, in millimetres; - reads standard input"
    )
    s.add_argument("--jaw", choices=["auto", "upper", "lower"], default="auto")
    s.add_argument(
        "-o",
        "--output",
        help="OUT.json (Teeth3DS) or OUT.glb, or - for the JSON on standard output; "
        "default SCAN.labels.json (standard output when SCAN is -)",
    )
    s.add_argument(
        "--format",
        choices=_formats(),
        type=str.lower,
        help="the scan's format (needed with -; overrides the file's extension)",
    )
    s.add_argument(
        "-q", "--quiet", action="store_true", help="no progress or summary on the terminal"
    )
    s.add_argument("--model", help="ONNX model (default: the shipped one, or TOOTHSEG_MODEL_PATH)")
    s.add_argument("--threads", type=int, default=0, help="onnxruntime threads")
    s.add_argument("--capacity", choices=["curvature", "fcc"], help="max-flow capacity formula")
    s.add_argument("--no-refine", action="store_true", help="skip the max-flow refinement")
    s.add_argument(
        "--oracle",
        metavar="TRUTH.json",
        help="render the mask from known face labels instead of the model",
    )
    s.add_argument(
        "--missing-teeth",
        metavar="FDI,FDI,...",
        default=None,
        help="hint: FDI numbers known to be absent, e.g. 18,28 (never used for a tooth "
        "unless there are "
        "more teeth than numbers left, with a warning)",
    )
    s.add_argument(
        "--dentition",
        choices=["permanent", "mixed"],
        default=None,
        type=str.lower,
        help="hint: 'mixed' for a child's mixed dentition (second / third molars improbable)",
    )

    pt = sub.add_parser(
        "partition",
        help="cut one tooth off a scan with two clicks at its interproximal gaps",
        description="Cut one tooth off with two clicks (x,y,z in mm, on the scan) at the gaps "
        "either "
        "side of it, and optionally a third click --inside or --outside it; writes "
        "{boundary, vertices, fdi, "
        "elapsed_ms, level, refined_lingual, confidence, checks_failed} as JSON.",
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

    e = sub.add_parser("evaluate", help="score a prediction against the truth")
    e.add_argument("truth", help="Teeth3DS JSON of the truth")
    e.add_argument("pred", help="Teeth3DS JSON of the prediction")
    e.add_argument("--mesh", help="the scan (default: the file beside TRUTH with a mesh suffix)")
    e.add_argument("--json", action="store_true", help="print all scores as JSON")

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


if __name__ == "__main__":
    sys.exit(main())
