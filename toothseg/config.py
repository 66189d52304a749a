"""Settings of the segmentation pipeline (environment prefix ``TOOTHSEG_``).

The service's settings class subclasses :class:`PipelineSettings`, so one
pydantic-settings class configures a whole process.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from toothseg.auto import proxy as _px

#: default of ``PipelineSettings.min_tooth_confidence`` (toothseg.auto.decode.drop_unsure)
MIN_TOOTH_CONFIDENCE = 0.8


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
    min_tooth_confidence: float = Field(
        default=MIN_TOOTH_CONFIDENCE,
        ge=0,
        le=1,
        description="A tooth found by the U-Net whose mean tooth probability is below this is "
        "dropped as gum (the unsure blobs at the arch ends; real teeth are 0.93 or "
        "more). 0 keeps all.",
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
    proxy: bool = Field(
        default=True,
        description="Segment scans finer than the training scans on a decimated proxy at the "
        "training scale, then cut the boundaries again at full resolution (toothseg.auto.proxy).",
    )
    proxy_trigger_mm: float = Field(
        default=_px.PROXY_TRIGGER_MM,
        gt=0,
        description="Scans whose median edge is below this (mm) use the proxy.",
    )
    proxy_edge_mm: float = Field(
        default=_px.PROXY_EDGE_MM,
        gt=0,
        description="Median edge of the proxy (mm); the training scans' scale.",
    )
    proxy_smooth_mm: float = Field(
        default=_px.PROXY_SMOOTH_MM,
        ge=0,
        description="Relief finer than this (mm) is smoothed away before a fine scan is "
        "decimated to its proxy (anti-aliasing; 0 = off, the default; see "
        "toothseg.auto.proxy.PROXY_SMOOTH_MM for what 0.4 measured).",
    )
    crease_scale_mm: float = Field(
        default=_px.CREASE_SCALE_MM,
        gt=0,
        description="Gaussian radius (mm) of the curvature averaging for the full-resolution cut.",
    )
    full_band_mm: float = Field(
        default=_px.FULL_BAND_MM, gt=0, description="Outward band of the full-resolution cut (mm)."
    )
    full_inward_mm: float = Field(
        default=_px.FULL_INWARD_MM,
        ge=0,
        description="How far the full-resolution cut may move into a tooth (mm).",
    )
