"""`/jobs`: the jobs kept; `/jobs/{job_id}`: status, progress and result of calibration, evaluation and
estimate jobs, and cancelling one; the plot of an evaluation (against ground truth) or of an estimate
(roll, pitch, yaw). (An estimate job's CSV: `routes/estimate.py`.)

A finished job's CSV and plot are drawn from arrays the process that ran it holds in memory
(`Job.artifacts`), not from the job's stored record: after a restart, or for a job another replica ran,
they answer 410 `artifact_gone` saying so (`require_artifacts`), while `GET /jobs/{job_id}` still has
the result."""

from __future__ import annotations

import io
import math
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from service.api.errors import ArtifactGone, JobNotReady
from service.api.routes.deps import CtxDep, JobDep
from service.api.runtime.jobs import Job
from service.api.schemas import ErrorResponse, JobResponse, JobsResponse, JobSummary
from service.formats.plotting import plot_errors, plot_quaternions, plot_rpy

router = APIRouter(prefix="/jobs", tags=["jobs"])

PLOT_MAX_POINTS = 10_000  # longer tracks are drawn every k-th sample


def json_safe(obj: Any) -> Any:
    """NaN/inf → None, numpy scalars → Python (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def job_response(job: Job) -> JobResponse:
    return JobResponse(
        job_id=job.job_id,
        kind=job.kind,
        status=job.status,
        progress=json_safe(job.progress),
        result=json_safe(job.result) if job.status == "done" else None,
        error=job.error,
        created_at=job.created_at,
        finished_at=job.finished_at,
    )


def require_done(job: Job, kind: str | tuple[str, ...], artifacts: str, artifact: str) -> None:
    """JobNotReady (409) unless `job` is a finished job of `kind` (or one of several), whose `artifacts`
    ("plots") exist then (`artifact`, "the plot", in the message for a job not done yet)."""
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    if job.kind not in kinds:
        raise JobNotReady(f"{artifacts} exist for {' and '.join(kinds)} jobs only")
    if job.status != "done":
        raise JobNotReady(f"the job is {job.status}; {artifact} exists once it is done")


def require_artifacts(job: Job, keys: tuple[str, ...], artifact: str, resubmit: str) -> None:
    """ArtifactGone (410) when a done job's server-side arrays (`keys` of `Job.artifacts`) are not held:
    the job was read back from the state store (a restart, another replica); `resubmit` says how to get
    `artifact` again."""
    if not all(k in job.artifacts for k in keys):
        raise ArtifactGone(
            f"{artifact} of this {job.kind} job is no longer available: it finished before the server restarted "
            f"(or on another replica), and only its result is kept with the job (GET /jobs/{job.job_id}), not "
            f"its arrays; {resubmit}")


@router.get("", response_model=JobsResponse, summary="Every job kept, newest first")
async def list_jobs(ctx: CtxDep) -> JobsResponse:
    """Queued and running jobs and the last finished ones (`ORINET_MAX_JOBS_KEPT`), without results.

    ```
    curl $ORINET_URL/jobs
    ```
    """
    return JobsResponse(jobs=[
        JobSummary(job_id=j.job_id, kind=j.kind, status=j.status, progress=json_safe(j.progress), error=j.error,
                   created_at=j.created_at, finished_at=j.finished_at, status_url=f"/jobs/{j.job_id}")
        for j in ctx.jobs.list_jobs()
    ])


@router.delete(
    "/{job_id}",
    response_model=JobResponse,
    responses={404: {"model": ErrorResponse, "description": "unknown job"}},
    summary="Cancel a queued or running job; forget a finished one",
)
async def delete_job(ctx: CtxDep, job: JobDep) -> JobResponse:
    """A queued job never starts and a running one stops at its next progress report; either is
    `cancelled` at once and is kept in the list. A finished job (done, failed, cancelled) is forgotten:
    `GET /jobs/{job_id}` answers 404 afterwards. Answers the job's state.

    ```
    curl -X DELETE $ORINET_URL/jobs/$JOB
    ```
    """
    return job_response(ctx.jobs.cancel(job.job_id))


@router.get(
    "/{job_id}",
    response_model=JobResponse,
    responses={404: {"model": ErrorResponse, "description": "unknown job"}},
    summary="A job's status, progress and result",
)
async def get_job(job: JobDep) -> JobResponse:
    """Poll until `status` is `done` (then `result`) or `failed` (then `error`).

    ```
    curl $ORINET_URL/jobs/$JOB
    ```
    """
    return job_response(job)


PlotKind = Literal["quaternions", "errors"]


def render_estimate_plot(job: Job) -> bytes:
    """An estimate job's roll, pitch and yaw in degrees against time (`plot_rpy`)."""
    res = job.artifacts["estimate"]
    step = max(1, math.ceil(len(res.t_ns) / PLOT_MAX_POINTS))
    buf = io.BytesIO()
    source = (job.result or {}).get("input", "estimate")
    plot_rpy(res.t_ns[::step], res.quat_wxyz[::step], buf,
             title=f"{source}: {res.resolved_method or res.method}, roll, pitch, yaw")
    return buf.getvalue()


def render_plot(job: Job, sequence: str | None, kind: PlotKind = "quaternions") -> bytes:
    aligned = job.artifacts["aligned"]
    estimates = job.artifacts["estimates"]
    name = sequence or next(iter(aligned))
    if name not in aligned:
        raise JobNotReady(f"sequence {name!r} is not in this job; it has: {', '.join(aligned)}")
    a = aligned[name]
    step = max(1, math.ceil(len(a.t_ns) / PLOT_MAX_POINTS))
    ests = {m: q[::step] for m, q in estimates[name].items()}
    buf = io.BytesIO()
    if kind == "errors":
        plot_errors(a.t_ns[::step], a.quat_gt_wxyz[::step], ests, buf, title=f"{name}: error vs ground truth")
    else:
        plot_quaternions(a.t_ns[::step], a.quat_gt_wxyz[::step], ests, buf, title=f"{name}: quaternion vs ground truth")
    return buf.getvalue()


@router.get(
    "/{job_id}/plot.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}},
              "description": "an evaluation job: q_w, q_x, q_y, q_z vs time (the paper's Fig. 7), or with "
                             "kind=errors θ_D, tilt and heading error vs time; an estimate job: roll, pitch, "
                             "yaw in degrees vs time"},
        404: {"model": ErrorResponse, "description": "unknown job"},
        409: {"model": ErrorResponse, "description": "not an evaluation or estimate job, or not done; "
                                                     "kind=errors for an estimate (no ground truth)"},
        410: {"model": ErrorResponse, "description": "the job finished before a server restart (or on another "
                                                     "replica): its arrays are not kept; submit it again"},
    },
    summary="An evaluation's quaternions (or errors) against ground truth; an estimate's roll, pitch, yaw",
)
async def get_plot(
    job: JobDep,
    sequence: Annotated[str | None, Query(description="an evaluation's sequence name; default the first")] = None,
    kind: Annotated[PlotKind | None, Query(description="an evaluation's plot: quaternions (Fig. 7, the default) "
                                                       "or errors (θ_D, tilt, heading)")] = None,
) -> Response:
    """An evaluation job: every method's quaternion components (or errors) against ground truth. An
    estimate job (`POST /estimate`): roll, pitch and yaw in degrees against time (the angles of
    `estimate.csv?format=rpy`; aerospace sequence Z-Y'-X'').

    ```
    curl -o plot.png $ORINET_URL/jobs/$JOB/plot.png
    curl -o errors.png "$ORINET_URL/jobs/$JOB/plot.png?kind=errors"
    ```"""
    require_done(job, ("evaluation", "estimate"), "plots", "the plot")
    if job.kind == "estimate":
        if kind == "errors":
            raise JobNotReady("an estimate job has no ground truth: its plot is roll, pitch and yaw (leave out kind)")
        require_artifacts(job, ("estimate",), "the plot", "submit the recording again (POST /estimate)")
        png = await run_in_threadpool(render_estimate_plot, job)
    else:
        require_artifacts(job, ("aligned", "estimates"), "the plot", "submit the evaluation again (POST /evaluate)")
        png = await run_in_threadpool(render_plot, job, sequence, kind or "quaternions")
    return Response(png, media_type="image/png")
