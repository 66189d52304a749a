"""Small CT / optical phantom pairs for the tests of ``POST /v1/reconstructions``: three
upper teeth, a 0.5 mm CT and a 0.3 mm scan, so a reconstruction takes a few seconds (whole
jaws are benchmarks/bench_reconstruct.py's)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from toothseg.ct.optical_phantom import PhantomPair, make_pair
from toothseg.io.volume import Volume, write_nifti

KEEP = (11, 12, 13)


def small_pair(seed: int = 1, pose_seed: int = 3, jaw: str = "upper") -> PhantomPair:
    """A CT phantom with the teeth :data:`KEEP` of ``jaw`` (its mirror for the lower jaw)
    and an optical scan of them in a random similarity pose."""
    quadrant = 1 if jaw == "upper" else 4
    keep = [quadrant * 10 + c % 10 for c in KEEP]
    return make_pair(
        jaw=jaw,
        ct_jaws=(jaw,),
        quadrants=(quadrant,),
        missing=[quadrant * 10 + i for i in range(1, 9) if quadrant * 10 + i not in keep],
        spacing=(0.5,) * 3,
        supersample=1,
        seed=seed,
        pose_seed=pose_seed,
        optical_res_mm=0.3,
        holes=4,
    )


def write_scan_ply(pair: PhantomPair, path: Path) -> Path:
    """The pair's optical scan as binary PLY."""
    data = trimesh.Trimesh(pair.vertices, pair.faces, process=False).export(file_type="ply")
    path.write_bytes(data if isinstance(data, bytes) else str(data).encode())
    return path


def write_pair_files(d: Path) -> dict[str, Any]:
    """The files the reconstruction tests upload: ``ct`` (NIfTI of the pair's CT), ``scan``
    (its optical scan, PLY), ``lower`` (a lower jaw's scan), ``empty`` (a volume without
    teeth), and ``pair`` itself."""
    pair = small_pair()
    write_nifti(pair.ct.volume, d / "ct.nii.gz")
    write_scan_ply(pair, d / "scan.ply")
    write_scan_ply(small_pair(seed=5, pose_seed=6, jaw="lower"), d / "lower.ply")
    rng = np.random.default_rng(0)
    empty = Volume(
        rng.normal(40.0, 30.0, (40, 40, 30)).astype(np.float32), np.diag([0.5, 0.5, 0.5, 1.0])
    )
    write_nifti(empty, d / "empty.nii.gz")
    return {
        "pair": pair,
        "ct": d / "ct.nii.gz",
        "scan": d / "scan.ply",
        "lower": d / "lower.ply",
        "empty": d / "empty.nii.gz",
    }
