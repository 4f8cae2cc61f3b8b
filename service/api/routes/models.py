"""`GET /models`: the installed model cards and the method names the service accepts."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from service.api.routes.deps import CtxDep
from service.api.schemas import ModelsResponse
from service.paths import models_dir
from service.workflows.leaderboard import recommend

router = APIRouter(tags=["models"])


@router.get("/models", response_model=ModelsResponse, summary="Model cards and valid method names")
async def list_models(ctx: CtxDep) -> ModelsResponse:
    """```
    curl $ORINET_URL/models
    ```"""

    def collect() -> ModelsResponse:
        rec = recommend(models_dir(), ctx.registry.default_model_name())
        return ModelsResponse(
            default=ctx.registry.default_model_name(),
            methods=ctx.registry.valid_methods(),
            models=ctx.registry.model_cards(),
            recommendation=rec.to_dict() if rec else None,
        )

    return await run_in_threadpool(collect)
