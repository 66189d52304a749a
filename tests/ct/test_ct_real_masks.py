"""Phantoms built on the two real CBCT label maps of ../shared/data/ct-masks (skip if absent)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from toothseg.ct.evaluate import dice
from toothseg.ct.label_phantom import phantom_from_label_map
from toothseg.ct.pipeline import reconstruct

ROOT = Path(__file__).resolve().parents[2]
MASKS = Path(os.environ.get("TOOTHSEG_SHARED", ROOT.parent / "shared")) / "data" / "ct-masks"


def _load(name: str):
    path = MASKS / name
    if not path.exists():
        pytest.skip(
            f"real CBCT label maps not available: {path} is absent (needs ../shared "
            "beside the checkout)"
        )
    import nibabel as nib

    img = nib.load(str(path))
    return np.asarray(img.dataobj), img.affine


def test_dbt1_label_map_phantom_union_dice():
    """DBT1_0002 (0.25 mm, LAS): resampled to 0.5 mm here to stay fast (the benchmark: 0.25)."""
    lab, aff = _load("DBT1_0002.nii.gz")
    # 0.5 mm, and the patient's left half only (x index beyond the middle is patient left in LAS)
    lab = (lab[::2, ::2, ::2] > 0).astype(np.int16)
    aff = aff.copy()
    aff[:3, :3] = aff[:3, :3] * 2
    half = lab.shape[0] // 2 - 8
    lab = lab[half:]
    aff[:3, 3] = aff[:3, 3] + aff[:3, 0] * half
    vol, truth = phantom_from_label_map(lab, aff, {1: "tooth"}, seed=1)
    res = reconstruct(vol)
    assert len(res.teeth) >= 8
    assert dice(truth, res.fdi_volume() > 0) > 0.85
    assert all(t.watertight and t.manifold for t in res.teeth)
