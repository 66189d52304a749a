"""``toothseg ct`` (issue 13: a CT / CBCT volume in, one closed mesh per tooth out) and
``toothseg reconstruct`` (issue 14: CT roots + optical crowns, one closed mesh per tooth).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from toothseg.cli.common import _Parser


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


def cmd_reconstruct(args: argparse.Namespace) -> int:
    """`toothseg reconstruct`: complete teeth from a CT volume and an optical scan; returns the
    exit status.
    """
    from toothseg.ct.complete import complete_teeth, load_landmarks
    from toothseg.ct.pipeline import CTSettings

    landmarks = load_landmarks(args.landmarks) if args.landmarks else None
    settings = CTSettings(max_voxels=args.max_voxels)
    res = complete_teeth(
        args.volume,
        args.optical,
        jaw=args.jaw,
        landmarks=landmarks,
        settings=settings,
        crowns=args.crowns,
        bone=not args.no_bone,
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
        "-o",
        "--output",
        help="OUT.glb (default OPTICAL.complete.glb): nodes tooth_NN, gum and bone",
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
    r.add_argument(
        "--crowns",
        choices=["bending", "cosegment"],
        default="bending",
        help="crowns on the optical scan: CT co-segmentation refined by paper 002's Eq. 6 "
        "region growing (default), or the co-segmentation alone",
    )
    r.add_argument(
        "--no-bone", action="store_true", help="leave the CT's bone surface (the bone node) out"
    )
    r.add_argument("--max-voxels", type=int, default=MAX_VOXELS, help="refuse bigger volumes")
