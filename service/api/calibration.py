"""Calibration uploads and the calibration job (`POST /sessions/{id}/calibration`).

The segment is recorded at rest: the true body rate is zero and the orientation is the known
quaternion (default: the session's initial one).

- Network sessions (`orinet…`): the paper's GA calibration (Sec. III-C) through the session's model,
  `service.calibration` (progress: GA generation and best fitness).
- Classical sessions: the closed-form bias b = mean over the segment of the measured gyro
  (true rate 0 ⇒ measured = b + noise), progress reported as one step.

When the job is done the bias goes to the session's streamer through the inference worker
(`set_bias`), so it applies from the next sample on.
"""

from __future__ import annotations

import importlib
import inspect
import json
from dataclasses import dataclass

import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException

from service.api.schemas import MAX_ABS_GYRO_RAD_S, CalibrationRequest
from service.api.state import AppContext, Job, Session
from service.core import quaternion as quat
from service.errors import CalibrationError, DataFormatError, ModelError, SessionError
from service.formats.euroc import read_imu_csv


@dataclass(frozen=True)
class Segment:
    """A stationary segment: t_ns (K,) int64, gyro_rad_s (K, 3), accel_m_s2 (K, 3) or None, quat_wxyz (4,)."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray | None
    quat_wxyz: np.ndarray


def _quaternion(value, session: Session, source: str) -> np.ndarray:
    if value is None:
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
        d = np.diff(t)
        if np.any(d <= 0):
            k = int(np.nonzero(d <= 0)[0][0]) + 1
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
            imu, _warnings = read_imu_csv(await upload.read(), source=name)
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
    span_s = float(t[-1] - t[0]) * 1e-9  # ns → s
    if span_s > limit_s:
        raise CalibrationError(
            f"the segment spans {span_s:.2f} s, over the {limit_s:g} s limit (ORINET_CALIBRATION_MAX_SECONDS); "
            "upload only the stationary part"
        )
    if session.needs_accel and a is None:
        raise CalibrationError(f"method {session.method.name!r} needs accel in the calibration samples")
    return Segment(t, g, a, q)


def closed_form_bias(segment: Segment) -> np.ndarray:
    """Bias at rest (true rate 0): the mean measured gyro, rad/s (3,)."""
    return np.mean(segment.gyro_rad_s, axis=0)


def _ga_bias(ctx: AppContext, session: Session, segment: Segment, progress) -> tuple[np.ndarray, dict]:
    try:
        cal = importlib.import_module("service.calibration")
    except ModuleNotFoundError as exc:
        if exc.name != "service.calibration":
            raise
        raise ModelError("GA calibration is not available (service.calibration is not installed)") from None
    model = ctx.registry.model(session.method.model_name)
    return cal_run(cal, model, segment, progress)


def cal_run(cal, model, segment: Segment, progress) -> tuple[np.ndarray, dict]:
    """Call `service.calibration`'s segment calibration; returns (bias (3,), extra result fields)."""
    fn = cal.calibrate_segment
    kwargs = {}
    if "accel_m_s2" in inspect.signature(fn).parameters:
        kwargs["accel_m_s2"] = segment.accel_m_s2
    res = fn(model, segment.t_ns, segment.gyro_rad_s, segment.quat_wxyz, progress=progress, **kwargs)
    bias = np.asarray(getattr(res, "gyro_bias_rad_s", res), dtype=float).reshape(3)
    extra = {}
    for k in ("best_fitness", "generations"):
        if hasattr(res, k):
            v = getattr(res, k)
            extra[k] = float(v) if k == "best_fitness" else int(v)
    return bias, extra


def _card_says_closed_form(ctx: AppContext, session: Session) -> bool:
    """A model whose card says `calibration_method` `closed-form` (variant `tilt`: its physics path is
    calibrated integration, and the GA's bias was worse for it; README "Decisions"). In-memory models
    without a card get the GA."""
    card = getattr(ctx.registry.model(session.method.model_name), "card", None)
    return getattr(card, "calibration_method", "ga") == "closed-form"


def _world_up(ctx: AppContext, session: Session, segment: Segment) -> dict:
    """For a model that takes the world up (variant `tilt`): measure it over the segment (the mean of
    q ⊗ (R_a·a) ⊗ q*, `segment.world_up_from_segment`) and give it to the session, which accepts it
    only before its first sample. Returns the result fields `world_up` and `world_up_applied`."""
    if not session.method.is_network:
        return {}
    card = getattr(ctx.registry.model(session.method.model_name), "card", None)
    if not getattr(card, "takes_world_up", False) or segment.accel_m_s2 is None:
        return {}
    from service.core.alignment import AlignedSequence
    from service.core.segment import world_up_from_segment

    k = len(segment.t_ns)
    q = np.broadcast_to(quat.normalize(segment.quat_wxyz), (k, 4))
    seg = AlignedSequence("upload", segment.t_ns, segment.gyro_rad_s, segment.accel_m_s2, q)
    up = world_up_from_segment(seg, float(segment.t_ns[-1] - segment.t_ns[0]) * 1e-9, card.accel_align_rotvec_rad())
    try:
        ctx.worker.call(session.target, "set_world_up", up)
    except SessionError as exc:  # samples already streamed: the frame stays as it was
        return {"world_up": [float(v) for v in up], "world_up_applied": False, "world_up_note": str(exc)}
    return {"world_up": [float(v) for v in up], "world_up_applied": True}


def submit(ctx: AppContext, session: Session, segment: Segment) -> Job:
    """Queue the calibration job; the session's `calibration` status follows it."""

    def run(job: Job, progress) -> dict:
        session.calibration = {**session.calibration, "status": "running"}
        if session.method.is_network and not _card_says_closed_form(ctx, session):

            def on_generation(generation: int, best_fitness: float) -> None:
                progress(generation=int(generation), best_fitness=float(best_fitness))

            bias, extra = _ga_bias(ctx, session, segment, on_generation)
            how = "ga"
        else:
            bias, extra = closed_form_bias(segment), {}
            progress(stage="closed_form", fraction=1.0)
            how = "closed_form"
        if not np.all(np.isfinite(bias)) or np.any(np.abs(bias) > MAX_ABS_GYRO_RAD_S):
            raise CalibrationError(f"calibration produced the bias {bias.tolist()} rad/s (non-finite or beyond "
                                   f"±{MAX_ABS_GYRO_RAD_S:g}); is the segment really at rest, in rad/s?")
        extra.update(_world_up(ctx, session, segment))
        ctx.worker.call(session.target, "set_bias", bias)
        session.gyro_bias_rad_s = bias.copy()
        return {
            "session_id": session.session_id,
            "method": how,
            "gyro_bias": [float(x) for x in bias],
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

    def queued(job: Job) -> None:
        session.calibration = {**session.calibration, "status": "queued", "job_id": job.job_id, "error": None}

    return ctx.jobs.submit("calibration", run, on_done=done, on_queued=queued)
