"""`GET /health` (liveness + what is installed) and `GET /metrics` (Prometheus text)."""

from __future__ import annotations

import time
from importlib import metadata

from fastapi import APIRouter, Response
from starlette.concurrency import run_in_threadpool

from service.api.deps import CtxDep
from service.api.metrics import CONTENT_TYPE
from service.api.schemas import HealthResponse

router = APIRouter(tags=["health"])


def _version() -> str:
    try:
        return metadata.version("orinet-service")
    except metadata.PackageNotFoundError:
        return "unknown"


@router.get("/health", response_model=HealthResponse, summary="Liveness and installed methods")
async def health(ctx: CtxDep) -> HealthResponse:
    """```
    curl localhost:8000/health
    ```"""
    methods = await run_in_threadpool(ctx.registry.valid_methods)
    return HealthResponse(
        status="ok",
        version=_version(),
        default_model=ctx.registry.default_model_name(),
        methods=methods,
        sessions=len(ctx.sessions),
        uptime_s=round(time.monotonic() - ctx.started_s, 3),
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE: {}}, "description": "Prometheus text format"}},
    summary="Prometheus metrics",
)
async def metrics(ctx: CtxDep) -> Response:
    """Sessions gauge, samples counters, inference latency and batch-size histograms, jobs counter."""
    return Response(ctx.metrics.render(), media_type=CONTENT_TYPE)
