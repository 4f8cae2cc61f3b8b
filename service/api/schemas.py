"""Request and response bodies of the HTTP API (pydantic), kept apart: `*Request` in, `*Response` out.

Quaternions are `[w, x, y, z]` (Hamilton, body→world); gyro biases `[x, y, z]` in rad/s
(measured = true + b); times `t_ns` int64 nanoseconds.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, field_validator

from service.core import streaming as _streaming
from service.core.autostart import LEVEL_SECONDS
from service.core.catalogue import streamable_names
from service.core.gates import Gate
from service.core.timeline import OnGap

# `normalized` means "the server had to normalise the initial quaternion noticeably": |‖q‖ − 1| above this.
# The quaternion is divided by its norm either way; the flag is for a client that sent something that was
# not meant to be unit (wrong order, degrees, a typo). A unit quaternion written with 6 decimals (EuRoC's
# ground truth, V1_01's first pose: ‖q‖ ≈ 1 − 2e-7) or rounded to float32 (~6e-8) stays below it.
NORMALIZED_TOLERANCE = 1e-6
_TOL_TEXT = f"{NORMALIZED_TOLERANCE:g}".replace("e-0", "e-")  # 1e-6, not 1e-06

# Every method a session can stream, from the catalogue (so that a method added there is documented here).
METHOD_DESCRIPTION = ("auto (the default: the default model on its own IMU, a generic filter on another, chosen "
                      "at the start from the rest's bias, or without a rest from the first 10 s, which the "
                      "session then buffers) | orinet (the default model, forced) | orinet:NAME (an installed "
                      "model) | " + " | ".join(streamable_names()))

Q_IDENTITY_EXAMPLE = [0.060514, -0.828459, -0.058956, -0.553641]  # V1_01_easy's first ground-truth pose


# Bounds on what an IMU can report (`service.core.streaming`, where every entry point reads them).
MAX_ABS_GYRO_RAD_S = _streaming.MAX_ABS_GYRO_RAD_S
MAX_ABS_ACCEL_M_S2 = _streaming.MAX_ABS_ACCEL_M_S2


def _finite_vector(v: list[float], n: int, what: str, max_abs: float | None = None) -> list[float]:
    if len(v) != n:
        raise ValueError(f"must have {n} elements {what}, got {len(v)}")
    for i, x in enumerate(v):
        if not math.isfinite(x):
            raise ValueError(f"element {i} is {x}; every element must be a finite number")
        if max_abs is not None and abs(x) > max_abs:
            raise ValueError(f"element {i} is {x}, outside ±{max_abs:g} (no IMU measures that; check the units)")
    return v


def _quaternion(v: list[float]) -> list[float]:
    _finite_vector(v, 4, "[w, x, y, z]")
    norm = math.sqrt(sum(x * x for x in v))
    if norm < 1e-9:
        raise ValueError("has zero norm; a quaternion needs a direction")
    if not math.isfinite(norm):  # e.g. [1e200, 0, 0, 0]: finite elements whose norm overflows
        raise ValueError("has a norm too large to normalise; send a unit quaternion [w, x, y, z]")
    return v


class ErrorResponse(BaseModel):
    detail: str = Field(description="what was wrong, and where")
    code: str = Field(description="an ErrorCode value (service.api.errors)")


class CreateSessionRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"initial_quaternion": Q_IDENTITY_EXAMPLE, "method": "sins-calibrated", "gyro_bias": [-0.0021, 0.0206, 0.0757]},
                {"initial_quaternion": [1, 0, 0, 0], "method": "orinet", "gate": "dq_net"},
                {"method": "orinet", "auto_calibrate": 2.0, "on_gap": "new_segment"},
            ]
        },
    )

    initial_quaternion: list[float] | None = Field(
        None,
        description="orientation [w, x, y, z] at the first streamed sample's t_ns; normalised if not unit. "
        f"Absent: the session levels itself from the accelerometer (heading 0, `level_from_accel`) over the "
        f"first {LEVEL_SECONDS:g} s of samples, or over the auto_calibrate rest; every sample then needs accel, "
        "and the first quaternions come once that stretch is in (none is lost)",
    )
    method: str = Field("auto", description=METHOD_DESCRIPTION)
    gyro_bias: list[float] | None = Field(None, description="gyro bias [x, y, z] rad/s; default zero")
    gate: Gate | None = Field(None, description="orinet only: average | dq_net | weighting; default the model card's")
    auto_calibrate: float | None = Field(
        None, gt=0, le=30,
        description="seconds of rest at the start of the stream: the session buffers them, takes the gyro bias "
        "there (the mean gyro, plus a model's learned rest-to-flight offset) and the world up for the methods "
        "that use one, as the calibration upload does, then estimates every buffered sample (replies to them "
        "come with the frame that completes the rest); overrides gyro_bias. Absent: no calibration",
    )
    on_gap: Literal["error", "new_segment"] = Field(
        OnGap.ERROR.value,
        description="a gap in t_ns over ORINET_MAX_GAP_PERIODS (10) sample periods: `error` refuses the frame "
        "(error frame `gap` with the sample index and the gap in s); `new_segment` carries on from the last "
        "state without integrating the gap (the step over it counts as one sample period)",
    )

    @field_validator("initial_quaternion")
    @classmethod
    def _q(cls, v: list[float] | None) -> list[float] | None:
        return None if v is None else _quaternion(v)

    @field_validator("gyro_bias")
    @classmethod
    def _b(cls, v: list[float] | None) -> list[float] | None:
        return None if v is None else _finite_vector(v, 3, "[x, y, z] rad/s", MAX_ABS_GYRO_RAD_S)


class SessionCreatedResponse(BaseModel):
    session_id: str = Field(description="unguessable id; keep it secret, it is the key to the session")
    method: str
    resolved_method: str | None = Field(
        None, description="the method that runs: for `auto`, null until the start chose (see GET /sessions/{id})")
    window_size: int = Field(description="samples per window N (1 for classical methods); outputs lag N−1 samples")
    created_at: datetime
    initial_quaternion: list[float] | None = Field(
        description="the initial quaternion as used (unit); null when the session levels itself from the accelerometer"
    )
    start: Literal["given", "accelerometer"] = Field(
        "given", description="where the initial orientation comes from: the request, or the accelerometer"
    )
    auto_calibrate: float | None = Field(None, description="seconds of rest the session calibrates on, as asked")
    on_gap: OnGap = OnGap.ERROR
    training_rate_hz: float | None = Field(
        None, description="the model card's training rate; a stream more than 20 % from it gets a warning"
    )
    warnings: list[str] = Field(default_factory=list, description="notes on the session as created")
    normalized: bool = Field(
        description=f"true when the given initial quaternion's norm was more than {_TOL_TEXT} from 1, so that the "
        "server had to normalise it noticeably (a unit quaternion rounded to 6 decimals or to float32 is not "
        "flagged); the quaternion is normalised either way"
    )
    stream_url: str = Field(description="path of the WebSocket stream")
    advisory: str | None = Field(
        None, description="set when a classical method measured more accurate than this session's model "
        "(models/RESULTS.json, EuRoC test split); names that method"
    )


class CalibrationStatus(BaseModel):
    status: Literal["none", "queued", "running", "done", "failed", "cancelled"]
    job_id: str | None = None
    gyro_bias: list[float] | None = Field(None, description="the bias the last successful calibration found")
    error: str | None = None


class SessionResponse(BaseModel):
    session_id: str
    method: str = Field(description="the method asked for")
    resolved_method: str | None = Field(
        None, description="the method that runs: for `auto`, null until the start chose (the model, or a "
        "generic filter for another IMU, with the reason in warnings)")
    running_method: str | None = Field(
        None, description="a model session created with nothing measured (no gyro_bias, no auto_calibrate) whose "
        "card names a method for that case: the catalogue method it runs, chosen at its first event (the card's "
        "own method when a calibration came before the first sample, else the card's `none` method); null "
        "before that choice and for every other session")
    gate: str | None = Field(description="the gate in use (orinet methods), else null")
    window_size: int
    created_at: datetime
    initial_quaternion: list[float] | None = Field(
        description="the initial orientation; for a session that levels itself, null until its start is known"
    )
    started: bool = Field(description="false while a session without a known start still buffers its first samples")
    on_gap: OnGap
    warnings: list[str] = Field(description="what the stream raised so far (rate, gaps bridged, auto-calibration)")
    connected: bool
    flushed: bool
    samples_in: int
    samples_out: int
    last_t_ns: int | None = Field(description="t_ns of the last sample accepted; resume sending after it")
    last_emitted_t_ns: int | None = Field(description="t_ns of the last quaternion produced")
    quaternion: list[float] | None = Field(description="the last quaternion produced [w, x, y, z]")
    gyro_bias: list[float] = Field(description="the bias in use, rad/s")
    calibration: CalibrationStatus
    idle_s: float


class SessionsSummaryResponse(BaseModel):
    sessions: int
    connected: int
    active: int = Field(description="sessions that count against max_sessions (not flushed; connected or used lately)")
    max_sessions: int
    by_method: dict[str, int]
    worker_queue: int = Field(description="requests waiting for the inference worker")
    jobs_pending: int


class JobSubmittedResponse(BaseModel):
    job_id: str
    status_url: str


class JobSummary(BaseModel):
    """A job in `GET /jobs`: its state without the result (`GET /jobs/{job_id}` has it)."""

    job_id: str
    kind: Literal["calibration", "evaluation", "estimate"]
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: dict[str, Any]
    error: str | None = None
    created_at: datetime
    finished_at: datetime | None = None
    status_url: str


class JobsResponse(BaseModel):
    jobs: list[JobSummary] = Field(description="every job kept (queued, running, and the last finished ones), "
                                               "newest first")


class JobResponse(BaseModel):
    job_id: str
    kind: Literal["calibration", "evaluation", "estimate"]
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: dict[str, Any] = Field(description="calibration (GA): generation, generations (the most it runs), "
                                                 "best_fitness; evaluation and estimate: done, total (in samples), unit")
    result: dict[str, Any] | None = None
    error: str | None = None
    created_at: datetime
    finished_at: datetime | None = None


# A JSON number, strictly: not a string ("0.5"), not true/false, as the WebSocket frame takes them.
StrictNumber = Annotated[float, Field(strict=True)]


class CalibrationSample(BaseModel):
    model_config = ConfigDict(extra="forbid")

    t_ns: StrictInt = Field(ge=-(2**63), le=2**63 - 1, description="int64 nanoseconds (an integer: not 5.0, "
                            "\"5\" or true)")
    gyro: list[StrictNumber]
    accel: list[StrictNumber] | None = None

    @field_validator("gyro")
    @classmethod
    def _g(cls, v: list[float]) -> list[float]:
        return _finite_vector(v, 3, "[x, y, z] rad/s", MAX_ABS_GYRO_RAD_S)

    @field_validator("accel")
    @classmethod
    def _a(cls, v: list[float] | None) -> list[float] | None:
        return None if v is None else _finite_vector(v, 3, "[x, y, z] m/s²", MAX_ABS_ACCEL_M_S2)


class CalibrationRequest(BaseModel):
    """A stationary segment (true rate zero) with its known orientation."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "samples": [
                        {"t_ns": 1403715273262142976, "gyro": [-0.0021, 0.0175, 0.0775], "accel": [9.09, 0.13, -3.69]},
                        {"t_ns": 1403715273267142912, "gyro": [-0.0014, 0.0195, 0.0782], "accel": [9.08, 0.12, -3.69]},
                    ],
                    "quaternion": Q_IDENTITY_EXAMPLE,
                }
            ]
        },
    )

    samples: list[CalibrationSample] = Field(min_length=2)
    quaternion: list[float] | None = Field(None, description="orientation held during the segment; default the session's initial one")

    @field_validator("quaternion")
    @classmethod
    def _q(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return v
        return _quaternion(v)


class HealthResponse(BaseModel):
    status: Literal["ok", "stalled", "stopped"] = Field(
        description="stalled (HTTP 503): the inference round now running has taken over ORINET_INFERENCE_STALL_S; "
                    "stopped (HTTP 503): the inference thread is not running"
    )
    version: str
    default_model: str | None
    methods: list[str]
    sessions: int
    uptime_s: float
    inference_busy_s: float = Field(description="how long the inference round now running has taken; 0 when idle")
    inference_queue: int = Field(description="requests waiting for the inference worker")


class IndexLinks(BaseModel):
    docs: str = Field(description="the interactive API documentation (Swagger UI)")
    redoc: str = Field(description="the API reference (ReDoc)")
    openapi: str = Field(description="the API description, OpenAPI JSON")
    health: str = Field(description="liveness and the installed methods")
    models: str = Field(description="the model cards and the valid method names")


class IndexResponse(BaseModel):
    service: str
    version: str
    links: IndexLinks


class ModelsResponse(BaseModel):
    default: str | None
    methods: list[str]
    models: list[dict[str, Any]] = Field(description="model cards (models/NAME/model.json)")
    recommendation: dict[str, Any] | None = Field(
        None, description="the best streamable classical method vs the default model, as measured on the "
        "EuRoC test split (models/RESULTS.json); null when no results file is installed"
    )
