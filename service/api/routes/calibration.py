"""`POST /sessions/{session_id}/calibration`: a calibration upload, and the job that calibrates.

The segment is recorded at rest: the true body rate is zero and the orientation is the known
quaternion (default: the session's initial one). The job calls the typed function API
`service.workflows.calibration`, which decides how (`calibration_method`) and computes:

- network sessions (`orinet…`): the paper's GA calibration (Sec. III-C) through the session's model,
  `calibrate_segment` (progress: GA generation and best fitness); result `method: "ga"`;
- classical sessions, and models whose card says `calibration_method: closed-form`: the bias at rest,
  `rest_bias` (the mean measured gyro: true rate 0 ⇒ measured = b + noise), progress reported as one
  step; result `method: "closed-form"`, spelled as on the model card;
- models whose card has a learned rest-to-flight offset (`training.rest_bias_offset_rad_s`): the bias
  is the one at rest plus that offset (result fields `bias_at_rest`, `rest_bias_offset`), as
  `orinet evaluate --calibration rest` applies it;
- methods that use the world up (variant `tilt` models; calibrated classical methods that read the
  accelerometer: `sins-tilt`, `madgwick-calibrated`, `vqf-calibrated`, `fusion-calibrated`): also the up over the
  segment, `segment.up_at_rest`, given to the session before its first sample, as `orinet evaluate` gives it
  (so a session calibrated from a rest reproduces `orinet evaluate --calibration rest`).

When the job is done the bias goes to the session's streamer through the inference worker
(`set_bias`), so it applies from the next sample on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from fastapi import APIRouter, Request, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException

from service.api.routes.deps import CtxDep, SessionDep
from service.api.routes.sessions import SESSION_ERRORS
from service.api.runtime.context import AppContext
from service.api.runtime.jobs import Job
from service.api.runtime.sessions import Session
from service.api.schemas import (
    MAX_ABS_ACCEL_M_S2,
    MAX_ABS_GYRO_RAD_S,
    CalibrationRequest,
    ErrorResponse,
    JobSubmittedResponse,
)
from service.core import quaternion as quat
from service.core.segment import rest_bias
from service.errors import CalibrationError, DataFormatError, SessionError
from service.formats.euroc import read_imu_csv
from service.workflows.calibration import (
    CalibrationMethod,
    MethodCalibration,
    calibrate_segment,
    calibration_method,
    ga_config,
    method_calibration,
)

router = APIRouter(prefix="/sessions", tags=["sessions"])


@dataclass(frozen=True)
class Segment:
    """A stationary segment: t_ns (K,) int64, gyro_rad_s (K, 3), accel_m_s2 (K, 3) or None, quat_wxyz (4,)."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray | None
    quat_wxyz: np.ndarray


def _quaternion(value, session: Session, source: str) -> np.ndarray:
    if value is None:
        if session.initial_quaternion is None:
            raise CalibrationError("this session levels itself from the accelerometer and has no initial "
                                   "quaternion yet: send the orientation held during the segment as 'quaternion'")
        return session.initial_quaternion.copy()
    try:
        return quat.normalize(np.asarray(value, dtype=float).reshape(4))
    except (ValueError, TypeError):
        raise DataFormatError("quaternion must be 4 finite numbers [w, x, y, z] with a non-zero norm",
                              source=source) from None


async def read_upload(request: Request, session: Session) -> Segment:
    """Parse a JSON body `{samples, quaternion?}` or a multipart form (`imu` CSV file, `quaternion`)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        raw = await request.body()
        try:
            body = CalibrationRequest.model_validate_json(raw)
        except ValidationError as exc:
            raise RequestValidationError(exc.errors(include_url=False, include_context=False)) from None
        t = np.array([s.t_ns for s in body.samples], dtype=np.int64)
        g = np.array([s.gyro for s in body.samples], dtype=float)
        have = [s.accel is not None for s in body.samples]
        a = np.array([s.accel for s in body.samples], dtype=float) if all(have) else None
        if any(have) and not all(have):
            raise DataFormatError("either every sample has accel or none does", source="samples")
        back = t[1:] <= t[:-1]  # compared, not subtracted: a difference of int64 can wrap around
        if np.any(back):
            k = int(np.nonzero(back)[0][0]) + 1
            raise DataFormatError(f"samples[{k}].t_ns {t[k]} is not after samples[{k - 1}].t_ns {t[k - 1]}",
                                  source="samples")
        q = _quaternion(body.quaternion, session, "quaternion")
    elif ctype == "multipart/form-data":
        try:
            form = await request.form(max_files=1, max_fields=4)
        except (MultiPartException, HTTPException) as exc:
            raise DataFormatError(f"unreadable multipart body: {getattr(exc, 'detail', None) or getattr(exc, 'message', None) or exc}",
                                  source="body") from None
        try:
            upload = form.get("imu")
            if not isinstance(upload, UploadFile):
                raise DataFormatError("multipart field 'imu' (the EuRoC imu0/data.csv file) is missing", source="imu")
            name = upload.filename or "imu"
            imu, _warnings = read_imu_csv(await upload.read(), source=name,
                                          max_abs=(MAX_ABS_GYRO_RAD_S, MAX_ABS_ACCEL_M_S2))
            qtext = form.get("quaternion")
            qval = None
            if isinstance(qtext, str) and qtext.strip():
                try:
                    qval = json.loads(qtext)
                except ValueError:
                    raise DataFormatError("quaternion must be a JSON list [w, x, y, z]", source="quaternion") from None
            q = _quaternion(qval, session, "quaternion")
        finally:
            await form.close()
        t, g, a = imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2
    else:
        raise DataFormatError(
            f"content type {ctype or 'none'!r}: send application/json {{samples, quaternion?}} or "
            "multipart/form-data with the file field 'imu'",
            source="body",
        )
    if len(t) < 2:
        raise CalibrationError(f"the segment holds {len(t)} sample(s); at least 2 are needed")
    limit_s = request.app.state.ctx.settings.calibration_max_seconds
    span_s = (int(t[-1]) - int(t[0])) * 1e-9  # ns → s, in Python ints (int64 would wrap)
    if span_s > limit_s:
        raise CalibrationError(
            f"the segment spans {span_s:.2f} s, over the {limit_s:g} s limit (ORINET_CALIBRATION_MAX_SECONDS); "
            "upload only the stationary part"
        )
    if session.needs_accel and a is None:
        raise CalibrationError(f"method {session.method.name!r} needs accel in the calibration samples")
    return Segment(t, g, a, q)


def _ga_bias(model, segment: Segment, progress) -> tuple[np.ndarray, dict]:
    """The GA bias through `model` (`service.workflows.calibration.calibrate_segment`) and its result fields."""
    res = calibrate_segment(model, segment.t_ns, segment.gyro_rad_s, segment.quat_wxyz, progress=progress,
                            accel_m_s2=segment.accel_m_s2)
    return res.gyro_bias_rad_s, {"best_fitness": float(res.best_fitness), "generations": int(res.generations)}


def _method_calibration(ctx: AppContext, session: Session) -> MethodCalibration:
    """What a rest gives this session's method (`service.workflows.calibration.method_calibration`). A model
    session running its card's `none` method (`core.no_rest`) takes the bias as its own method would and
    applies it without that method's rest-to-flight offset: the job reports the bias applied."""
    card = ctx.registry.card_of(session.method.model_name) if session.method.is_network else None
    return method_calibration(session.method.name, card)


def _world_up(ctx: AppContext, session: Session, segment: Segment, how: MethodCalibration) -> dict:
    """For a method that uses the world up: measure it over the segment and give it to the session, which
    accepts it only before its first sample. Returns the result fields `world_up` and `world_up_applied`."""
    up = how.up(segment.accel_m_s2, segment.quat_wxyz)
    if up is None:
        return {}
    try:
        ctx.worker.call(session.target, "set_world_up", up)
    except SessionError as exc:  # samples already streamed: the frame stays as it was
        return {"world_up": [float(v) for v in up], "world_up_applied": False, "world_up_note": str(exc)}
    _save(ctx, session, ("set_world_up", up))
    return {"world_up": [float(v) for v in up], "world_up_applied": True}


def _save(ctx: AppContext, session: Session, op: tuple | None = None) -> None:
    """The session's new state into the durable store (`runtime.durable`)."""
    if ctx.durable is not None:
        ctx.durable.save(session, op=op)


def submit(ctx: AppContext, session: Session, segment: Segment) -> Job:
    """Queue the calibration job; the session's `calibration` status follows it."""

    def run(job: Job, progress) -> dict:
        session.calibration = {**session.calibration, "status": "running"}
        network = session.method.is_network and ctx.registry.classical_of(session.method.model_name) is None
        model = ctx.registry.model(session.method.model_name) if network else None
        how = CalibrationMethod.CLOSED_FORM if model is None else calibration_method(model)
        if how is CalibrationMethod.GA:

            generations = ga_config().generations  # what calibrate_segment runs at most

            def on_generation(generation: int, best_fitness: float) -> None:
                progress(generation=int(generation), generations=generations, best_fitness=float(best_fitness))

            bias, extra = _ga_bias(model, segment, on_generation)
        else:
            bias, extra = rest_bias(segment.gyro_rad_s), {}
            progress(stage=how.value, fraction=1.0)
        if not np.all(np.isfinite(bias)) or np.any(np.abs(bias) > MAX_ABS_GYRO_RAD_S):
            raise CalibrationError(f"calibration produced the bias {bias.tolist()} rad/s (non-finite or beyond "
                                   f"±{MAX_ABS_GYRO_RAD_S:g}); is the segment really at rest, in rad/s?")
        # a model may have learned how this IMU's bias in motion differs from its bias at rest
        rest = _method_calibration(ctx, session)
        extra.update(rest.offset_fields(bias))
        bias = rest.bias_from_rest(bias)
        extra.update(_world_up(ctx, session, segment, rest))
        # the streamer's reply is the bias it then uses (a `none` method's: without the own offset)
        session.gyro_bias_rad_s = ctx.worker.call(session.target, "set_bias", bias)
        _save(ctx, session, ("set_bias", bias))  # replayed through the same streamer: the same bias applied
        return {
            "session_id": session.session_id,
            "method": how.value,
            "gyro_bias": [float(x) for x in session.gyro_bias_rad_s],
            "samples": len(segment.t_ns),
            "quaternion": [float(x) for x in segment.quat_wxyz],
            **extra,
        }

    def done(job: Job) -> None:
        session.calibration = {
            "status": job.status,
            "job_id": job.job_id,
            "gyro_bias": (job.result or {}).get("gyro_bias") if job.status == "done" else session.calibration.get("gyro_bias"),
            "error": job.error,
        }
        _save(ctx, session)

    def queued(job: Job) -> None:
        session.calibration = {**session.calibration, "status": "queued", "job_id": job.job_id, "error": None}

    return ctx.jobs.submit("calibration", run, on_done=done, on_queued=queued)


@router.post(
    "/{session_id}/calibration",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobSubmittedResponse,
    responses={**SESSION_ERRORS, 413: {"model": ErrorResponse, "description": "upload over the size limit"}},
    summary="Calibrate the session's gyro bias from a stationary segment",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/CalibrationRequest"}},
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "required": ["imu"],
                        "properties": {
                            "imu": {"type": "string", "format": "binary", "description": "EuRoC imu0/data.csv"},
                            "quaternion": {
                                "type": "string",
                                "description": "JSON list [w, x, y, z]; default the session's initial quaternion",
                            },
                        },
                    }
                },
            },
        }
    },
)
async def calibrate_session(session: SessionDep, request: Request, ctx: CtxDep) -> JobSubmittedResponse:
    """Upload a segment recorded at rest (true rate zero) with its known orientation → a job.

    - network sessions: the paper's GA calibration (Sec. III-C) through the model; job progress is
      the GA generation and the best fitness so far;
    - classical sessions (and models whose card says `closed-form`): the closed-form bias at rest, the
      mean gyro over the segment (true rate 0).

    The job result's `method` says which: `ga` or `closed-form` (the model card's spelling). When the
    job is done the session uses the bias (`set_bias`) for every later sample.

    ```
    curl -X POST $ORINET_URL/sessions/$SID/calibration -F imu=@rest_imu.csv
    curl -X POST $ORINET_URL/sessions/$SID/calibration -H 'content-type: application/json' \\
         -d '{"samples": [{"t_ns": 0, "gyro": [0.001, 0, 0]}, {"t_ns": 5000000, "gyro": [0.001, 0, 0]}]}'
    ```
    """
    segment = await read_upload(request, session)
    job = submit(ctx, session, segment)
    return JobSubmittedResponse(job_id=job.job_id, status_url=f"/jobs/{job.job_id}")

