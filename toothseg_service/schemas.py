"""Pydantic models of the API's documents (responses are validated against them)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    field_validator,
    model_validator,
)

JobState = Literal["queued", "running", "succeeded", "failed", "canceled"]
JobKind = Literal["segment", "mesh", "ct", "reconstruction"]

_JOB_EXAMPLE: dict[str, Any] = {
    "id": "18f0b6ad6958a3fb0331592b",
    "kind": "segment",
    "state": "succeeded",
    "stage": None,
    "progress": 1.0,
    "cancel_requested": False,
    "jaw": "auto",
    "formats": ["json", "glb"],
    "created_at": "2026-05-09T07:35:25.120Z",
    "updated_at": "2026-05-09T07:35:26.410Z",
    "started_at": "2026-05-09T07:35:25.180Z",
    "finished_at": "2026-05-09T07:35:26.410Z",
    "expires_at": "2026-05-10T07:35:26.410Z",
    "attempts": 1,
    "input": {
        "filename": "lower_jaw.ply",
        "format": "ply",
        "bytes": 412345,
        "sha256": "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08",
        "n_vertices": 10012,
        "n_faces": 20000,
    },
    "result": {
        "jaw": "lower",
        "n_teeth": 14,
        "fdi": [31, 32, 33, 34, 35, 36, 37, 41, 42, 43, 44, 45, 46, 47],
        "teeth": [],
        "model": {"name": "unet-v1", "sha256": "ab12..."},
        "version": "0.1.0",
        "files": {
            "json": {"bytes": 61234, "sha256": "5e88..."},
            "glb": {"bytes": 402112, "sha256": "c3ab..."},
        },
    },
    "repairs": [{"action": "fill_holes", "count": 2, "detail": ""}],
    "timings_ms": {
        "load": 20.1,
        "repair": 55.3,
        "parameterize": 210.4,
        "inference": 180.2,
        "total": 900.0,
    },
    "error": None,
    "callback": None,
    "links": {
        "self": "/v1/jobs/18f0b6ad6958a3fb0331592b",
        "result_json": "/v1/jobs/18f0b6ad6958a3fb0331592b/result?format=json",
        "result_glb": "/v1/jobs/18f0b6ad6958a3fb0331592b/result?format=glb",
    },
}


class ValidationIssue(BaseModel):
    """One invalid field or parameter of a ``validation-error`` problem."""

    loc: list[str] = Field(description="Where: e.g. ['query', 'limit'] or ['body', 'points', '0'].")
    msg: str
    type: str


class Problem(BaseModel):
    """RFC 9457 problem details."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "examples": [
                {
                    "type": "https://toothseg.dev/problems/mesh-format",
                    "title": "MeshFormatError",
                    "status": 422,
                    "detail": "PLY header ends before 'end_header'",
                    "instance": "/v1/jobs",
                }
            ]
        },
    )
    type: str = Field(description="URI of the problem type: https://toothseg.dev/problems/<code>.")
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[ValidationIssue] | None = Field(
        default=None, description="validation-error only: each invalid field or parameter."
    )


class ResultDocument(BaseModel):
    """The Teeth3DS JSON document of ``GET /v1/jobs/{id}/result?format=json`` (what
    ``toothseg segment`` writes), with ToothSeg's extra keys."""

    model_config = ConfigDict(
        extra="allow",
        protected_namespaces=(),
        json_schema_extra={
            "examples": [
                {
                    "id_patient": "lower_jaw",
                    "jaw": "lower",
                    "labels": [0, 0, 31, 31],
                    "instances": [0, 0, 1, 1],
                    "face_labels": [0, 31],
                    "teeth": [{"fdi": 31, "vertices": 2, "area_mm2": 41.2}],
                    "repairs": [],
                    "timings_ms": {"total": 450.0},
                    "model": {"name": "unet-v1", "sha256": "ab12..."},
                    "version": "0.1.0",
                    "n_vertices": 4,
                    "n_faces": 2,
                }
            ]
        },
    )
    id_patient: str = Field(description="The uploaded file's name without its extension.")
    jaw: Literal["upper", "lower"]
    labels: list[int] = Field(
        description="FDI number per vertex of the upload (0 = gum), in the upload's order."
    )
    instances: list[int] = Field(
        description="Per vertex: 0 for gum, 1..k for the teeth ordered by FDI number."
    )
    face_labels: list[int] = Field(description="FDI number per face of the upload.")
    teeth: list[dict[str, Any]] = Field(
        description="Per-tooth summary (FDI, vertices, area, centroid, bbox)."
    )
    repairs: list[dict[str, Any]]
    timings_ms: dict[str, float]
    model: dict[str, str]
    version: str
    parameterization: dict[str, Any] = Field(default_factory=dict)
    scale: dict[str, Any] = Field(default_factory=dict, description="Physical scales used (mm).")
    numbering_confidence: float | None = Field(
        default=None,
        ge=0.0,
        le=1.0,
        description="Probability (0-1) that the whole FDI numbering is right; each tooth of "
        "`teeth` carries "
        "`fdi_confidence` (0-1) and `fdi_runner_up` (the next most probable FDI number, 0 = none).",
    )
    numbering: dict[str, Any] = Field(
        default_factory=dict,
        description="How the numbers were assigned: method, missing_teeth, dentition.",
    )
    warnings: list[str] = Field(
        default_factory=list,
        description="Client hints the scan contradicts (they were honoured nevertheless).",
    )
    vertex_order: str | None = None
    n_vertices: int
    n_faces: int


class SavedLabels(BaseModel):
    """The labelling saved by ``PUT /v1/meshes/{id}/labels`` (Teeth3DS-style)."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "examples": [
                {
                    "id_patient": "",
                    "jaw": "lower",
                    "labels": [0, 0, 44, 44],
                    "instances": [0, 0, 1, 1],
                    "teeth": [{"fdi": 44, "vertex_count": 2, "source": "interactive"}],
                    "n_vertices": 4,
                    "keep_automatic": True,
                    "version": "0.1.0",
                    "mesh_id": "18f0b6ad6958a3fb0331592b",
                }
            ]
        },
    )
    id_patient: str
    jaw: str
    labels: list[int] = Field(description="FDI number per vertex of the upload (0 = gum).")
    instances: list[int]
    teeth: list[dict[str, Any]]
    n_vertices: int
    keep_automatic: bool
    version: str
    mesh_id: str


class InputSummary(BaseModel):
    filename: str | None
    format: str
    bytes: int
    sha256: str
    n_vertices: int | None = Field(
        description="Vertices of the scan: from the header at upload where the format declares "
        "them (not STL), exact once a worker has parsed it."
    )
    n_faces: int | None = Field(
        description="Triangles: counted at upload (polygons count as their triangles), exact "
        "once a worker has parsed the scan (null for a CT volume)."
    )
    shape: list[int] | None = Field(
        default=None, description="A CT volume's voxels along i, j, k (from its header at upload)."
    )
    n_voxels: int | None = Field(default=None, description="A CT volume's voxel count.")


class ResultFile(BaseModel):
    bytes: int
    sha256: str = Field(description="Also the result's ETag.")


class ResultSummary(BaseModel):
    model_config = ConfigDict(protected_namespaces=())
    jaw: str
    n_teeth: int
    fdi: list[int] = Field(description="FDI numbers found.")
    teeth: list[dict[str, Any]] = Field(
        description="Per-tooth summary (FDI, vertices, area, centroid, bbox)."
    )
    model: dict[str, str]
    version: str
    files: dict[str, ResultFile]
    numbering_confidence: float | None = Field(
        default=None,
        ge=0.0,
        le=1.0,
        description="Probability that the whole FDI numbering is right (null: width-DP numbering).",
    )
    warnings: list[str] = Field(
        default_factory=list,
        description="Client hints the scan contradicts (they were honoured nevertheless).",
    )


class MeshResultSummary(BaseModel):
    """What a mesh job (``kind: mesh``) pre-computed for the interactive partition."""

    model_config = ConfigDict(protected_namespaces=())
    n_vertices: int = Field(
        description="Vertices of the uploaded scan (the ids partitions and labels use)."
    )
    n_faces: int
    jaw: str = Field(description="upper, lower, or unknown when no automatic segmentation ran.")
    auto_teeth: list[int] = Field(
        description="FDI numbers the automatic segmentation found (the FDI suggestions)."
    )
    auto_error: str | None = Field(
        description="Why there are no automatic labels, if there are none."
    )
    model: dict[str, str] | None
    version: str
    context: ResultFile = Field(
        description="The partition context file shared by every API process."
    )


class CTResultSummary(BaseModel):
    """What a CT job (``kind: ct``, ``POST /v1/ct``) reconstructed."""

    jaw: Literal["both", "upper", "lower"]
    n_teeth: int
    fdi: list[int] = Field(description="FDI numbers of the teeth found.")
    threshold_hu: float = Field(description="The tooth threshold used (HU).")
    spacing: list[float] = Field(description="Voxel size along i, j, k (mm).")
    frame: Literal["RAS"] = Field(description="Every coordinate of the results is RAS+ mm.")
    watertight: bool = Field(description="Whether every tooth mesh is closed.")
    version: str
    files: dict[str, ResultFile]


class OpticalInput(BaseModel):
    """The optical scan of a reconstruction: an upload, or a segmentation job's scan."""

    filename: str | None
    format: str
    bytes: int
    sha256: str
    n_vertices: int | None = Field(
        default=None, description="From the header at upload, exact once a worker parsed it."
    )
    n_faces: int | None = None
    segmentation_job: str | None = Field(
        default=None, description="The segmentation job whose scan this is, if one was named."
    )


class Registration(BaseModel):
    """The 7-DOF registration of the CT to the optical scan."""

    model_config = ConfigDict(extra="allow")
    matrix: list[list[float]] = Field(
        description="4x4 row-major similarity: CT world RAS+ mm -> optical scan mm."
    )
    scale: float
    rms_mm: float = Field(description="RMS distance of the inlier crown points (mm).")
    inlier_fraction: float = Field(ge=0.0, le=1.0)
    method: str


class ReconstructionResultSummary(BaseModel):
    """What a reconstruction job (``kind: reconstruction``) produced."""

    jaw: Literal["upper", "lower"] = Field(description="The jaw registered to the scan.")
    n_teeth: int
    fdi: list[int] = Field(description="FDI numbers of the complete teeth.")
    registration: Registration
    frame: Literal["optical"] = Field(description="Results are in the optical scan's frame.")
    watertight: bool = Field(description="Whether every tooth mesh is closed.")
    version: str
    files: dict[str, ResultFile]


class CallbackStatus(BaseModel):
    url: str
    state: Literal["pending", "delivered", "failed"]
    attempts: int
    last_status: int | None = None
    last_error: str | None = None


class Job(BaseModel):
    """A job: a segmentation (``kind: segment``), a mesh prepared for interactive partition
    (``kind: mesh``), the teeth of a CT volume (``kind: ct``) or complete teeth from a CT
    volume and an optical scan (``kind: reconstruction``)."""

    model_config = ConfigDict(json_schema_extra={"examples": [_JOB_EXAMPLE]})
    id: str
    kind: JobKind = Field(
        default="segment",
        description="segment (POST /v1/jobs), mesh (POST /v1/meshes), ct (POST /v1/ct) or "
        "reconstruction (POST /v1/reconstructions).",
    )
    state: JobState
    stage: str | None = Field(description="Current pipeline stage while running.")
    progress: float = Field(ge=0.0, le=1.0)
    cancel_requested: bool
    jaw: Literal["auto", "upper", "lower", "both"] = Field(
        description="The jaw asked for: auto, upper or lower (a CT job: both, upper or lower; "
        "a reconstruction: auto is the better fit)."
    )
    formats: list[Literal["json", "glb", "stl-zip"]] = Field(
        description="The result files asked for (stl-zip: reconstructions only)."
    )
    missing_teeth: list[int] = Field(
        default_factory=list, description="The missing_teeth hint given (FDI numbers)."
    )
    dentition: Literal["permanent", "mixed"] | None = Field(
        default=None, description="The dentition hint given."
    )
    threshold_hu: float | None = Field(
        default=None, description="A CT job's tooth threshold override (HU), if one was given."
    )
    optical: OpticalInput | None = Field(
        default=None, description="A reconstruction's optical scan (`input` is its volume)."
    )
    landmarks: list[dict[str, list[float]]] | None = Field(
        default=None, description="A reconstruction's CT/optical landmark pairs, if given."
    )
    created_at: str | None
    updated_at: str | None
    started_at: str | None
    finished_at: str | None
    expires_at: str | None = Field(description="When the job and its files are deleted.")
    attempts: int = Field(description="How many times a worker started the job.")
    input: InputSummary | None
    result: ResultSummary | MeshResultSummary | CTResultSummary | ReconstructionResultSummary | None
    repairs: list[dict[str, Any]]
    timings_ms: dict[str, float] = Field(description="Per-stage wall time in milliseconds.")
    error: Problem | None = Field(description="Why the job failed.")
    callback: CallbackStatus | None
    links: dict[str, str]


class JobList(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "items": [_JOB_EXAMPLE],
                    "next_cursor": "18f0b6ad6958a3fb0331592b",
                    "links": {"next": "/v1/jobs?limit=1&cursor=18f0b6ad6958a3fb0331592b"},
                }
            ]
        }
    )
    items: list[Job]
    next_cursor: str | None
    links: dict[str, str]


class Health(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "status": "ok",
                    "checks": {
                        "model": {"ok": True, "detail": "loaded by 1 worker(s)"},
                        "queue": {"ok": True, "detail": "sqlite"},
                        "storage": {"ok": True, "detail": "writable"},
                        "workers": {"ok": True, "detail": "1 alive"},
                    },
                }
            ]
        }
    )
    status: Literal["ok", "unavailable"]
    checks: dict[str, dict[str, Any]] = Field(default_factory=dict)


# --------------------------------------------------------------------------- interactive partition

_MESH_EXAMPLE: dict[str, Any] = {
    **_JOB_EXAMPLE,
    "kind": "mesh",
    "formats": [],
    "result": {
        "n_vertices": 10012,
        "n_faces": 20000,
        "jaw": "lower",
        "auto_teeth": [31, 32, 33, 34, 35, 36, 37, 41, 42, 43, 44, 45, 46, 47],
        "auto_error": None,
        "model": {"name": "unet-v1", "sha256": "ab12..."},
        "version": "0.1.0",
        "context": {"bytes": 265000, "sha256": "77af..."},
    },
    "timings_ms": {
        "load": 20.1,
        "segment_inference": 180.2,
        "prepare_partition": 40.3,
        "write": 2.1,
    },
    "links": {
        "self": "/v1/meshes/18f0b6ad6958a3fb0331592b",
        "job": "/v1/jobs/18f0b6ad6958a3fb0331592b",
        "partitions": "/v1/meshes/18f0b6ad6958a3fb0331592b/partitions",
        "labels": "/v1/meshes/18f0b6ad6958a3fb0331592b/labels",
    },
}

#: a coordinate: a finite JSON number (not a string, not a boolean)
Coordinate = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Point = tuple[Coordinate, Coordinate, Coordinate]
#: the FDI numbers of permanent teeth
UPPER_FDI = frozenset(q * 10 + i for q in (1, 2) for i in range(1, 9))
LOWER_FDI = frozenset(q * 10 + i for q in (3, 4) for i in range(1, 9))


class PartitionRequest(BaseModel):
    """Two clicks, at the interproximal gaps either side of one tooth (mm, scan frame)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"points": [[-10.63, 17.5, 4.91], [-15.3, 14.84, 4.81]], "refine_lingual": False},
                {
                    "points": [[-10.63, 17.5, 4.91], [-15.3, 14.84, 4.81]],
                    "inside": [-12.9, 16.1, 5.6],
                },
            ]
        },
    )
    points: list[Point] = Field(
        min_length=2, max_length=2, description="Exactly two [x, y, z] clicks."
    )
    refine_lingual: StrictBool = Field(
        default=False,
        description="Replace a flat, indistinct lingual part of the boundary by a planar spline.",
    )
    inside: Point | None = Field(
        default=None,
        description="Optional third click on the tooth (mm): held on the tooth, and the answer "
        "must contain it.",
    )
    outside: Point | None = Field(
        default=None,
        description="Optional third click off the tooth (mm): held off the tooth, and the "
        "answer must not contain it.",
    )

    @model_validator(mode="after")
    def _one_third_click(self) -> PartitionRequest:
        if self.inside is not None and self.outside is not None:
            raise ValueError("give inside or outside, not both (one third click)")
        return self


class PartitionDoc(BaseModel):
    """One tooth cut off by two clicks (the document ``toothseg partition`` writes)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "boundary": [[-12.1, 16.2, 3.9], [-12.8, 15.1, 3.7], [-13.9, 15.6, 3.8]],
                    "vertices": [1021, 1022, 1088],
                    "fdi": 44,
                    "elapsed_ms": 35.2,
                    "level": 0.42,
                    "refined_lingual": False,
                    "confidence": 0.83,
                    "checks_failed": [],
                }
            ]
        }
    )
    boundary: list[list[float]] = Field(
        description="Closed boundary polyline (first point not repeated), mm."
    )
    vertices: list[int] = Field(description="Vertex ids of the tooth in the uploaded scan.")
    fdi: int = Field(description="Suggested FDI number from the automatic labels (0 when unknown).")
    elapsed_ms: float
    level: float = Field(description="Iso-level of the harmonic field the boundary follows.")
    refined_lingual: bool
    confidence: float = Field(
        default=1.0,
        ge=0.0,
        le=1.0,
        description="Above 0.5 the tooth passed every check (extent along the clicks, clicks on "
        "its rim, area "
        "and depth for the click distance, ridges crossed, agreement with the automatic "
        "tooth); at or below 0.5 "
        "it is the best candidate found and a third click (inside or outside) should steer it.",
    )
    checks_failed: list[str] = Field(
        default_factory=list,
        description="Names of the checks the returned tooth failed (empty when it passed).",
    )


VertexId = Annotated[int, Strict(), Field(ge=0, le=2**31 - 1)]


class ToothLabel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fdi: Annotated[int, Strict()] = Field(
        ge=11,
        le=48,
        description="FDI tooth number: 11-18, 21-28 (upper jaw), 31-38, 41-48 (lower jaw).",
    )
    vertices: list[VertexId] = Field(description="Vertex ids of the tooth in the uploaded scan.")

    @field_validator("fdi")
    @classmethod
    def _permanent_tooth(cls, value: int) -> int:
        if value not in UPPER_FDI | LOWER_FDI:
            raise ValueError(f"{value} is not an FDI tooth number (11-18, 21-28, 31-38, 41-48)")
        return value


class LabelsRequest(BaseModel):
    """Teeth cut off interactively, merged over the automatic labels (or over all gum)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"teeth": [{"fdi": 44, "vertices": [1021, 1022, 1088]}], "keep_automatic": True}
            ]
        },
    )
    teeth: list[ToothLabel] = Field(max_length=64)
    keep_automatic: StrictBool = Field(
        default=True,
        description="Start from the automatic labels (each given tooth replaces the automatic "
        "tooth of its number); false starts from all gum.",
    )


class LabelsSummary(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "n_teeth": 14,
                    "fdi": [31, 32, 33, 34, 35, 36, 37, 41, 42, 43, 44, 45, 46, 47],
                    "interactive": [44],
                    "n_vertices": 10012,
                    "sha256": "5e88...",
                    "links": {"self": "/v1/meshes/18f0b6ad6958a3fb0331592b/labels"},
                }
            ]
        }
    )
    n_teeth: int
    fdi: list[int] = Field(description="FDI numbers in the saved labelling.")
    interactive: list[int] = Field(description="FDI numbers given in this request.")
    n_vertices: int
    sha256: str = Field(description="sha256 of the saved document (also its ETag).")
    links: dict[str, str]
