"""Settings of the segmentation pipeline (environment prefix ``TOOTHSEG_``).

The service's settings class subclasses :class:`PipelineSettings`, so one
pydantic-settings class configures a whole process.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class PipelineSettings(BaseSettings):
    """Knobs of :func:`toothseg.segment`.

    Every field can be set from the environment, e.g. ``TOOTHSEG_ONNX_THREADS=4``.
    """

    model_config = SettingsConfigDict(env_prefix="TOOTHSEG_", extra="ignore")

    model_path: Path | None = Field(
        default=None, description="ONNX model file; default: the model shipped in the package."
    )
    model_sha256: str | None = Field(
        default=None, description="Expected sha256 of the model file; checked at load when set."
    )
    onnx_threads: int = Field(default=2, ge=1, le=256, description="onnxruntime intra-op threads.")
    flip_tta: bool = Field(
        default=False,
        description="Average the U-Net's logits with those of the image flipped along the arch "
        "(test-time augmentation: +0.06 pp pixel accuracy held out, ~80 ms more per scan).",
    )
    max_faces: int = Field(default=2_000_000, ge=1, description="Larger scans are rejected.")
    image_height: int = Field(default=256, ge=16, description="Geometry image height (pixels).")
    image_width: int = Field(default=1024, ge=64, description="Geometry image width (pixels).")
    capacity: Literal["curvature", "fcc"] = Field(
        default="curvature",
        description="Max-flow capacity: paper 000 Eq. 12-13 ('curvature') or FCC Eq. 10-11.",
    )
    refine: bool = Field(default=True, description="Run the max-flow boundary refinement.")
    trim: bool = Field(default=True, description="Trim palate / tongue flaps before mapping.")
