"""`GET /health`: liveness, the inference worker's state, and the methods the service accepts."""

from __future__ import annotations

import time

from fastapi import APIRouter, Response
from starlette.concurrency import run_in_threadpool

from service.api.routes.deps import CtxDep
from service.api.schemas import HealthResponse
from service.version import package_version

router = APIRouter(tags=["health"])


def service_version() -> str:
    """The installed package's version (`orinet-service`), else pyproject's, else "unknown"."""
    return package_version()


@router.get(
    "/health",
    response_model=HealthResponse,
    responses={503: {"model": HealthResponse, "description": "the inference worker is stalled or stopped"}},
    summary="Liveness and installed methods",
)
async def health(ctx: CtxDep, response: Response) -> HealthResponse:
    """200 `status: ok`; 503 `status: stalled` while an inference round has run longer than
    `ORINET_INFERENCE_STALL_S` (a hung model call: every stream waits on that one thread), or 503
    `status: stopped` when the inference thread is not running.

    ```
    curl $ORINET_URL/health
    ```"""
    methods = await run_in_threadpool(ctx.registry.valid_methods)
    busy_s = ctx.worker.busy_s()
    status = "ok"
    if not ctx.worker.alive():
        status = "stopped"
    elif busy_s > ctx.settings.inference_stall_s:
        status = "stalled"
    if status != "ok":
        response.status_code = 503
    return HealthResponse(
        status=status,
        version=service_version(),
        default_model=ctx.registry.default_model_name(),
        methods=methods,
        sessions=len(ctx.sessions),
        uptime_s=round(time.monotonic() - ctx.started_s, 3),
        inference_busy_s=round(busy_s, 3),
        inference_queue=ctx.worker.queue_depth(),
    )
