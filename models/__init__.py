"""The shipped ToothSeg U-Net and FDI classifier (installed as the package ``toothseg_models``).

``MODEL_PATH`` is the ONNX file ``toothseg_unet.onnx`` inside the installed package
(see ``MODEL_CARD.md`` beside it for the training data, recipe and metrics).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

MODEL_NAME = "toothseg_unet.onnx"


def _model_path() -> Path:
    try:
        return Path(str(files(__name__).joinpath(MODEL_NAME)))
    except (ModuleNotFoundError, TypeError):  # imported as a plain folder
        return Path(__file__).resolve().parent / MODEL_NAME


MODEL_PATH: Path = _model_path()
CARD_PATH: Path = MODEL_PATH.with_name("MODEL_CARD.md")
#: the tooth-identity classifier of toothseg.fdi_model (numpy weights, see MODEL_CARD.md)
FDI_MODEL_PATH: Path = MODEL_PATH.with_name("toothseg_fdi.npz")

__all__ = ["CARD_PATH", "FDI_MODEL_PATH", "MODEL_NAME", "MODEL_PATH"]
