"""The FastAPI app factory: `create_app(settings) -> FastAPI`.

    uvicorn --factory service.api.app:create_app        # settings from ORINET_* environment variables
    orinet serve --host 127.0.0.1 --port 8000           # the same, via the CLI

Routers (one per resource, `service.api.routes.ROUTERS`): sessions, calibration (upload), stream
(WebSocket), jobs, evaluate, models, health, metrics; /docs and /redoc from local assets
(`service.api.docs`). What the app holds and runs between requests
(sessions, jobs, the inference worker, middleware) is `service.api.runtime`. Errors map to responses
in `service.api.errors` only.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
from collections.abc import AsyncIterator

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi

from service.api.docs import install_docs
from service.api.errors import CloseCode, install_handlers
from service.api.routes import ROUTERS
from service.api.routes.health import service_version
from service.api.runtime.context import AppContext
from service.api.runtime.durable import short_id
from service.api.runtime.middleware import (
    BodyLimitMiddleware,
    RateLimitMiddleware,
    TokenAuthMiddleware,
    WebSocketOriginMiddleware,
    install_log_redaction,
)
from service.api.runtime.watchdog import stall_watchdog
from service.api.schemas import CalibrationRequest
from service.api.settings import Settings
from service.core import imu_check, tilt_kernel

log = logging.getLogger("orinet.api")

DESCRIPTION = """
3-D orientation from an IMU gyroscope (OriNet, RA-L 2020) and classical integrators, streamed.

Quaternions are `[w, x, y, z]` (Hamilton, body→world); gyro `[x, y, z]` rad/s; accel m/s²;
`t_ns` int64 nanoseconds; gyro bias: measured = true + b.

**Streaming** — `POST /sessions`, then a WebSocket to `/sessions/{session_id}/stream`:

* first server frame: `{"session_id", "last_emitted_t_ns", "last_t_ns", "method", "window_size", "needs_accel"}`;
* send `{"t_ns": 1, "gyro": [x, y, z], "accel": [x, y, z]}` → one `{"t_ns", "q"}` frame per
  quaternion it finalises (none while a network window fills);
* send `{"samples": [...]}` → exactly one `{"quaternions": [{"t_ns", "q"}, ...]}` frame;
* send `{"flush": true}` → the tail as one batch frame; the stream ends;
* a bad frame → `{"error": CODE, "detail": ...}`, the connection carries on; a bad batch is rejected whole;
* close codes: 4401 unauthorised, 4403 origin not allowed (a browser page of another site; list it in
  `ORINET_CORS_ORIGINS`), 4404 unknown session, 4409 already connected, 4410 session deleted,
  4429 rate limited, 1011 internal error, 1009 frame above the transport limit, 1012 server shutdown.

**Auth** — when `ORINET_API_TOKEN` is set: `Authorization: Bearer TOKEN` (or `?token=TOKEN`) on every
request and WebSocket; `/docs`, `/redoc` and `/openapi.json` stay open. Both are masked in uvicorn's logs.
"""


async def _expire_loop(ctx: AppContext) -> None:
    while True:
        await asyncio.sleep(ctx.settings.expiry_check_interval_s)
        for s in ctx.sessions.idle_expired():
            log.info("session %s expired after %.0f s idle", short_id(s.session_id), s.idle_s())


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app. `settings` default: `Settings()` (the ORINET_* environment)."""
    settings = settings or Settings()
    ctx = AppContext.build(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        took_s = tilt_kernel.warm()  # sins-tilt's compiled loop: now, not on the first frame of a session
        if took_s > 1.0:
            log.info("compiled sins-tilt's loop in %.1f s (kept in numba's cache for the next start)", took_s)
        imu_check.warm()  # the other-IMU check of sessions with nothing measured (`runtime.imu_watch`)
        # What the imports and the warm-up made (~210,000 objects: numba, scipy, FastAPI) lives as long as the
        # server: frozen, a full collection no longer walks it. Unfrozen, each full collection stopped every
        # session for 130–280 ms (docs/benchmarks.md, "Sessions with nothing measured, the learned filter on
        # VQF's bias"). Undone at shutdown: an app started in-process (tests, an embedding) is collected after.
        gc.collect()
        gc.freeze()
        ctx.worker.start()
        if ctx.durable is not None:
            failed = ctx.durable.recover_jobs(ctx.jobs)
            if failed:
                log.warning("%d job(s) were queued or running when the server stopped: marked failed", failed)
        expiry = asyncio.create_task(_expire_loop(ctx))
        watchdog = asyncio.create_task(stall_watchdog(ctx))
        try:
            yield
        finally:
            gc.unfreeze()  # first: nothing below can then keep it frozen
            expiry.cancel()
            watchdog.cancel()
            for s in ctx.sessions.all():
                if s._connection is not None:
                    s._connection(int(CloseCode.SERVICE_RESTART), "server shutting down")
            ctx.worker.stop()
            ctx.jobs.shutdown()
            if ctx.durable is not None:
                for s in ctx.sessions.all():  # a write-behind save a connection had not written yet
                    if ctx.durable.dirty(s):
                        try:
                            ctx.durable.save(s)
                        except Exception:  # the others are still written; this one restores from its last save
                            log.exception("session %s: could not save its state at shutdown", short_id(s.session_id))
                ctx.durable.close()

    app = FastAPI(
        title="OriNet orientation service",
        version=service_version(),
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # /docs and /redoc from local assets instead (service.api.docs)
        redoc_url=None,
    )
    app.state.ctx = ctx
    install_handlers(app)
    install_docs(app)
    for router in ROUTERS:
        app.include_router(router)

    # Outermost last: CORS (answers preflights) → rate limit → auth → WebSocket origin → body limit → routes.
    install_log_redaction()
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes)
    app.add_middleware(WebSocketOriginMiddleware, allowed_origins=settings.cors_origins)
    token = settings.token()
    if token:
        app.add_middleware(TokenAuthMiddleware, token=token)
    if settings.rate_limit_per_s > 0:
        app.add_middleware(RateLimitMiddleware, rate_per_s=settings.rate_limit_per_s, burst=settings.rate_limit_burst)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["authorization", "content-type"],
        )

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            extra = CalibrationRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in extra.pop("$defs", {}).items():
                comps.setdefault(name, sub)
            comps.setdefault("CalibrationRequest", extra)
            if token:
                schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                schema["security"] = [{"bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
