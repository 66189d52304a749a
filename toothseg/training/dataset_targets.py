"""Training targets from pixel labels, and the in-memory training arrays.

Targets
-------
Original per-face FDI labels (Teeth3DS ``face_labels``) are carried to the working
mesh through ``work.face_map`` and to pixels through ``gimage.pix2face``.  Then,
per tooth (at the target resolution, distances in that resolution's pixels):

* **shrinking** – a tooth pixel is dropped when it is within ``erode_px`` of a
  non-tooth pixel (gum or empty) or within ``gap_px`` of a pixel of *another* tooth,
  so neighbouring teeth are always separated by a background gap of at least
  ``2 * gap_px`` pixels.  The pipeline's max-flow refinement on the mesh re-grows
  the teeth to their true boundary (paper 000 §3.3);
* **core** – pixels of the shrunk tooth farther than ``core_frac`` × (its largest
  inner distance) from its border (seeds for the watershed in :mod:`toothseg.auto.decode`);
* **boundary weight** – ρ (20, paper 000 Eq. 7) on pixels within ``band_px`` of the
  shrunk mask's border and on every removed gap pixel; 1 elsewhere; 0 on pixels of
  hole-filling faces (no ground truth there).

Arrays
------
:func:`load_arrays` reads cached examples (:mod:`toothseg.training.dataset`) and builds
the targets at a training resolution: :class:`Arrays`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from toothseg.errors import DatasetError


def pixel_fdi(pix2face: np.ndarray, face_map: np.ndarray, face_labels: np.ndarray) -> np.ndarray:
    """FDI label of every pixel.

    Parameters
    ----------
    pix2face : (H, W) int64
        Work face per pixel, -1 = empty.
    face_map : (l,) int64
        Original face per work face, -1 for hole-fill faces.
    face_labels : (m,) int32
        Original FDI per face.

    Returns
    -------
    (H, W) int16
        FDI per pixel, 0 gum, -1 empty pixel, -2 hole-fill face (no truth).
    """
    out = np.full(pix2face.shape, -1, np.int16)
    inside = pix2face >= 0
    orig = face_map[pix2face[inside]]
    vals = np.where(orig >= 0, face_labels[np.maximum(orig, 0)], -2)
    out[inside] = vals.astype(np.int16)
    return out


def downsample_labels(fdi: np.ndarray, scale: int) -> np.ndarray:
    """Nearest (top-left of each block's centre) downsampling of a label image."""
    if scale == 1:
        return fdi
    o = scale // 2
    return np.ascontiguousarray(fdi[o::scale, o::scale])


def downsample_image(img: np.ndarray, scale: int) -> np.ndarray:
    """Area (block-mean) downsampling, identical to ``avg_pool2d(scale)``."""
    if scale == 1:
        return img.astype(np.float32)
    h, w = img.shape
    result: np.ndarray = (
        img.reshape(h // scale, scale, w // scale, scale).mean(axis=(1, 3)).astype(np.float32)
    )
    return result


@dataclass
class TargetConfig:
    """Shrinking / core / boundary parameters in pixels of the *target* resolution."""

    erode_px: float = 1.0
    gap_px: float = 1.5
    band_px: float = 1.0
    core_frac: float = 0.4
    rho: float = 20.0

    @classmethod
    def for_scale(cls, scale: int) -> TargetConfig:
        """Defaults for a target at ``256/scale × 1024/scale`` (given at 128×512)."""
        f = 2.0 / scale
        return cls(erode_px=1.0 * f, gap_px=1.5 * f, band_px=1.0 * f)


def make_targets(fdi: np.ndarray, cfg: TargetConfig | None = None) -> dict[str, np.ndarray]:
    """Shrunk tooth mask, instances, core mask and boundary weights.

    Parameters
    ----------
    fdi : (H, W) int16
        Pixel FDI labels as from :func:`pixel_fdi`.
    cfg : TargetConfig

    Returns
    -------
    dict with ``instances`` (H, W) int16 (FDI of the shrunk tooth, 0 elsewhere),
    ``tooth`` (H, W) uint8, ``core`` (H, W) uint8, ``weight`` (H, W) float32.
    """
    cfg = cfg or TargetConfig()
    teeth = [int(t) for t in np.unique(fdi) if t > 0]
    inst = np.zeros(fdi.shape, np.int16)
    core = np.zeros(fdi.shape, np.uint8)
    anytooth = fdi > 0
    not_tooth = (fdi == 0) | (fdi == -1)
    d_gum = (
        ndimage.distance_transform_edt(~not_tooth) if not_tooth.any() else np.full(fdi.shape, 1e9)
    )
    for t in teeth:
        m = fdi == t
        other = anytooth & ~m
        d_other = ndimage.distance_transform_edt(~other) if other.any() else np.full(fdi.shape, 1e9)
        keep = m & (d_other > cfg.gap_px) & (d_gum > cfg.erode_px)
        if not keep.any():
            continue
        lab, n = ndimage.label(keep)
        if n > 1:  # keep the largest piece so each tooth is one instance
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            keep = lab == int(np.argmax(sizes))
        inst[keep] = t
        d_in = ndimage.distance_transform_edt(keep)
        core[keep & (d_in >= max(1.0, cfg.core_frac * float(d_in.max())))] = 1
    tooth = (inst > 0).astype(np.uint8)
    d_out = ndimage.distance_transform_edt(tooth == 0)
    d_in = ndimage.distance_transform_edt(tooth == 1)
    band = ((tooth == 1) & (d_in <= cfg.band_px)) | ((tooth == 0) & (d_out <= cfg.band_px + 0.5))
    band |= anytooth & (tooth == 0)  # removed gap / rim pixels
    weight = np.where(band, cfg.rho, 1.0).astype(np.float32)
    weight[fdi == -2] = 0.0
    return {"instances": inst, "tooth": tooth, "core": core, "weight": weight}


@dataclass
class Arrays:
    """Training arrays at one resolution.

    Attributes
    ----------
    image : (N, 1, h, w) float32
    targets : (N, 3, h, w) float32  (tooth, core, weight)
    instances : (N, h, w) int16  FDI of the shrunk teeth
    fill : (N,) float32
    names, patients : list of str
    """

    image: np.ndarray
    targets: np.ndarray
    instances: np.ndarray
    fill: np.ndarray
    names: list[str]
    patients: list[str]


def load_arrays(paths: list[Path], scale: int = 2, cfg: TargetConfig | None = None) -> Arrays:
    """Load cache files and build targets at ``256/scale × 1024/scale``."""
    if not paths:
        raise DatasetError("no cached scans to load")
    cfg = cfg or TargetConfig.for_scale(scale)
    imgs, tgs, insts, fills, names, pats = [], [], [], [], [], []
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            img = downsample_image(z["image"], scale)
            fdi = downsample_labels(z["fdi"], scale)
            t = make_targets(fdi, cfg)
            imgs.append(img[None])
            tgs.append(np.stack([t["tooth"], t["core"], t["weight"]]).astype(np.float32))
            insts.append(t["instances"])
            fills.append(float(z["fill"]))
            names.append(str(z["name"]))
            pats.append(str(z["patient"]))
    return Arrays(
        np.stack(imgs).astype(np.float32),
        np.stack(tgs),
        np.stack(insts),
        np.asarray(fills, np.float32),
        names,
        pats,
    )
