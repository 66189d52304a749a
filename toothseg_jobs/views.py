"""The public representation of a job (GET /v1/jobs/{id}, lists, callbacks)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from toothseg_jobs.store.base import Job

_INTERNAL = {
    "owner",
    "idempotency_key",
    "scan_file",
    "optical_file",
    "payload_hash",
    "principal",
}
#: the collection (``/v1/<collection>/{id}``) of each job kind with its own routes
_COLLECTION = {"ct": "ct", "reconstruction": "reconstructions"}


def iso(ts: float | None) -> str | None:
    if ts is None:
        return None
    return (
        datetime.fromtimestamp(float(ts), tz=UTC)
        .isoformat(timespec="milliseconds")
        .replace("+00:00", "Z")
    )


def public_job(job: Job, base_url: str = "") -> dict[str, Any]:
    """Strip internal fields, render timestamps as RFC 3339 and add links."""
    jid = job["id"]
    state = job["state"]
    kind = job.get("kind", "segment")
    out: dict[str, Any] = {
        "id": jid,
        "kind": kind,
        "state": state,
        "stage": job.get("stage") if state == "running" else None,
        "progress": float(job.get("progress") or 0.0) if state != "succeeded" else 1.0,
        "cancel_requested": bool(job.get("cancel_requested", False)),
        "jaw": job.get("jaw", "auto"),
        "formats": list(job.get("formats", [])),
        "missing_teeth": list(job.get("missing_teeth") or []),
        "dentition": job.get("dentition"),
        "created_at": iso(job.get("created_at")),
        "updated_at": iso(job.get("updated_at")),
        "started_at": iso(job.get("started_at")),
        "finished_at": iso(job.get("finished_at")),
        "expires_at": iso(job.get("expires_at")),
        "attempts": int(job.get("attempts", 0)),
        "input": job.get("input"),
        "result": job.get("result"),
        "repairs": job.get("repairs") or [],
        "timings_ms": job.get("timings_ms") or {},
        "error": job.get("error"),
        "callback": job.get("callback"),
    }
    if kind in _COLLECTION:  # a CT job, a reconstruction
        if kind == "ct":
            out["threshold_hu"] = job.get("threshold_hu")
        else:
            out["optical"] = job.get("optical")
            out["landmarks"] = job.get("landmarks")
        base = f"{base_url}/v1/{_COLLECTION[kind]}/{jid}"
        links = {"self": base, "job": f"{base_url}/v1/jobs/{jid}"}
        if state == "succeeded":
            for fmt in out["formats"]:
                links[f"result_{fmt.replace('-', '_')}"] = f"{base}/result?format={fmt}"
        out["links"] = links
        return out
    if kind == "mesh":
        links = {"self": f"{base_url}/v1/meshes/{jid}", "job": f"{base_url}/v1/jobs/{jid}"}
        if state == "succeeded":
            links["partitions"] = f"{base_url}/v1/meshes/{jid}/partitions"
            links["labels"] = f"{base_url}/v1/meshes/{jid}/labels"
        out["links"] = links
        return out
    links = {"self": f"{base_url}/v1/jobs/{jid}"}
    if state == "succeeded":
        for fmt in out["formats"]:
            links[f"result_{fmt}"] = f"{base_url}/v1/jobs/{jid}/result?format={fmt}"
    out["links"] = links
    return out
