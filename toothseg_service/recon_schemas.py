"""Pydantic models of ``/v1/reconstructions`` (a CT volume and an optical scan in, complete
teeth out, issue 14): the form fields of the upload, the optical input and result summaries
on the job and the JSON result document."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from toothseg_service.schemas import _JOB_EXAMPLE, Registration

RECONSTRUCTION_JAWS = ("upper", "lower")


class ReconstructionParams(BaseModel):
    """The optional form fields of ``POST /v1/reconstructions`` besides the files,
    ``formats`` and ``callback_url`` (what ``toothseg reconstruct --jaw --landmarks`` takes)."""

    model_config = ConfigDict(extra="forbid")
    jaw: Literal["upper", "lower"] | None = Field(
        default=None,
        description="The scanned jaw (default: the CT jaw that fits the optical scan better).",
    )
    segmentation_job: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="Id of a succeeded segmentation job of the same API key whose scan is the "
        "optical scan (instead of the `optical` part).",
    )
    landmarks: list[dict[str, list[float]]] | None = Field(
        default=None,
        description="At least 3 CT/optical point pairs for the registration's start.",
    )


class ReconstructionTooth(BaseModel):
    """One complete tooth of the JSON result (optical frame, mm)."""

    model_config = ConfigDict(extra="allow")
    fdi: int
    root_length_mm: float
    crown_height_mm: float
    axis_origin: list[float] = Field(description="Crown-root junction on the long axis.")
    axis_direction: list[float] = Field(description="Unit long axis, apex -> crown.")
    volume_mm3: float
    watertight: bool


class ReconstructionResultDocument(BaseModel):
    """``GET /v1/reconstructions/{id}/result?format=json``: what ``toothseg reconstruct
    --json`` writes."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "examples": [
                {
                    "frame": "optical",
                    "units": "mm",
                    "jaw": "upper",
                    "registration": {
                        "matrix": [
                            [0.98, -0.17, 0.02, 12.1],
                            [0.17, 0.98, -0.03, -4.2],
                            [-0.01, 0.03, 1.0, 30.5],
                            [0.0, 0.0, 0.0, 1.0],
                        ],
                        "scale": 1.002,
                        "rms_mm": 0.061,
                        "inlier_fraction": 0.97,
                        "method": "PCA arch hypotheses + trimmed point-to-plane ICP (7 DOF)",
                    },
                    "teeth": [
                        {
                            "fdi": 11,
                            "root_length_mm": 13.1,
                            "crown_height_mm": 10.2,
                            "axis_origin": [1.0, 41.0, -17.7],
                            "axis_direction": [0.0, 0.05, 0.9987],
                            "volume_mm3": 402.4,
                            "watertight": True,
                        }
                    ],
                    "timings_ms": {"ct": 9800.1, "registration": 2100.4, "total": 15400.0},
                }
            ]
        },
    )
    frame: Literal["optical"] = Field(description="Every coordinate is the optical scan's (mm).")
    jaw: Literal["upper", "lower"]
    registration: Registration
    teeth: list[ReconstructionTooth]
    timings_ms: dict[str, float]


_RECON_EXAMPLE: dict[str, Any] = {
    **_JOB_EXAMPLE,
    "kind": "reconstruction",
    "jaw": "auto",
    "formats": ["json", "glb", "stl-zip"],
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
    "optical": {
        "filename": "upper.stl",
        "format": "stl",
        "bytes": 5234584,
        "sha256": "2c26b46b68ffc68ff99b453c1d30413413422d706483bfa0f98a5e886266e7ae",
        "n_vertices": 52311,
        "n_faces": 104690,
        "segmentation_job": None,
    },
    "landmarks": None,
    "result": {
        "jaw": "upper",
        "n_teeth": 14,
        "fdi": [11, 12, 13, 14, 15, 16, 17, 21, 22, 23, 24, 25, 26, 27],
        "registration": {
            "matrix": [
                [0.98, -0.17, 0.02, 12.1],
                [0.17, 0.98, -0.03, -4.2],
                [-0.01, 0.03, 1.0, 30.5],
                [0.0, 0.0, 0.0, 1.0],
            ],
            "scale": 1.002,
            "rms_mm": 0.061,
            "inlier_fraction": 0.97,
            "method": "PCA arch hypotheses + trimmed point-to-plane ICP (7 DOF)",
        },
        "frame": "optical",
        "watertight": True,
        "version": "0.1.0",
        "files": {
            "json": {"bytes": 8234, "sha256": "5e88..."},
            "glb": {"bytes": 12402112, "sha256": "c3ab..."},
            "stl-zip": {"bytes": 9402112, "sha256": "7d1a..."},
        },
    },
    "repairs": [],
    "timings_ms": {"ct": 9800.1, "registration": 2100.4, "fusion": 3100.2, "total": 15400.0},
    "links": {
        "self": "/v1/reconstructions/18f0b6ad6958a3fb0331592b",
        "job": "/v1/jobs/18f0b6ad6958a3fb0331592b",
        "result_json": "/v1/reconstructions/18f0b6ad6958a3fb0331592b/result?format=json",
        "result_glb": "/v1/reconstructions/18f0b6ad6958a3fb0331592b/result?format=glb",
        "result_stl_zip": "/v1/reconstructions/18f0b6ad6958a3fb0331592b/result?format=stl-zip",
    },
}
