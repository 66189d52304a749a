"""``toothseg segment`` (one scan -> Teeth3DS JSON or GLB) and ``toothseg evaluate`` (scores
against Teeth3DS labels).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from toothseg.cli.common import (
    MESH_SUFFIXES,
    STDIO,
    Progress,
    _check_output,
    _formats,
    _load_labels,
    _Parser,
)
from toothseg.errors import ToothSegError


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
    """`toothseg evaluate`: score a prediction against Teeth3DS labels; returns the exit status."""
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


def add_segment_parser(sub: argparse._SubParsersAction[_Parser]) -> None:
    """Add the `segment` sub-command to ``sub``."""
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
        "unless there are more teeth than numbers left, with a warning)",
    )
    s.add_argument(
        "--dentition",
        choices=["permanent", "mixed"],
        default=None,
        type=str.lower,
        help="hint: 'mixed' for a child's mixed dentition (second / third molars improbable)",
    )


def add_evaluate_parser(sub: argparse._SubParsersAction[_Parser]) -> None:
    """Add the `evaluate` sub-command to ``sub``."""
    e = sub.add_parser("evaluate", help="score a prediction against the truth")
    e.add_argument("truth", help="Teeth3DS JSON of the truth")
    e.add_argument("pred", help="Teeth3DS JSON of the prediction")
    e.add_argument("--mesh", help="the scan (default: the file beside TRUTH with a mesh suffix)")
    e.add_argument("--json", action="store_true", help="print all scores as JSON")
