"""`GET /metrics`: the service's Prometheus metrics (`service.api.runtime.metrics`), as text."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.routes.deps import CtxDep
from service.api.runtime.metrics import CONTENT_TYPE

router = APIRouter(tags=["health"])  # listed beside /health in the API description, as it always was


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE: {}}, "description": "Prometheus text format"}},
    summary="Prometheus metrics",
)
async def metrics(ctx: CtxDep) -> Response:
    """Sessions gauge, samples counters, inference latency and batch-size histograms, jobs counter."""
    return Response(ctx.metrics.render(), media_type=CONTENT_TYPE)
