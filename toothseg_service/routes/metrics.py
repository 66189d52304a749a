"""/metrics in the Prometheus text format."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from toothseg_service.context import ServiceContext, get_ctx
from toothseg_service.routes.common import require_key_unless_open

router = APIRouter(tags=["health"], dependencies=[Depends(require_key_unless_open)])


@router.get(
    "/metrics",
    operation_id="getMetrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={
        200: {
            "content": {
                "text/plain": {
                    "example": '# TYPE toothseg_jobs gauge\ntoothseg_jobs{state="queued"} 3.0\n'
                    "toothseg_queue_depth 3.0\n"
                }
            },
            "description": "Jobs by state, queue depth, stage durations, upload bytes, HTTP "
            "requests.",
        }
    },
)
def metrics(ctx: ServiceContext = Depends(get_ctx)) -> Response:
    return Response(generate_latest(ctx.metrics.registry), media_type=CONTENT_TYPE_LATEST)
