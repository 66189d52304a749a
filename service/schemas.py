"""Pydantic models of the API's documents (responses are validated against them)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

JobState = Literal["queued", "running", "succeeded", "failed", "canceled"]

_JOB_EXAMPLE: dict[str, Any] = {
    "id": "18f0b6ad6958a3fb0331592b",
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
        "files": {"json": {"bytes": 61234, "sha256": "5e88..."}, "glb": {"bytes": 402112, "sha256": "c3ab..."}},
    },
    "repairs": [{"action": "fill_holes", "count": 2, "detail": ""}],
    "timings_ms": {"load": 20.1, "repair": 55.3, "parameterize": 210.4, "inference": 180.2, "total": 900.0},
    "error": None,
    "callback": None,
    "links": {
        "self": "/v1/jobs/18f0b6ad6958a3fb0331592b",
        "result_json": "/v1/jobs/18f0b6ad6958a3fb0331592b/result?format=json",
        "result_glb": "/v1/jobs/18f0b6ad6958a3fb0331592b/result?format=glb",
    },
}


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
    type: str = Field(description="URI of the problem type.")
    title: str
    status: int
    detail: str
    instance: str | None = None


class InputSummary(BaseModel):
    filename: str | None
    format: str
    bytes: int
    sha256: str
    n_vertices: int
    n_faces: int


class ResultFile(BaseModel):
    bytes: int
    sha256: str = Field(description="Also the result's ETag.")


class ResultSummary(BaseModel):
    model_config = ConfigDict(protected_namespaces=())
    jaw: str
    n_teeth: int
    fdi: list[int] = Field(description="FDI numbers found.")
    teeth: list[dict[str, Any]] = Field(description="Per-tooth summary (FDI, vertices, area, centroid, bbox).")
    model: dict[str, str]
    version: str
    files: dict[str, ResultFile]


class CallbackStatus(BaseModel):
    url: str
    state: Literal["pending", "delivered", "failed"]
    attempts: int
    last_status: int | None = None
    last_error: str | None = None


class Job(BaseModel):
    """A segmentation job."""

    model_config = ConfigDict(json_schema_extra={"examples": [_JOB_EXAMPLE]})
    id: str
    state: JobState
    stage: str | None = Field(description="Current pipeline stage while running.")
    progress: float = Field(ge=0.0, le=1.0)
    cancel_requested: bool
    jaw: Literal["auto", "upper", "lower"]
    formats: list[Literal["json", "glb"]]
    created_at: str | None
    updated_at: str | None
    started_at: str | None
    finished_at: str | None
    expires_at: str | None = Field(description="When the job and its files are deleted.")
    attempts: int = Field(description="How many times a worker started the job.")
    input: InputSummary | None
    result: ResultSummary | None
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
