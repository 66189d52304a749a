"""Decode the U-Net's logits into tooth instances (pure numpy / scipy / scikit-image).

This module is the single definition of what the shipped model's output channels
mean, shared by inference (``toothseg.auto.inference``) and training (validation
metrics in ``toothseg.training``).  It never imports torch.

Output channels (ONNX output ``logits``, ``(N, C, H, W) float32``)
-----------------------------------------------------------------
* ``C == 2`` (``outputs = "background,tooth"``): ``softmax(logits[:, 0:2])[:, 1]``
  is the tooth probability.  Instances are the 4-connected components of
  ``prob > threshold``.
* ``C == 3`` (``outputs = "background,tooth,core"``): channels 0–1 as above
  (softmax over those two only); channel 2 is an independent logit whose sigmoid is
  the probability that a pixel lies in the *core* of a tooth (the part of the
  shrunk tooth mask farther than 40 % of that tooth's inradius from its border).
  Cores of adjacent teeth are far apart, so they seed a watershed that splits tooth
  masks wherever two teeth were falsely connected.  A tooth component with no core
  keeps its connected-component label, so no tooth is ever dropped by the seeds.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from toothseg.errors import ModelError

#: channel descriptions understood by :func:`decode_logits`
KNOWN_OUTPUTS = ("background,tooth", "background,tooth,core")
#: ``model_format`` metadata value of models exported by :mod:`toothseg.training.export`
MODEL_FORMAT = "toothseg-unet-v1"
#: metadata keys every toothseg model must carry
REQUIRED_METADATA = ("producer", "model_format", "input_height", "input_width", "outputs")


def check_metadata(meta: dict[str, str], source: str = "model") -> dict[str, str]:
    """Validate the ``metadata_props`` of a toothseg ONNX model.

    Parameters
    ----------
    meta : dict of str to str
        ``InferenceSession.get_modelmeta().custom_metadata_map``.
    source : str
        Name used in error messages (e.g. the file path).

    Returns
    -------
    dict
        ``meta`` unchanged.

    Raises
    ------
    ModelError
        A key is missing, the producer / format is foreign, the resolution is not
        positive integers or ``outputs`` is not one of :data:`KNOWN_OUTPUTS`.
    """
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise ModelError(f"{source} is not a toothseg model: metadata lacks {missing}")
    if meta["producer"] != "toothseg" or meta["model_format"] != MODEL_FORMAT:
        raise ModelError(
            f"{source} is a foreign model (producer={meta['producer']!r}, "
            f"model_format={meta['model_format']!r}; expected 'toothseg', {MODEL_FORMAT!r})"
        )
    try:
        h, w = int(meta["input_height"]), int(meta["input_width"])
    except ValueError as exc:
        raise ModelError(f"{source}: input_height/input_width are not integers") from exc
    if h <= 0 or w <= 0:
        raise ModelError(f"{source}: bad input resolution {h}x{w}")
    if meta["outputs"] not in KNOWN_OUTPUTS:
        raise ModelError(
            f"{source}: unknown outputs {meta['outputs']!r}; expected one of {KNOWN_OUTPUTS}"
        )
    return meta


def softmax2(logits: np.ndarray) -> np.ndarray:
    """Tooth probability from the first two channels.

    Parameters
    ----------
    logits : (C, H, W) float32, C >= 2

    Returns
    -------
    prob : (H, W) float32
        ``softmax(logits[0:2])[1]`` = ``sigmoid(logits[1] - logits[0])``.
    """
    d = np.clip(logits[1].astype(np.float32) - logits[0].astype(np.float32), -60.0, 60.0)
    result: np.ndarray = (1.0 / (1.0 + np.exp(-d))).astype(np.float32)
    return result


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically safe logistic function, float32."""
    x = np.clip(x.astype(np.float32), -60.0, 60.0)
    result: np.ndarray = (1.0 / (1.0 + np.exp(-x))).astype(np.float32)
    return result


def _relabel_sequential(lab: np.ndarray) -> np.ndarray:
    ids = np.unique(lab)
    ids = ids[ids > 0]
    lut = np.zeros(int(lab.max()) + 1 if lab.size else 1, np.int32)
    lut[ids] = np.arange(1, ids.size + 1, dtype=np.int32)
    result: np.ndarray = lut[lab]
    return result


def remove_small(instances: np.ndarray, fraction: float = 0.1, max_teeth: int = 16) -> np.ndarray:
    """Drop instances smaller than ``fraction`` × mean area of the ``max_teeth`` largest.

    Paper 000 §4.1 island removal.

    Parameters
    ----------
    instances : (H, W) int32, 0 = background
    fraction : float
    max_teeth : int

    Returns
    -------
    (H, W) int32, relabelled 1..k in order of first appearance (row-major).
    """
    if instances.max() <= 0:
        return instances.astype(np.int32)
    areas = np.bincount(instances.ravel())
    areas[0] = 0
    top = np.sort(areas[areas > 0])[::-1][:max_teeth]
    thr = fraction * float(top.mean())
    keep = areas >= thr
    keep[0] = False
    out = np.where(keep[instances], instances, 0).astype(np.int32)
    return _relabel_sequential(out)


def decode_probs(
    tooth_prob: np.ndarray,
    core_prob: np.ndarray | None = None,
    threshold: float = 0.5,
    core_threshold: float = 0.5,
    min_fraction: float = 0.1,
    min_mean_prob: float = 0.0,
) -> np.ndarray:
    """Instances from tooth (and optionally core) probabilities.

    Parameters
    ----------
    tooth_prob : (H, W) float32 in [0, 1]
    core_prob : (H, W) float32 in [0, 1] or None
        None gives plain connected components of the thresholded tooth mask.
    threshold, core_threshold : float
    min_fraction : float
        Island removal threshold (see :func:`remove_small`); 0 disables it.
    min_mean_prob : float
        Instances whose mean tooth probability is below this are dropped (see
        :func:`drop_unsure`); 0 disables it.

    Returns
    -------
    instances : (H, W) int32
        0 = background, 1..k teeth (4-connectivity), numbered by first appearance.
    """
    if tooth_prob.ndim != 2:
        raise ModelError(f"tooth probability must be 2-D (H, W), got shape {tooth_prob.shape}")
    mask = tooth_prob > threshold
    comp: np.ndarray
    comp, n = ndimage.label(mask)
    if core_prob is not None and n > 0:
        from skimage.segmentation import watershed

        if core_prob.shape != tooth_prob.shape:
            raise ModelError(f"core shape {core_prob.shape} != tooth shape {tooth_prob.shape}")
        seeds, ns = ndimage.label(mask & (core_prob > core_threshold))
        if ns > 0:
            # drop seeds that are tiny specks (< 5 px) so noise cannot split a tooth
            sizes = np.bincount(seeds.ravel())
            small = sizes < 5
            small[0] = False
            seeds[small[seeds]] = 0
            ws = watershed(-tooth_prob, markers=seeds, mask=mask)
            # components without any seed keep their own label
            unseeded = mask & (ws == 0)
            out = ws.astype(np.int64)
            out[unseeded] = comp[unseeded].astype(np.int64) + int(ws.max())
            comp = _relabel_sequential(out.astype(np.int32))
    comp = comp.astype(np.int32)
    if min_mean_prob > 0:
        comp = drop_unsure(comp, tooth_prob, min_mean_prob)
    if min_fraction > 0:
        comp = remove_small(comp, min_fraction)
    return comp


def drop_unsure(instances: np.ndarray, tooth_prob: np.ndarray, min_mean_prob: float) -> np.ndarray:
    """Drop instances whose mean tooth probability is below ``min_mean_prob``.

    A real tooth is a plateau of near-certain pixels (mean tooth probability 0.93 or
    more on held-out scans at any resolution); the blobs the model leaves in the
    squeezed gum at the arch ends of the map (paper 000, Eq. 2) just cross the 0.5
    threshold (mean 0.6-0.75) and come back as a spurious third molar or as a strip
    grown onto the last molar.

    Parameters
    ----------
    instances : (H, W) int, 0 = background
    tooth_prob : (H, W) float in [0, 1]
    min_mean_prob : float

    Returns
    -------
    (H, W) int32
        Relabelled 1..k in order of first appearance.
    """
    inst = np.asarray(instances)
    if inst.shape != tooth_prob.shape:
        raise ValueError(
            f"instances {inst.shape} and tooth_prob {tooth_prob.shape} differ in shape"
        )
    if inst.max() <= 0:
        return inst.astype(np.int32)
    n = int(inst.max()) + 1
    count = np.bincount(inst.ravel(), minlength=n)
    total = np.bincount(inst.ravel(), weights=tooth_prob.ravel().astype(np.float64), minlength=n)
    mean = np.divide(total, count, out=np.zeros(n), where=count > 0)
    keep = mean >= min_mean_prob
    keep[0] = False
    return _relabel_sequential(np.where(keep[inst], inst, 0).astype(np.int32))


def decode_logits(
    logits: np.ndarray,
    outputs: str = "background,tooth,core",
    out_shape: tuple[int, int] | None = None,
    threshold: float = 0.5,
    min_fraction: float = 0.1,
    min_mean_prob: float = 0.0,
) -> np.ndarray:
    """Instances from one image's logits.

    Parameters
    ----------
    logits : (C, H, W) or (1, C, H, W) float32
        The ONNX output ``logits``.
    outputs : str
        The model's ``outputs`` metadata (one of :data:`KNOWN_OUTPUTS`).
    out_shape : (int, int) or None
        If given and different from ``(H, W)``, probabilities are bilinearly resized
        to it before thresholding (e.g. to the 256×1024 geometry image).
    threshold : float
    min_fraction, min_mean_prob : float
        See :func:`decode_probs`.

    Returns
    -------
    instances : (H', W') int32, 0 = background.
    """
    lg = np.asarray(logits)
    if lg.ndim == 4:
        if lg.shape[0] != 1:
            raise ModelError(f"decode_logits takes one image, got batch of {lg.shape[0]}")
        lg = lg[0]
    if lg.ndim != 3:
        raise ModelError(f"logits must be (C, H, W), got shape {lg.shape}")
    names = outputs.split(",")
    if outputs not in KNOWN_OUTPUTS or lg.shape[0] != len(names):
        raise ModelError(
            f"unknown model outputs {outputs!r} with {lg.shape[0]} channels; "
            f"expected one of {KNOWN_OUTPUTS}"
        )
    tooth = softmax2(lg)
    core = sigmoid(lg[2]) if len(names) == 3 else None
    if out_shape is not None and tuple(out_shape) != tooth.shape:
        zoom = (out_shape[0] / tooth.shape[0], out_shape[1] / tooth.shape[1])
        tooth = np.clip(ndimage.zoom(tooth, zoom, order=1, grid_mode=True, mode="nearest"), 0, 1)
        if core is not None:
            core = np.clip(ndimage.zoom(core, zoom, order=1, grid_mode=True, mode="nearest"), 0, 1)
    return decode_probs(
        tooth, core, threshold=threshold, min_fraction=min_fraction, min_mean_prob=min_mean_prob
    )
