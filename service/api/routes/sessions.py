"""`/sessions`: create, inspect, delete streaming sessions (the calibration upload of a session:
`routes/calibration.py`; its WebSocket stream: `routes/stream.py`)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request, Response, status
from starlette.concurrency import run_in_threadpool

from service.api.errors import CloseCode
from service.api.routes.deps import CtxDep, SessionDep
from service.api.runtime.sessions import Session
from service.api.schemas import (
    NORMALIZED_TOLERANCE,
    CalibrationStatus,
    CreateSessionRequest,
    ErrorResponse,
    SessionCreatedResponse,
    SessionResponse,
    SessionsSummaryResponse,
)
from service.errors import DataFormatError
from service.paths import models_dir
from service.workflows.leaderboard import advisory

router = APIRouter(prefix="/sessions", tags=["sessions"])

SESSION_ERRORS = {
    404: {"model": ErrorResponse, "description": "unknown or expired session"},
    422: {"model": ErrorResponse, "description": "bad field (named in detail), unknown method, model missing"},
}


def _as_list(v: np.ndarray | None) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


def session_response(s: Session) -> SessionResponse:
    return SessionResponse(
        session_id=s.session_id,
        method=s.method.name,
        resolved_method=s.resolved_method,
        running_method=s.running_method,
        gate=s.effective_gate,
        window_size=s.window_size,
        created_at=s.created_at,
        initial_quaternion=_as_list(s.initial_quaternion),
        started=s.started,
        on_gap=s.timeline.on_gap,
        warnings=list(s.warnings),
        connected=s.connected,
        flushed=s.flushed,
        samples_in=s.samples_in,
        samples_out=s.samples_out,
        last_t_ns=s.last_t_ns,
        last_emitted_t_ns=s.last_emitted_t_ns,
        quaternion=_as_list(s.last_quaternion),
        gyro_bias=_as_list(s.gyro_bias_rad_s),
        calibration=CalibrationStatus(**s.calibration),
        idle_s=round(s.idle_s(), 3),
    )


def require_json(request: Request) -> None:
    """Refuse a body that is not JSON before FastAPI validates it: without this, `curl -d '{...}'`
    (which sends `application/x-www-form-urlencoded`) got only "Input should be a valid dictionary".
    application/json and the `application/*+json` types pass."""
    raw = request.headers.get("content-type", "")
    ctype = raw.split(";")[0].strip().lower()
    if ctype == "application/json" or (ctype.startswith("application/") and ctype.endswith("+json")):
        return
    raise DataFormatError(
        f"content type {ctype or 'none'!r}: send the JSON body with -H 'content-type: application/json' "
        "(curl -d sends application/x-www-form-urlencoded)",
        source="body",
    )


@router.post(
    "",
    dependencies=[Depends(require_json)],
    status_code=status.HTTP_201_CREATED,
    response_model=SessionCreatedResponse,
    # no 404: creating names no session yet
    responses={422: SESSION_ERRORS[422], 503: {"model": ErrorResponse, "description": "session limit reached"}},
    summary="Create a streaming session",
)
async def create_session(body: CreateSessionRequest, ctx: CtxDep) -> SessionCreatedResponse:
    """Create a session. `initial_quaternion` is the orientation at the first streamed sample's t_ns
    (always normalised; `normalized` says whether its norm was more than 1e-6 from 1). Then open `WS /sessions/{session_id}/stream`.

    Without `initial_quaternion` the session levels itself from the accelerometer (heading 0: the mean
    specific force over the first 0.5 s, or over the `auto_calibrate` rest, turned onto world +z by the
    shortest arc, `geometry.level_from_accel`); `start` says `accelerometer`. With `auto_calibrate: T`
    the first T seconds are taken as a rest: the gyro bias (the mean gyro, plus a model's learned
    rest-to-flight offset) and, for the methods that use one, the world up are measured there, as the
    calibration upload does. Either way the session buffers those first samples and answers them all
    once the start is known: no sample is lost, the first replies lag by that stretch.
    `on_gap` says what a gap in t_ns (over ORINET_MAX_GAP_PERIODS = 10 sample periods) does: `error`
    (an error frame `gap`) or `new_segment` (carry on from the last state, the gap not integrated).
    `training_rate_hz`: the model card's training rate; a stream more than 20 % from it gets a warning.

    ```
    curl -X POST $ORINET_URL/sessions -H 'content-type: application/json' \\
         -d '{"initial_quaternion": [1, 0, 0, 0], "method": "sins-calibrated", "gyro_bias": [0.001, 0, 0]}'
    ```
    """
    q = None if body.initial_quaternion is None else np.asarray(body.initial_quaternion, dtype=float)
    norm = 1.0 if q is None else float(np.linalg.norm(q))
    # Loading a model the first time reads ONNX files: keep that off the event loop.
    s = await run_in_threadpool(ctx.sessions.create, body.method, q, body.gyro_bias, body.gate,
                                body.auto_calibrate, body.on_gap)
    return SessionCreatedResponse(
        session_id=s.session_id,
        method=s.method.name,
        resolved_method=s.resolved_method,
        window_size=s.window_size,
        created_at=s.created_at,
        initial_quaternion=_as_list(s.initial_quaternion),
        start="given" if q is not None else "accelerometer",
        auto_calibrate=s.auto_calibrate_s,
        on_gap=s.timeline.on_gap,
        training_rate_hz=s.training_rate_hz,
        warnings=list(s.warnings),
        # the tolerance and what the flag means: schemas.NORMALIZED_TOLERANCE
        normalized=abs(norm - 1.0) > NORMALIZED_TOLERANCE,
        stream_url=f"/sessions/{s.session_id}/stream",
        advisory=advisory(models_dir(), s.method.model_name) if s.method.model_name else None,
    )


@router.get("", response_model=SessionsSummaryResponse, summary="Session counts and load")
async def list_sessions(ctx: CtxDep) -> SessionsSummaryResponse:
    """How many sessions exist and are connected, and the worker's load. Never lists session ids."""
    return SessionsSummaryResponse(
        **ctx.sessions.summary(), worker_queue=ctx.worker.queue_depth(), jobs_pending=ctx.jobs.pending()
    )


@router.get("/{session_id}", response_model=SessionResponse, responses=SESSION_ERRORS, summary="One session's state")
async def get_session(session: SessionDep) -> SessionResponse:
    return session_response(session)


@router.delete(
    "/{session_id}", status_code=status.HTTP_204_NO_CONTENT, responses=SESSION_ERRORS, summary="Delete a session"
)
async def delete_session(session: SessionDep, ctx: CtxDep) -> Response:
    """Delete the session; a live connection is closed with 4410."""
    ctx.sessions.remove(session.session_id)
    if session._connection is not None:
        session._connection(int(CloseCode.SESSION_GONE), "session deleted")
    return Response(status_code=status.HTTP_204_NO_CONTENT)
