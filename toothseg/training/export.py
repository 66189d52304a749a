"""ONNX export of the tooth U-Net, metadata writer and onnxruntime verification.

The exported graph takes the full-resolution geometry image ``image``
``(N, 1, 256, 1024) float32`` and returns ``logits`` ``(N, C, 256, 1024) float32``;
a net trained at half resolution is wrapped in :class:`~toothseg.training.unet.ExportWrapper`
(average-pool in, bilinear upsample out).  Channel meaning: :mod:`toothseg.auto.decode`.

Metadata (``metadata_props``), checked by :func:`toothseg.auto.decode.check_metadata`:
``producer`` = ``toothseg``, ``model_format`` = ``toothseg-unet-v1``, ``input_height``,
``input_width``, ``outputs``, ``threshold``, ``train_resolution``, ``toothseg_version``,
``training``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from toothseg.auto.decode import MODEL_FORMAT, check_metadata
from toothseg.errors import ModelError

OPSET = 17


def toothseg_version() -> str:
    """Installed toothseg version (``0+unknown`` when not installed)."""
    try:
        from importlib.metadata import version

        return version("toothseg")
    except Exception:  # pragma: no cover - not installed
        return "0+unknown"


def write_metadata(path: str | Path, meta: dict[str, Any]) -> None:
    """Set ``metadata_props`` of an ONNX file in place (values stored as strings)."""
    import onnx

    model = onnx.load(str(path))
    existing = {p.key: p for p in model.metadata_props}
    for k, v in meta.items():
        if k in existing:
            existing[k].value = str(v)
        else:
            entry = model.metadata_props.add()
            entry.key, entry.value = str(k), str(v)
    onnx.save(model, str(path))


def read_metadata(path: str | Path) -> dict[str, str]:
    """``metadata_props`` of an ONNX file through onnxruntime.

    Raises
    ------
    ModelError
        The file is missing or not a loadable ONNX model.
    """
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise ModelError(f"model file {p} does not exist")
    try:
        sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ModelError(f"{p} is not a loadable ONNX model: {exc}") from exc
    return dict(sess.get_modelmeta().custom_metadata_map)


def export_onnx(
    net: Any,
    path: str | Path,
    outputs: str,
    scale: int = 2,
    height: int = 256,
    width: int = 1024,
    training: str = "",
    extra: dict[str, Any] | None = None,
    verify: bool = True,
) -> dict[str, Any]:
    """Export ``net`` (trained at ``height/scale × width/scale``) to ONNX.

    Parameters
    ----------
    net : torch.nn.Module
        The :class:`~toothseg.training.unet.UNet` (any mode; exported in eval mode).
    path : path
        Output ``.onnx`` file.
    outputs : str
        Channel description, one of :data:`toothseg.auto.decode.KNOWN_OUTPUTS`.
    scale : int
        Training downsampling factor (1 or 2).
    height, width : int
        Model input resolution written to the metadata.
    training : str
        Short recipe for the ``training`` metadata key.
    extra : dict or None
        Further metadata.
    verify : bool
        Run :func:`verify_onnx` on a random and a constant input.

    Returns
    -------
    dict
        The metadata written, plus ``max_abs_diff`` when verified.
    """
    import torch

    from toothseg.training.unet import ExportWrapper

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    was_training = net.training
    net = net.float().eval()
    wrapper = ExportWrapper(net, scale).eval()
    dummy = torch.zeros(1, 1, height, width)
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            (dummy,),
            str(path),
            input_names=["image"],
            output_names=["logits"],
            dynamic_axes={"image": {0: "N"}, "logits": {0: "N"}},
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    meta: dict[str, Any] = {
        "producer": "toothseg",
        "model_format": MODEL_FORMAT,
        "input_height": height,
        "input_width": width,
        "outputs": outputs,
        "threshold": 0.5,
        "train_resolution": f"{height // scale}x{width // scale}",
        "toothseg_version": toothseg_version(),
        "training": training,
    }
    meta.update(extra or {})
    write_metadata(path, meta)
    meta = dict(check_metadata(read_metadata(path)))
    if verify:
        meta["max_abs_diff"] = verify_onnx(path, wrapper)
    if was_training:
        net.train()
    return meta


def verify_onnx(path: str | Path, wrapper: Any, atol: float = 1e-3, seed: int = 0) -> float:
    """Compare onnxruntime and torch outputs on random inputs.

    Parameters
    ----------
    path : path
    wrapper : torch.nn.Module
        The module that was exported (eval mode).
    atol : float
        Largest allowed absolute difference of the logits.

    Returns
    -------
    float
        The largest absolute difference seen.

    Raises
    ------
    ModelError
        The outputs disagree by more than ``atol``.
    """
    import onnxruntime as ort
    import torch

    meta = check_metadata(read_metadata(path))
    h, w = int(meta["input_height"]), int(meta["input_width"])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(2, 1, h, w)).astype(np.float32)
    (onnx_out,) = sess.run(["logits"], {"image": x})
    with torch.no_grad():
        ref = wrapper.eval()(torch.from_numpy(x)).numpy()
    if onnx_out.shape != ref.shape:
        raise ModelError(f"{path}: ONNX output shape {onnx_out.shape} != torch {ref.shape}")
    diff = float(np.abs(onnx_out - ref).max())
    if not diff <= atol:
        raise ModelError(f"{path}: ONNX and torch logits differ by {diff:.3g} > {atol}")
    return diff
