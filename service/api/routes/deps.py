"""FastAPI dependencies, as `Annotated` aliases used in the routers' signatures."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request, WebSocket

from service.api.runtime.context import AppContext
from service.api.runtime.jobs import Job
from service.api.runtime.sessions import Session


def get_ctx(request: Request) -> AppContext:
    return request.app.state.ctx


def get_ws_ctx(websocket: WebSocket) -> AppContext:
    return websocket.app.state.ctx


def get_session(
    ctx: Annotated[AppContext, Depends(get_ctx)],
    session_id: Annotated[str, Path(description="the id POST /sessions returned")],
) -> Session:
    s = ctx.sessions.get(session_id)
    s.touch()
    return s


def get_job(ctx: Annotated[AppContext, Depends(get_ctx)], job_id: Annotated[str, Path()]) -> Job:
    return ctx.jobs.get(job_id)


CtxDep = Annotated[AppContext, Depends(get_ctx)]
WsCtxDep = Annotated[AppContext, Depends(get_ws_ctx)]
SessionDep = Annotated[Session, Depends(get_session)]
JobDep = Annotated[Job, Depends(get_job)]
