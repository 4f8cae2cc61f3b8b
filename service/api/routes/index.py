"""`GET /`: what this server is and where to go next (a newcomer's first `curl` of the server)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.api.schemas import IndexLinks, IndexResponse
from service.version import package_version

router = APIRouter(tags=["index"])


@router.get("/", response_model=IndexResponse, summary="Service name, version and links")
async def index(request: Request) -> IndexResponse:
    """```
    curl $ORINET_URL/
    ```"""
    return IndexResponse(
        service=request.app.title,
        version=package_version(),
        links=IndexLinks(docs="/docs", redoc="/redoc", openapi="/openapi.json", health="/health", models="/models"),
    )
