"""What the service answers, as Python objects: :class:`Job` and the
:class:`~toothseg.segmentation.Segmentation` of a result document.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from toothseg.client.errors import ServiceError

if TYPE_CHECKING:
    from toothseg.segmentation import Segmentation

#: job states after which nothing changes
TERMINAL_STATES = ("succeeded", "failed", "canceled")


@dataclass(frozen=True)
class Job:
    """A job resource of the service (``GET /v1/jobs/{id}``).

    Attributes
    ----------
    id, kind, state : str
        ``kind`` is ``segment``, ``mesh``, ``ct`` or ``reconstruction``; ``state`` one of
        queued, running, succeeded, failed, canceled.
    stage : str or None
        Pipeline stage while running.
    progress : float
        0..1.
    error : dict or None
        The problem document of a failed job.
    result : dict or None
        The result summary of a succeeded job.
    raw : dict
        The whole document.
    """

    id: str
    kind: str
    state: str
    stage: str | None
    progress: float
    error: dict[str, Any] | None
    result: dict[str, Any] | None
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Job:
        return cls(
            id=str(doc["id"]),
            kind=str(doc.get("kind", "segment")),
            state=str(doc["state"]),
            stage=doc.get("stage"),
            progress=float(doc.get("progress") or 0.0),
            error=doc.get("error"),
            result=doc.get("result"),
            raw=dict(doc),
        )

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL_STATES


def segmentation_from_document(doc: Mapping[str, Any], mesh: Any) -> Segmentation:
    """Build a :class:`~toothseg.segmentation.Segmentation` from the service's JSON result.

    Parameters
    ----------
    doc : mapping
        The Teeth3DS document of ``GET /v1/jobs/{id}/result?format=json``.
    mesh : toothseg.types.Mesh
        The scan that was uploaded (its vertices are what ``labels`` number).

    Raises
    ------
    ServiceError
        The document does not label this mesh (wrong number of vertices or faces).
    """
    import numpy as np

    from toothseg.segmentation import Segmentation

    labels = np.asarray(doc["labels"], dtype=np.int32)
    instances = np.asarray(doc["instances"], dtype=np.int32)
    face_labels = np.asarray(doc.get("face_labels", []), dtype=np.int32)
    if labels.shape[0] != mesh.n_vertices or face_labels.shape[0] != mesh.n_faces:
        raise ServiceError(
            f"the result labels {labels.shape[0]} vertices and {face_labels.shape[0]} "
            f"faces; the local scan has {mesh.n_vertices} and {mesh.n_faces}"
        )
    return Segmentation(
        mesh=mesh,
        jaw=str(doc["jaw"]),
        labels=labels,
        instances=instances,
        face_labels=face_labels,
        repairs=list(doc.get("repairs") or []),
        timings_ms=dict(doc.get("timings_ms") or {}),
        model=dict(doc.get("model") or {}),
        version=str(doc.get("version", "")),
        parameterization=dict(doc.get("parameterization") or {}),
        scale=dict(doc.get("scale") or {}),
        fdi_confidence={
            int(t["fdi"]): float(t["fdi_confidence"])
            for t in doc.get("teeth") or []
            if t.get("fdi_confidence") is not None
        },
        fdi_runner_up={
            int(t["fdi"]): int(t.get("fdi_runner_up") or 0) for t in doc.get("teeth") or []
        },
        numbering_confidence=(
            float("nan")
            if doc.get("numbering_confidence") is None
            else float(doc["numbering_confidence"])
        ),
        numbering=dict(doc.get("numbering") or {}),
        warnings=list(doc.get("warnings") or []),
    )
