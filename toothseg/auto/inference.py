"""Image segmentation: the ONNX U-Net, the oracle mask, and mask post-processing.

The model contract is in ``docs/ARCHITECTURE.md``: input ``image`` ``(N, 1, h, w)``
float32, output ``logits`` ``(N, C, h, w)``; the metadata is checked at load by
:func:`toothseg.auto.decode.check_metadata` and the logits are turned into instances by
:func:`toothseg.auto.decode.decode_logits`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from toothseg.errors import ModelError
from toothseg.geometry.topology import face_areas

__all__ = [
    "OnnxSegmenter",
    "default_model_path",
    "file_sha256",
    "mask_to_instances",
    "oracle_instances",
    "pixel_areas",
    "remove_small_islands",
    "shrink_instances",
]


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def default_model_path() -> Path | None:
    """The ONNX model shipped with the installed package, or ``None`` if absent."""
    try:
        import toothseg_models
    except ImportError:
        return None
    path = Path(getattr(toothseg_models, "MODEL_PATH", ""))
    return path if path.is_file() else None


@dataclass
class OnnxSegmenter:
    """A U-Net loaded into onnxruntime, checked at load time.

    Parameters
    ----------
    path : str or Path
        The ``.onnx`` file.
    threads : int
        onnxruntime intra-op thread count.
    expected_sha256 : str, optional
        When given, the file's sha256 must match.
    flip_tta : bool
        Average the logits of the image and of the image flipped along the arch (its
        width axis), flipped back: test-time augmentation with the flip the model was
        trained with. One batch of two, so about twice the model's time.
    min_mean_prob : float
        Tooth instances whose mean tooth probability is below this are dropped
        (:func:`toothseg.auto.decode.drop_unsure`); 0 keeps every one.

    Raises
    ------
    ModelError
        Missing, corrupt or foreign file (wrong inputs/outputs), or checksum mismatch.
    """

    path: Path
    threads: int = 2
    expected_sha256: str | None = None
    flip_tta: bool = False
    min_mean_prob: float = 0.0
    sha256: str = field(init=False, default="")
    name: str = field(init=False, default="")
    input_shape: tuple[int, int] = field(init=False, default=(256, 1024))
    outputs: str = field(init=False, default="background,tooth")

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.is_file():
            raise ModelError(f"model file not found: {self.path}")
        self.sha256 = file_sha256(self.path)
        if self.expected_sha256 and self.expected_sha256.lower() != self.sha256:
            raise ModelError(
                f"model {self.path.name} has sha256 {self.sha256[:12]}…, "
                f"expected {self.expected_sha256[:12]}…"
            )
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(self.threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception zoo
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"cannot load ONNX model {self.path.name}: {first}") from None
        inputs = self._session.get_inputs()
        outs = self._session.get_outputs()
        if len(inputs) != 1 or inputs[0].name != "image" or len(inputs[0].shape) != 4:
            raise ModelError(
                f"{self.path.name} is not a ToothSeg model: expected one 4-D input named 'image'"
            )
        if not outs or outs[0].name != "logits":
            raise ModelError(f"{self.path.name} is not a ToothSeg model: no 'logits' output")
        from toothseg.auto.decode import check_metadata

        meta = check_metadata(
            dict(self._session.get_modelmeta().custom_metadata_map), self.path.name
        )
        self.input_shape = (int(meta["input_height"]), int(meta["input_width"]))
        self.outputs = meta["outputs"]
        self.name = meta.get("name", self.path.stem)
        self.metadata = dict(meta)

    def logits(self, image: np.ndarray) -> np.ndarray:
        """Raw model output at the model's resolution.

        Parameters
        ----------
        image : (H, W) float32
            Contrast-normalised geometry image at any resolution.

        Returns
        -------
        (C, h, w) float32
        """
        image = np.asarray(image, dtype=np.float32)
        if image.ndim != 2:
            raise ValueError(f"image must be 2-D, got shape {image.shape}")
        x = _resize(image, self.input_shape, order=1)[None, None].astype(np.float32)
        if not self.flip_tta:
            return np.asarray(self._session.run(["logits"], {"image": x})[0][0], dtype=np.float32)
        both = np.concatenate([x, x[..., ::-1]], axis=0)
        out = self._session.run(["logits"], {"image": both})[0]
        return np.asarray(0.5 * (out[0] + out[1][..., ::-1]), dtype=np.float32)

    def predict(self, image: np.ndarray, pixel_area: np.ndarray | None = None) -> np.ndarray:
        """Tooth instances at the resolution of ``image``.

        Parameters
        ----------
        image : (H, W) float32
        pixel_area : (H, W) float, optional
            Area per pixel (:func:`pixel_areas`); islands are then measured in mm².

        Returns
        -------
        (H, W) int32
            0 background, 1..k teeth, islands removed (paper 000 §4.1).
        """
        from toothseg.auto.decode import decode_logits

        image = np.asarray(image, dtype=np.float32)
        logits = self.logits(image)
        # decode_logits upsamples the probabilities to the image and splits teeth
        # (core-seeded watershed); islands are removed here, by area
        inst = decode_logits(
            logits,
            outputs=self.outputs,
            out_shape=image.shape,
            min_fraction=0,
            min_mean_prob=self.min_mean_prob,
        )
        if pixel_area is None:
            return remove_small_islands(np.asarray(inst, np.int32))
        return remove_small_islands(
            np.asarray(inst, np.int32), fraction=AREA_ISLAND_FRACTION, weights=pixel_area
        )


def _resize(a: np.ndarray, shape: tuple[int, int], order: int) -> np.ndarray:
    """Resize a 2-D array to ``shape`` (nearest for ``order=0``, bilinear for 1)."""
    if tuple(a.shape) == tuple(shape):
        return a
    zoom = (shape[0] / a.shape[0], shape[1] / a.shape[1])
    result: np.ndarray = ndimage.zoom(a, zoom, order=order, mode="nearest", grid_mode=True)
    return result


def mask_to_instances(prob: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Connected components (4-connected) of ``prob > threshold``.

    Parameters
    ----------
    prob : (H, W) float
        Tooth probability.

    Returns
    -------
    (H, W) int32
        0 background, 1..k components.
    """
    lab, _ = ndimage.label(np.asarray(prob) > threshold)
    result: np.ndarray = lab.astype(np.int32)
    return result


#: island threshold when regions are measured in mm² (see :func:`remove_small_islands`):
#: a lower incisor next to a repaired handle kept only ~5 % of the mean tooth area
#: after shrinking (015_L), while model noise islands are a few pixels of flat gum
AREA_ISLAND_FRACTION = 0.03


def pixel_areas(pix2face: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Surface area (mm²) each pixel stands for: its face's area shared by the face's pixels.

    The harmonic map shrinks some teeth (lower incisors, teeth next to a repaired
    hole) far more than others, so pixel counts are a poor measure of size; the
    sum of these weights over a mask region is the mesh area it covers.

    Parameters
    ----------
    pix2face : (H, W) int64
        Face per pixel, -1 where none.
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    (H, W) float64
    """
    area = face_areas(vertices, faces)
    valid = pix2face >= 0
    pf = pix2face[valid]
    count = np.bincount(pf, minlength=len(area))
    out = np.zeros(pix2face.shape)
    out[valid] = area[pf] / count[pf]
    return out


def remove_small_islands(
    instances: np.ndarray,
    fraction: float = 0.1,
    top: int = 16,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Drop mask islands smaller than ``fraction`` × the mean area of the ``top`` largest.

    Paper 000 §4.1: a jaw has at most 16 teeth; regions smaller than a tenth of the
    mean area of the 16 largest are noise.  Components are relabelled 1..k in
    order of their first pixel (row-major).

    Parameters
    ----------
    instances : (H, W) int
        0 background, positive ids for teeth (an id may have several components).
    fraction, top : float, int
    weights : (H, W) float, optional
        Area of each pixel (see :func:`pixel_areas`); the paper counts pixels, which
        removes real but strongly shrunk teeth (a lower incisor can cover 20× fewer
        pixels than a molar), so the pipeline measures regions in mm² instead.

    Returns
    -------
    (H, W) int32
    """
    instances = np.asarray(instances)
    if instances.ndim != 2:
        raise ValueError(f"instances must be 2-D, got shape {instances.shape}")
    if weights is not None and np.shape(weights) != instances.shape:
        raise ValueError(f"weights must have shape {instances.shape}, got {np.shape(weights)}")
    out = np.zeros(instances.shape, np.int32)
    # Split every id into its 4-connected components, so a stray blob with the
    # id of a real tooth is treated as an island too.
    comp = np.zeros(instances.shape, np.int64)
    offset = 0
    comp_owner = [0]
    for tid in np.unique(instances[instances > 0]):
        lab, n = ndimage.label(instances == tid)
        sel = lab > 0
        comp[sel] = lab[sel] + offset
        comp_owner.extend([int(tid)] * n)
        offset += n
    if offset == 0:
        return out
    w = None if weights is None else np.asarray(weights, np.float64).ravel()
    areas = np.bincount(comp.ravel(), weights=w, minlength=offset + 1)[1:]
    largest = np.sort(areas)[::-1][:top]
    keep = areas >= fraction * largest.mean()
    owner = np.asarray(comp_owner)
    keep_ids = np.flatnonzero(keep) + 1
    # relabel the kept components' owning ids consecutively 1..k
    kept_owner = owner[keep_ids]
    uniq = np.unique(kept_owner)
    new_id = np.zeros(offset + 1, np.int32)
    new_id[keep_ids] = np.searchsorted(uniq, kept_owner) + 1
    out = new_id[comp]
    return out.astype(np.int32)


def shrink_instances(instances: np.ndarray, px: int = 2) -> np.ndarray:
    """Shrink every tooth mask away from the background and from its neighbours.

    A pixel stays tooth ``i`` only if every pixel within ``px`` (square
    neighbourhood) is tooth ``i`` too, so two shrunk teeth are at least
    ``2·px`` apart and never touch.  Used both for training targets and for
    the oracle mask, so the two cannot drift.

    Parameters
    ----------
    instances : (H, W) int
        0 background, 1..k teeth.
    px : int
        Shrink radius in pixels (0 keeps the masks as they are).

    Returns
    -------
    (H, W) int32
    """
    instances = np.asarray(instances).astype(np.int32)
    if px <= 0:
        return instances
    size = 2 * px + 1
    lo = ndimage.minimum_filter(instances, size=size, mode="nearest")
    hi = ndimage.maximum_filter(instances, size=size, mode="nearest")
    return np.where((lo == hi) & (instances > 0), instances, 0).astype(np.int32)


def oracle_instances(
    face_instances: np.ndarray,
    pix2face: np.ndarray,
    shrink_px: int = 2,
    pixel_area: np.ndarray | None = None,
) -> np.ndarray:
    """Render known per-face instances into the image and shrink them.

    Parameters
    ----------
    face_instances : (l,) int
        Instance id of every face of the working mesh (0 = gum).
    pix2face : (H, W) int64
        Face index per pixel, ``-1`` where no face.
    shrink_px : int
        See :func:`shrink_instances`.
    pixel_area : (H, W) float, optional
        See :func:`remove_small_islands`.

    Returns
    -------
    (H, W) int32
    """
    face_instances = np.asarray(face_instances)
    img = np.where(pix2face >= 0, face_instances[np.clip(pix2face, 0, None)], 0)
    shrunk = shrink_instances(img, shrink_px)
    if pixel_area is None:
        return remove_small_islands(shrunk)
    return remove_small_islands(shrunk, fraction=AREA_ISLAND_FRACTION, weights=pixel_area)
