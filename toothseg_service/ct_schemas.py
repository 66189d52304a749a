"""Pydantic models of ``/v1/ct`` (CT volume in, one closed mesh per tooth out): the form
fields of the upload, the result summary on the job and the JSON result document."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from toothseg_service.schemas import _JOB_EXAMPLE

CT_JAWS = ("both", "upper", "lower")


class CTParams(BaseModel):
    """The optional form fields of ``POST /v1/ct`` besides ``file`` and ``callback_url`` (what
    ``toothseg ct --jaw --threshold`` takes)."""

    model_config = ConfigDict(extra="forbid")
    jaw: Literal["both", "upper", "lower"] = Field(
        default="both", description="Which teeth to return: both jaws, upper or lower."
    )
    threshold_hu: float | None = Field(
        default=None,
        ge=-1000.0,
        le=4000.0,
        allow_inf_nan=False,
        description="Tooth threshold in HU (default: chosen from the volume's histogram).",
    )


class CTTooth(BaseModel):
    """One tooth of the JSON result (world RAS+ mm)."""

    model_config = ConfigDict(extra="allow")
    fdi: int
    volume_mm3: float
    root_length_mm: float
    crown_height_mm: float
    apex: list[float] = Field(description="Root apex, RAS+ mm.")
    axis_origin: list[float] = Field(description="Crown-root junction on the long axis, RAS+ mm.")
    axis_direction: list[float] = Field(description="Unit long axis, apex -> crown.")
    watertight: bool


class CTResultDocument(BaseModel):
    """``GET /v1/ct/{id}/result?format=json``: the document ``toothseg ct --json`` writes."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "examples": [
                {
                    "frame": "RAS",
                    "units": "mm",
                    "jaw": "both",
                    "threshold_hu": 1612.5,
                    "spacing": [0.3, 0.3, 0.3],
                    "shape": [400, 400, 300],
                    "teeth": [
                        {
                            "fdi": 31,
                            "volume_mm3": 212.4,
                            "root_length_mm": 12.8,
                            "crown_height_mm": 9.1,
                            "apex": [1.2, 40.3, -30.5],
                            "axis_origin": [1.0, 41.0, -17.7],
                            "axis_direction": [0.0, 0.05, 0.9987],
                            "watertight": True,
                        }
                    ],
                    "timings_ms": {"load": 310.2, "meshes": 5120.4, "total": 9800.1},
                }
            ]
        },
    )
    frame: Literal["RAS"] = Field(description="Every coordinate is RAS+ millimetres.")
    threshold_hu: float = Field(description="The tooth threshold used (HU).")
    spacing: list[float] = Field(description="Voxel size along i, j, k (mm).")
    teeth: list[CTTooth]
    timings_ms: dict[str, float]


_CT_EXAMPLE: dict[str, Any] = {
    **_JOB_EXAMPLE,
    "kind": "ct",
    "jaw": "both",
    "threshold_hu": None,
    "input": {
        "filename": "cbct.nii.gz",
        "format": "nifti",
        "bytes": 41234567,
        "sha256": "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08",
        "n_vertices": None,
        "n_faces": None,
        "shape": [400, 400, 300],
        "n_voxels": 48000000,
    },
    "result": {
        "jaw": "both",
        "n_teeth": 28,
        "fdi": [11, 12, 13, 14, 15, 16, 17, 21, 22, 23, 24, 25, 26, 27],
        "threshold_hu": 1612.5,
        "spacing": [0.3, 0.3, 0.3],
        "frame": "RAS",
        "watertight": True,
        "version": "0.1.0",
        "files": {
            "json": {"bytes": 14234, "sha256": "5e88..."},
            "glb": {"bytes": 9402112, "sha256": "c3ab..."},
        },
    },
    "repairs": [],
    "timings_ms": {"load": 310.2, "separate": 2400.3, "meshes": 5120.4, "total": 9800.1},
    "links": {
        "self": "/v1/ct/18f0b6ad6958a3fb0331592b",
        "job": "/v1/jobs/18f0b6ad6958a3fb0331592b",
        "result_json": "/v1/ct/18f0b6ad6958a3fb0331592b/result?format=json",
        "result_glb": "/v1/ct/18f0b6ad6958a3fb0331592b/result?format=glb",
    },
}
