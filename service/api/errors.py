"""The one place where errors become HTTP statuses, WebSocket error frames and close codes.

Every error answer is JSON: HTTP `{"detail": MESSAGE, "code": CODE}`, WebSocket error frame
`{"error": CODE, "detail": MESSAGE}` (plus `sample_index` / `field` when one sample or field is to
blame). CODE is a value of `ErrorCode`. No stack trace ever reaches a client; anything unexpected
is logged and answered as `internal` (HTTP 500, WebSocket error frame then close 1011).

HTTP statuses (first matching class wins, see `HTTP_MAP`):

| class (service.errors / here) | status | code |
|---|---|---|
| Unauthorized | 401 | unauthorized |
| UnknownSession | 404 | unknown_session |
| UnknownJob | 404 | unknown_job |
| JobNotReady | 409 | job_not_ready |
| ArtifactGone | 410 | artifact_gone |
| AlreadyConnected | 409 | already_connected |
| PayloadTooLarge | 413 | payload_too_large |
| (rate-limit middleware) | 429 | rate_limited |
| SessionLimit | 503 | session_limit |
| Busy | 503 | busy |
| DataFormatError | 422 | bad_data |
| ConfigError | 422 | bad_option |
| CalibrationError | 422 | calibration_error |
| ModelError | 422 | model_error |
| request validation (pydantic) | 422 | validation_error |
| SessionError (other) | 409 | session_error |
| OriNetError (other) | 400 | bad_request |
| anything else | 500 | internal |

WebSocket close codes (`CloseCode`): 4401 unauthorised (bad or missing token), 4403 a page of another
site (Origin not allowed), 4404 unknown or expired session, 4409 the session already has a live
connection, 4410 the session was deleted or expired while connected, 4429 rate limited (a handshake
over ORINET_RATE_LIMIT_*), 1011 internal error, 1009 a frame above the transport limit
(`Settings.ws_max_size_bytes()`), 1012 server shutting down, 1000 normal close.
"""

from __future__ import annotations

import logging
from enum import Enum, IntEnum

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.errors import (
    CalibrationError,
    ConfigError,
    DataFormatError,
    GapError,
    ModelError,
    OriNetError,
    SessionError,
)

log = logging.getLogger("orinet.api")


class ErrorCode(str, Enum):
    """Machine-readable error codes, shared by HTTP bodies (`code`) and WebSocket error frames (`error`)."""

    # HTTP
    UNAUTHORIZED = "unauthorized"
    UNKNOWN_SESSION = "unknown_session"
    UNKNOWN_JOB = "unknown_job"
    JOB_NOT_READY = "job_not_ready"
    ARTIFACT_GONE = "artifact_gone"  # a finished job's CSV or plot, not kept past a restart (or on another replica)
    ALREADY_CONNECTED = "already_connected"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    RATE_LIMITED = "rate_limited"  # answered by the rate-limit middleware (429), not from an exception
    SESSION_LIMIT = "session_limit"
    BUSY = "busy"
    BAD_DATA = "bad_data"
    BAD_OPTION = "bad_option"
    CALIBRATION_ERROR = "calibration_error"
    MODEL_ERROR = "model_error"
    VALIDATION_ERROR = "validation_error"
    SESSION_ERROR = "session_error"
    BAD_REQUEST = "bad_request"
    NOT_FOUND = "not_found"
    METHOD_NOT_ALLOWED = "method_not_allowed"
    INTERNAL = "internal"
    # WebSocket error frames
    BAD_JSON = "bad_json"  # the text frame is not JSON
    BINARY_FRAME = "binary_frame"  # only text frames carry JSON
    FRAME_TOO_LARGE = "frame_too_large"  # over Settings.max_frame_bytes
    TOO_MANY_SAMPLES = "too_many_samples"  # a batch over Settings.max_samples_per_frame
    BAD_MESSAGE = "bad_message"  # JSON, but not a sample, a batch or a flush
    BAD_SAMPLE = "bad_sample"  # a sample with a missing/unknown field, wrong shape, non-finite value
    NON_INCREASING_T_NS = "non_increasing_t_ns"  # t_ns not after the previous sample's
    MISSING_ACCEL = "missing_accel"  # the method needs accel and the sample has none
    SESSION_FLUSHED = "session_flushed"  # samples after {"flush": true}
    GAP = "gap"  # a gap in t_ns over Settings.max_gap_periods sample periods (session option on_gap: error)
    STALLED = "stalled"  # the frame's inference round ran over Settings.inference_stall_abort_s (runtime.watchdog)


class CloseCode(IntEnum):
    """WebSocket close codes this service uses (4xxx: application codes, named after HTTP)."""

    NORMAL = 1000
    MESSAGE_TOO_BIG = 1009  # sent by the transport (uvicorn) above Settings.ws_max_size_bytes()
    INTERNAL = 1011
    SERVICE_RESTART = 1012
    UNAUTHORIZED = 4401
    FORBIDDEN_ORIGIN = 4403  # a browser page of another site (Origin not allowed)
    UNKNOWN_SESSION = 4404
    ALREADY_CONNECTED = 4409
    SESSION_GONE = 4410
    RATE_LIMITED = 4429


# ---- errors only the web layer raises (subclasses of the project's roots) ----


class Unauthorized(OriNetError):
    """Missing or wrong bearer token."""


class UnknownSession(SessionError):
    """No session with this id (never created, deleted, or expired)."""


class AlreadyConnected(SessionError):
    """The session already has a live WebSocket connection."""


class SessionLimit(SessionError):
    """Settings.max_sessions sessions exist already."""


class UnknownJob(OriNetError):
    """No job with this id (never submitted, or dropped from the finished-job history)."""


class JobNotReady(OriNetError):
    """The job's output was asked for before the job is done (or the job failed)."""


class ArtifactGone(OriNetError):
    """A finished job's server-side output (an estimate's CSV, a plot's arrays) is no longer held: it is
    kept in the memory of the process that ran the job only, not with the job's record, so it is gone
    after a restart (or when another replica ran the job)."""


class Busy(OriNetError):
    """Too many jobs queued or running."""


class PayloadTooLarge(DataFormatError):
    """A request body over Settings.max_upload_bytes."""


class FrameError(SessionError):
    """One WebSocket message is unusable; answered with an error frame, the connection carries on."""

    def __init__(self, code: ErrorCode, message: str, *, sample_index: int | None = None, field: str | None = None):
        super().__init__(message)
        self.error_code = code
        self.sample_index = sample_index
        self.field = field


HTTP_MAP: list[tuple[type[BaseException], int, ErrorCode]] = [
    (Unauthorized, 401, ErrorCode.UNAUTHORIZED),
    (UnknownSession, 404, ErrorCode.UNKNOWN_SESSION),
    (UnknownJob, 404, ErrorCode.UNKNOWN_JOB),
    (JobNotReady, 409, ErrorCode.JOB_NOT_READY),
    (ArtifactGone, 410, ErrorCode.ARTIFACT_GONE),
    (AlreadyConnected, 409, ErrorCode.ALREADY_CONNECTED),
    (PayloadTooLarge, 413, ErrorCode.PAYLOAD_TOO_LARGE),
    (SessionLimit, 503, ErrorCode.SESSION_LIMIT),
    (Busy, 503, ErrorCode.BUSY),
    (DataFormatError, 422, ErrorCode.BAD_DATA),
    (ConfigError, 422, ErrorCode.BAD_OPTION),
    (CalibrationError, 422, ErrorCode.CALIBRATION_ERROR),
    (ModelError, 422, ErrorCode.MODEL_ERROR),
    (SessionError, 409, ErrorCode.SESSION_ERROR),
    (OriNetError, 400, ErrorCode.BAD_REQUEST),
]

# Error-frame codes for errors raised while a sample is being applied (not by the frame parser).
WS_CODE_MAP: list[tuple[type[BaseException], ErrorCode]] = [
    (GapError, ErrorCode.GAP),
    (DataFormatError, ErrorCode.BAD_SAMPLE),
    (ConfigError, ErrorCode.BAD_OPTION),
    (CalibrationError, ErrorCode.CALIBRATION_ERROR),
    (ModelError, ErrorCode.MODEL_ERROR),
    (SessionError, ErrorCode.SESSION_ERROR),
]


def http_status(exc: BaseException) -> tuple[int, ErrorCode]:
    """(status, code) for an exception; 500/internal for anything not raised on purpose."""
    for cls, status, code in HTTP_MAP:
        if isinstance(exc, cls):
            return status, code
    return 500, ErrorCode.INTERNAL


def message_of(exc: BaseException) -> str:
    """The client-facing message: the exception text for our own errors, a fixed text otherwise."""
    if isinstance(exc, OriNetError):
        return str(exc)
    return "internal error; the server logged it"


def error_frame(exc: BaseException) -> dict:
    """The WebSocket error frame for an exception (FrameError carries its own code)."""
    if isinstance(exc, FrameError):
        frame: dict = {"error": exc.error_code.value, "detail": str(exc)}
        if exc.sample_index is not None:
            frame["sample_index"] = exc.sample_index
        if exc.field is not None:
            frame["field"] = exc.field
        return frame
    for cls, code in WS_CODE_MAP:
        if isinstance(exc, cls):
            frame = {"error": code.value, "detail": str(exc)}
            if isinstance(exc, GapError):  # which sample, and how long the gap was
                if exc.sample_index is not None:
                    frame["sample_index"] = exc.sample_index
                frame["gap_s"] = exc.gap_s
            return frame
    return {"error": ErrorCode.INTERNAL.value, "detail": message_of(exc)}


def error_response(exc: BaseException) -> JSONResponse:
    status, code = http_status(exc)
    if status >= 500 and not isinstance(exc, OriNetError):
        log.error("internal error", exc_info=(type(exc), exc, exc.__traceback__))
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    return JSONResponse({"detail": message_of(exc), "code": code.value}, status_code=status, headers=headers)


def validation_detail(exc: RequestValidationError) -> str:
    """One line per problem, `field: message`, the field path without the `body`/`query` prefix."""
    parts = []
    for err in exc.errors():
        if err.get("type") == "json_invalid":
            parts.append(f"body: not valid JSON ({err.get('ctx', {}).get('error', 'decode error')})")
            continue
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path", "form")]
        field = ".".join(loc) if loc else "body"
        msg = str(err.get("msg", "invalid"))
        msg = msg.removeprefix("Value error, ")
        parts.append(f"{field}: {msg}")
    return "; ".join(parts) or "invalid request"


_STARLETTE_CODES = {404: ErrorCode.NOT_FOUND, 405: ErrorCode.METHOD_NOT_ALLOWED, 401: ErrorCode.UNAUTHORIZED}


def install_handlers(app: FastAPI) -> None:
    """Register the handlers that turn every exception into the JSON shapes above."""

    @app.exception_handler(OriNetError)
    async def _orinet(_: Request, exc: OriNetError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(
            {"detail": validation_detail(exc), "code": ErrorCode.VALIDATION_ERROR.value}, status_code=422
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STARLETTE_CODES.get(exc.status_code, ErrorCode.BAD_REQUEST)
        return JSONResponse(
            {"detail": str(exc.detail), "code": code.value}, status_code=exc.status_code, headers=exc.headers
        )

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception) -> JSONResponse:
        return error_response(exc)
