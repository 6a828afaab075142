"""GET /metrics: Prometheus text exposition of this app's own registry."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from service.deps import get_metrics
from service.telemetry import ServiceMetrics

router = APIRouter(tags=["metrics"])


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}})
async def metrics(m: ServiceMetrics = Depends(get_metrics)) -> Response:
    body, content_type = m.render()
    return Response(content=body, media_type=content_type)
