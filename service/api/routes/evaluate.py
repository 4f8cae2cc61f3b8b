"""`POST /evaluate`: score methods on an uploaded EuRoC sequence, as a job (`orinet evaluate`'s rows)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, UploadFile, status
from starlette.concurrency import run_in_threadpool

from service.api.routes.deps import CtxDep
from service.api.runtime.context import AppContext
from service.api.runtime.jobs import Job
from service.api.runtime.methods import ORINET
from service.api.schemas import ErrorResponse, JobSubmittedResponse
from service.errors import ConfigError, DataFormatError
from service.formats.euroc import Sequence, file_stem, sequence_from_bytes, sequence_from_zip, sequence_name
from service.paths import models_dir
from service.workflows import evaluation

router = APIRouter(tags=["evaluate"])

# The default model and the classical methods the service can recommend over it (leaderboard.advisory
# names madgwick-calibrated on EuRoC), so that a default evaluation shows what a session's advisory says.
DEFAULT_METHODS = "orinet,madgwick-calibrated,sins-calibrated,sins-tilt"
MAX_CALIB_SECONDS = 60.0


def plan_methods(ctx: AppContext, methods: str | None) -> tuple[list[str], list[str]]:
    """Validated method names and warnings. Without `methods`, the default list drops `orinet` when no
    default model is installed (with a warning); an explicit `orinet` then is a 422."""
    warnings: list[str] = []
    explicit = methods is not None and methods.strip() != ""
    names = [m.strip() for m in (methods if explicit else DEFAULT_METHODS).split(",") if m.strip()]
    out: list[str] = []
    for name in names:
        if evaluation.is_model_method(name):
            if not explicit and name == ORINET and ctx.registry.default_model_name() is None:
                warnings.append("no default model is installed: 'orinet' was left out of the default methods")
                continue
            name = ctx.registry.offline_name(name)  # ModelError / ConfigError → 422 with the valid names
        out.append(name)
    return evaluation.expand_methods(out, models_dir()), warnings


def _without_calibration(ctx: AppContext, names: list[str], warnings: list[str], explicit: bool) -> list[str]:
    """For `calib_seconds=0`: the methods that need a calibration refused (explicit) or dropped with a
    warning (the default list); ConfigError when none is left."""
    needs = [n for n in names if ctx.registry.needs_calibration(n)]
    if needs and explicit:
        raise ConfigError(f"calib_seconds=0 means no calibration, and {', '.join(needs)} need(s) one: "
                          "give calib_seconds > 0 or leave them out")
    if needs:
        warnings.append(f"calib_seconds=0 (no calibration): {', '.join(needs)} left out of the default methods")
    left = [n for n in names if n not in needs]
    if not left:
        raise ConfigError("calib_seconds=0 leaves no method to run: give calib_seconds > 0 or uncalibrated methods")
    return left


async def _read(upload: UploadFile | None) -> bytes | None:
    if upload is None:
        return None
    try:
        return await upload.read()
    finally:
        await upload.close()


def parse_sequence(imu: bytes | None, gt: bytes | None, archive: bytes | None,
                   imu_name: str, gt_name: str, archive_name: str, seq_name: str | None,
                   max_unpacked_bytes: int | None = None) -> Sequence:
    """The uploaded sequence; DataFormatError (→ 422) names the file and line.

    Its name: `seq_name` (the form field `name`), else for an archive the folder above `mav0` in it
    (or the archive's file name when that is not generic), else the IMU file's stem when it is not
    `data` (nor another generic name, `euroc.GENERIC_NAMES`), else `sequence`."""
    if archive is not None:
        if imu is not None or gt is not None:
            raise DataFormatError("send either 'archive' or the two files 'imu' and 'groundtruth', not both",
                                  source="upload")
        seq = sequence_from_zip(archive, name=archive_name, max_unpacked_bytes=max_unpacked_bytes)
        if seq_name:
            seq.name = seq_name
        return seq
    if imu is None or gt is None:
        missing = [n for n, v in (("imu", imu), ("groundtruth", gt)) if v is None]
        raise DataFormatError(
            f"missing multipart file field(s) {', '.join(missing)}: send 'imu' (imu0/data.csv) and "
            "'groundtruth' (state_groundtruth_estimate0/data.csv), or 'archive' (a .zip of a sequence folder)",
            source="upload",
        )
    return sequence_from_bytes(imu, gt, name=sequence_name(seq_name, file_stem(imu_name)),
                               imu_source=imu_name, gt_source=gt_name)


@router.post(
    "/evaluate",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobSubmittedResponse,
    responses={
        413: {"model": ErrorResponse, "description": "upload over the size limit"},
        422: {"model": ErrorResponse, "description": "bad file (file and line named), unknown method, bad option"},
        503: {"model": ErrorResponse, "description": "too many jobs"},
    },
    summary="Evaluate methods on an uploaded EuRoC sequence",
)
async def evaluate_upload(
    ctx: CtxDep,
    imu: Annotated[UploadFile | None, File(description="EuRoC mav0/imu0/data.csv")] = None,
    groundtruth: Annotated[UploadFile | None, File(description="EuRoC mav0/state_groundtruth_estimate0/data.csv")] = None,
    archive: Annotated[UploadFile | None, File(description="a .zip of one sequence folder (instead of the two files)")] = None,
    methods: Annotated[str | None, Form(description=f"comma list; default {DEFAULT_METHODS}")] = None,
    calib_seconds: Annotated[float, Form(description="calibration segment at the start, s; 0 = no calibration "
                                                     "(the uncalibrated methods and the models only)")] = 2.0,
    calibration: Annotated[Literal["gt", "rest", "none"], Form(
        description="gt (the benchmark's: bias = measured − true rate over the first calib_seconds of the "
                    "ground-truth span), rest (the IMU alone: bias and up from a rest found in the first 40 s "
                    "of the recording; a recording without one fails the job with the reason) or none (the IMU "
                    "alone from its first sample: no bias measured; calibrated filters run with 0, a model with "
                    "its card's IMU bias)")] = "gt",
    name: Annotated[str | None, Form(description="sequence name for the rows; default from the file name")] = None,
) -> JobSubmittedResponse:
    """Upload `imu` + `groundtruth` (or `archive`), get a job whose result is `{rows, warnings}` (the rows
    of `orinet evaluate --json`: Tables IV and V per method, then a mean row per method); then
    `GET /jobs/{job_id}/plot.png` draws the quaternion components against ground truth.

    ```
    D=../shared/data/euroc/V1_01_easy/mav0
    curl -F imu=@$D/imu0/data.csv -F groundtruth=@$D/state_groundtruth_estimate0/data.csv \\
         -F methods=sins-calibrated,sins-tilt -F calib_seconds=2 $ORINET_URL/evaluate
    ```

    `calib_seconds=0` means no calibration, as `orinet evaluate --calib-seconds 0`: the models run on
    the gyro as recorded (no bias, up +z of the ground-truth frame) and the uncalibrated classical
    methods run as always. The methods that need a calibration (`*-calibrated`, `sins-tilt`) cannot
    run without one: named explicitly in `methods` they are refused here, before any upload is parsed
    (422 `bad_option`, naming them); from the default list they are left out with a warning in the
    job's `warnings`.
    """
    if not (math.isfinite(calib_seconds) and 0 <= calib_seconds <= MAX_CALIB_SECONDS):
        raise ConfigError(f"calib_seconds must be in [0, {MAX_CALIB_SECONDS:g}] s (0 = no calibration), "
                          f"got {calib_seconds}")
    names, warnings = await run_in_threadpool(plan_methods, ctx, methods)
    if calib_seconds == 0:
        names = _without_calibration(ctx, names, warnings, explicit=methods is not None and methods.strip() != "")
    imu_b, gt_b, zip_b = await _read(imu), await _read(groundtruth), await _read(archive)
    seq = await run_in_threadpool(
        parse_sequence, imu_b, gt_b, zip_b,
        (imu.filename if imu is not None else None) or "imu",
        (groundtruth.filename if groundtruth is not None else None) or "groundtruth",
        (archive.filename if archive is not None else None) or "archive.zip",
        name,
        ctx.settings.max_zip_unpacked_bytes,
    )
    job = submit(ctx, seq, names, calib_seconds, warnings, calibration)
    return JobSubmittedResponse(job_id=job.job_id, status_url=f"/jobs/{job.job_id}")


def submit(ctx: AppContext, seq: Sequence, names: list[str], calib_seconds: float, warnings: list[str],
           calibration: str = "gt") -> Job:
    def run(job: Job, progress) -> dict:
        # in samples (every method scores the sequence's ground-truth span once), not in runs
        total = len(names) * evaluation.scored_samples(seq)

        def on_step(sequence: str, method: str, done: int, all_samples: int) -> None:
            progress(method=method, done=done, total=all_samples, unit="samples")

        progress(done=0, total=total, unit="samples")
        result = evaluation.evaluate([seq], names, calib_seconds, progress=on_step, models_dir=models_dir(),
                                     calibration=calibration)
        progress(done=total, total=total, method=None)
        job.artifacts["aligned"] = result.aligned
        job.artifacts["estimates"] = result.estimates
        return {"rows": result.rows, "warnings": [*warnings, *seq.warnings, *result.warnings], "sequence": seq.name,
                "calibration": calibration}

    return ctx.jobs.submit("evaluation", run)
