"""`POST /estimate`: the orientation of an uploaded recording without ground truth, as a job
(`orinet estimate`'s output: `GET /jobs/{job_id}/estimate.csv`)."""

from __future__ import annotations

import io
import tempfile
import zipfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, File, Form, Query, Response, UploadFile, status
from starlette.concurrency import run_in_threadpool

from service.api.routes.deps import CtxDep, JobDep
from service.api.routes.jobs import require_artifacts, require_done
from service.api.runtime.context import AppContext
from service.api.runtime.jobs import Job
from service.api.schemas import ErrorResponse, JobSubmittedResponse
from service.errors import DataFormatError
from service.formats import euroc
from service.formats.estimates import RPY_CONVENTION, OutputFormat, format_estimate
from service.formats.imu_input import ROSBAG1_MAGIC, ImuInput, read_imu_input
from service.workflows import estimation

router = APIRouter(tags=["estimate"])

ROS2_METADATA = "metadata.yaml"


def _safe_name(filename: str | None) -> str:
    base = (filename or "imu.csv").replace("\\", "/").rsplit("/", 1)[-1]
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in base)[:100] or "imu.csv"


def _unpack_ros2(data: bytes, folder: Path, source: str, cap: int) -> Path:
    """A `.zip` of a ROS 2 bag folder, unpacked under `folder` (at most `cap` bytes); the folder that
    holds its metadata.yaml."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = [i for i in zf.infolist() if not i.is_dir()]
            if sum(i.file_size for i in infos) > cap:
                raise DataFormatError(f"the archive unpacks past the {cap}-byte limit", source=source)
            metas = [i for i in infos if i.filename.replace("\\", "/").rsplit("/", 1)[-1] == ROS2_METADATA]
            if len(metas) != 1:
                raise DataFormatError(f"the archive holds {len(metas)} {ROS2_METADATA}; send one ROS 2 bag folder",
                                      source=source)
            zf.extractall(folder)  # zipfile drops absolute paths and '..' from member names
    except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError, EOFError) as exc:
        raise DataFormatError(f"unreadable zip archive ({exc})", source=source) from None
    found = [m.parent for m in folder.rglob(ROS2_METADATA)]
    return found[0]


def parse_upload(data: bytes, filename: str | None, columns: str | None, topic: str | None,
                 max_unpacked_bytes: int | None = None) -> ImuInput:
    """The uploaded recording (an ASL IMU CSV, a CSV with `columns`, a .zip of an ASL sequence or of a
    ROS 2 bag folder, a ROS 1 .bag), read through a temporary folder that is removed afterwards.
    DataFormatError (→ 422) names the upload and the line or message."""
    source = filename or "imu"
    if not data:
        raise DataFormatError("empty upload", source=source)
    cap = euroc.MAX_ZIP_UNCOMPRESSED_BYTES if max_unpacked_bytes is None else int(max_unpacked_bytes)
    with tempfile.TemporaryDirectory(prefix="orinet-estimate-") as tmp:
        folder = Path(tmp)
        name = _safe_name(filename)
        if data.startswith(ROSBAG1_MAGIC):
            path = folder / (name if name.endswith(".bag") else name + ".bag")
            path.write_bytes(data)
        elif data.startswith(b"PK"):
            path = folder / "upload.zip"
            path.write_bytes(data)
            try:
                with zipfile.ZipFile(path) as zf:
                    ros2 = any(n.replace("\\", "/").rsplit("/", 1)[-1] == ROS2_METADATA for n in zf.namelist())
            except (zipfile.BadZipFile, OSError, ValueError) as exc:
                raise DataFormatError(f"unreadable zip archive ({exc})", source=source) from None
            if ros2:
                path = _unpack_ros2(data, folder / "bag", source, cap)
        else:
            path = folder / (name if not name.endswith((".bag", ".zip", ".db3", ".mcap")) else name + ".csv")
            path.write_bytes(data)
        return read_imu_input(path, columns=columns or None, topic=topic or None, max_unpacked_bytes=cap,
                              source=source)


@router.post(
    "/estimate",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobSubmittedResponse,
    responses={
        413: {"model": ErrorResponse, "description": "upload over the size limit"},
        422: {"model": ErrorResponse, "description": "bad file (file and line or message named), unknown method, "
                                                     "bad option, several Imu topics and no topic"},
        503: {"model": ErrorResponse, "description": "too many jobs"},
    },
    summary="Estimate the orientation of an uploaded IMU recording (no ground truth needed)",
)
async def estimate_upload(
    ctx: CtxDep,
    imu: Annotated[UploadFile, File(description="an ASL imu0/data.csv, a CSV with `columns`, a .zip of an ASL "
                                                "sequence or of a ROS 2 bag folder, or a ROS 1 .bag")],
    method: Annotated[str, Form(description="auto (the default model, or a generic filter, vqf-calibrated "
                                            "from the rest's bias or madgwick-calibrated without a rest, when the "
                                            "recording does not look like "
                                            "the model's IMU; the result's warnings say why), orinet (the "
                                            "default model, forced), orinet:NAME or a streamable classical "
                                            "method")] = "auto",
    init: Annotated[str, Form(description="accel (levelled from the accelerometer over the rest, heading 0) "
                                          "or w,x,y,z at the first sample")] = estimation.INIT_ACCEL,
    rest: Annotated[str, Form(description="auto (the rest in the first 40 s), SECONDS (the first SECONDS) "
                                          "or none")] = estimation.REST_AUTO,
    topic: Annotated[str | None, Form(description="the bag's sensor_msgs/Imu topic (when it has several)")] = None,
    columns: Annotated[str | None, Form(description="a CSV's columns in order, e.g. t,gx,gy,gz,ax,ay,az "
                                                    "(t in seconds)")] = None,
) -> JobSubmittedResponse:
    """Upload `imu`, get a job; poll `GET /jobs/{job_id}` (`progress` in samples), then
    `GET /jobs/{job_id}/estimate.csv` (`?format=tum` or `rpy`) and `GET /jobs/{job_id}/plot.png` (roll,
    pitch, yaw against time). The same defaults and the same numbers as `orinet estimate INPUT`
    (`service.workflows.estimation`). The result's `method` is the one asked for, `resolved_method` what ran
    (`orinet:NAME`, the model `orinet` named); `warnings` include a sample rate far from the model's
    training rate.

    ```
    curl -F imu=@../shared/data/euroc/V1_01_easy/mav0/imu0/data.csv $ORINET_URL/estimate
    curl -F imu=@run.bag -F topic=/imu/data -F rest=none $ORINET_URL/estimate
    curl -o v1.csv $ORINET_URL/jobs/$JOB/estimate.csv
    ```
    """
    estimation.parse_init(init)  # bad options are refused before the upload is parsed
    estimation.RestChoice.parse(rest)
    auto = method.strip() == estimation.METHOD_AUTO
    name = estimation.METHOD_AUTO if auto else await run_in_threadpool(ctx.registry.offline_name, method)
    try:
        data = await imu.read()
    finally:
        await imu.close()
    inp = await run_in_threadpool(parse_upload, data, imu.filename, columns, topic, ctx.settings.max_zip_unpacked_bytes)
    job = submit(ctx, inp, name, init, rest)
    return JobSubmittedResponse(job_id=job.job_id, status_url=f"/jobs/{job.job_id}")


def submit(ctx: AppContext, inp: ImuInput, method: str, init: str, rest: str) -> Job:
    def run(job: Job, progress) -> dict:
        total = len(inp.imu)
        progress(done=0, total=total, unit="samples")
        res = estimation.estimate(inp.imu, method, init, rest, source=inp.source,
                                  default_model=ctx.registry.default_model_name(),
                                  progress=lambda done, n: progress(done=done, total=n, unit="samples"))
        job.artifacts["estimate"] = res
        job.artifacts["input_header"] = inp.header_lines()  # + res.header_lines(format), per format asked
        return {**res.metadata(), "input": inp.source, "input_kind": inp.kind.value, "topic": inp.topic,
                "warnings": [*inp.warnings, *res.warnings], "estimate_url": f"/jobs/{job.job_id}/estimate.csv",
                "plot_url": f"/jobs/{job.job_id}/plot.png"}

    return ctx.jobs.submit("estimate", run)


@router.get(
    "/jobs/{job_id}/estimate.csv",
    response_class=Response,
    responses={
        200: {"content": {"text/csv": {}}, "description": "the estimate, one row per input sample"},
        404: {"model": ErrorResponse, "description": "unknown job"},
        409: {"model": ErrorResponse, "description": "not an estimate job, or not done"},
        410: {"model": ErrorResponse, "description": "the job finished before a server restart (or on another "
                                                     "replica): its orientations are not kept; submit it again"},
    },
    summary="An estimate job's orientations (asl, tum or rpy)",
    tags=["jobs"],
)
async def get_estimate_csv(
    job: JobDep,
    format: Annotated[OutputFormat, Query(description="asl: #timestamp [ns],qw,qx,qy,qz; tum: seconds, "
                                                      "tx ty tz qx qy qz qw; rpy: roll, pitch, yaw in degrees, "
                                                      + RPY_CONVENTION)]
    = OutputFormat.ASL,
) -> Response:
    """The orientations, with the `#` header `orinet estimate` writes (its last line names the columns).
    Kept in the memory of the process that ran the job: after a restart, 410 `artifact_gone`.

    ```
    curl -o est.csv $ORINET_URL/jobs/$JOB/estimate.csv
    curl -o est.tum "$ORINET_URL/jobs/$JOB/estimate.csv?format=tum"
    ```"""
    require_done(job, "estimate", "estimate.csv files", "the estimate")
    require_artifacts(job, ("estimate", "input_header"), "the estimate.csv",
                      "submit the recording again (POST /estimate)")
    res = job.artifacts["estimate"]
    header = job.artifacts["input_header"] + res.header_lines(format)
    text = await run_in_threadpool(format_estimate, res.t_ns, res.quat_wxyz, format, header)
    return Response(text, media_type="text/csv; charset=utf-8")
