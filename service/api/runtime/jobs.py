"""Calibration, evaluation and estimate jobs: a thread pool, and the table of jobs with their status,
progress and result (the routes poll it through `GET /jobs/{job_id}`, list it through `GET /jobs`).

What a job does is the route's business (`routes/calibration.py`, `routes/evaluate.py`,
`routes/estimate.py`): it hands `JobStore.submit` a function `fn(job, progress) -> result`.

Cancelling (`JobStore.cancel`, `DELETE /jobs/{job_id}`): a queued job never starts; a running one stops
at its next `progress(...)` report (which raises `JobCancelled` inside the job), and a job asked to stop
never becomes `done`, even when it ends first. Its status is `cancelled` at once either way.
"""

from __future__ import annotations

import concurrent.futures
import logging
import secrets
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from service.api.errors import Busy, UnknownJob, message_of
from service.api.runtime.metrics import Metrics
from service.api.settings import Settings
from service.errors import OriNetError

log = logging.getLogger("orinet.api")


def _now() -> datetime:
    return datetime.now(UTC)


@dataclass
class Job:
    job_id: str
    kind: str  # "calibration" | "evaluation" | "estimate"
    status: str = "queued"  # queued | running | done | failed | cancelled
    progress: dict = field(default_factory=dict)
    result: dict | None = None
    error: str | None = None
    created_at: datetime = field(default_factory=_now)
    finished_at: datetime | None = None
    artifacts: dict = field(default_factory=dict)  # server-side only (e.g. the arrays behind plot.png)
    cancel_requested: threading.Event = field(default_factory=threading.Event, repr=False)
    future: concurrent.futures.Future | None = field(default=None, repr=False)
    on_done: Callable[[Job], None] | None = field(default=None, repr=False)

    @property
    def finished(self) -> bool:
        return self.status in FINISHED


FINISHED = ("done", "failed", "cancelled")
ProgressFn = Callable[..., None]


class JobCancelled(Exception):
    """Raised inside a job by its `progress` callback once the job was asked to stop."""


class JobStore:
    """Runs jobs in a thread pool; keeps the last `max_jobs_kept` finished ones."""

    def __init__(self, settings: Settings, metrics: Metrics):
        self._settings = settings
        self._metrics = metrics
        self._pool = concurrent.futures.ThreadPoolExecutor(settings.job_workers, thread_name_prefix="orinet-job")
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.Lock()
        self.durable: Any = None  # runtime.durable.Durability, set by the app context; None: memory only

    def _save(self, job: Job) -> None:
        if self.durable is not None:
            try:
                self.durable.save_job(job)
            except Exception:  # the job goes on; only its record after a restart is older
                log.exception("job %s: could not save its state", job.job_id)

    def adopt(self, job: Job) -> None:
        """Keep a job read back from the durable store (`Durability.recover_jobs`)."""
        with self._lock:
            self._jobs[job.job_id] = job
            self._trim()

    def pending(self) -> int:
        with self._lock:
            return sum(1 for j in self._jobs.values() if j.status in ("queued", "running"))

    def list_jobs(self) -> list[Job]:
        """Every job kept, newest first."""
        with self._lock:
            return list(reversed(self._jobs.values()))

    def cancel(self, job_id: str) -> Job:
        """Stop a queued or running job (module docstring), or forget a finished one; returns the job.
        UnknownJob when there is none."""
        job = self.get(job_id)
        with self._lock:
            if job.finished:
                self._jobs.pop(job_id, None)
                if self.durable is not None:
                    self.durable.forget_job(job_id)
                return job
            job.cancel_requested.set()
            job.status = "cancelled"
            never_started = job.future is not None and job.future.cancel()
        if never_started:
            self._finish(job)
        else:
            self._save(job)
        return job

    def submit(
        self,
        kind: str,
        fn: Callable[[Job, ProgressFn], dict],
        on_done: Callable[[Job], None] | None = None,
        on_queued: Callable[[Job], None] | None = None,
    ) -> Job:
        """Queue `fn(job, progress)`; its return value becomes `job.result`, an exception `job.error`.

        `on_queued(job)` runs before the job can start, `on_done(job)` after it ended."""
        with self._lock:
            busy = sum(1 for j in self._jobs.values() if j.status in ("queued", "running"))
            if busy >= self._settings.max_pending_jobs:
                raise Busy(
                    f"{busy} jobs are queued or running (limit {self._settings.max_pending_jobs}); retry later"
                )
            job = Job(job_id=secrets.token_urlsafe(18), kind=kind, on_done=on_done)
            self._jobs[job.job_id] = job
            self._trim()
        self._save(job)
        if on_queued is not None:
            on_queued(job)
        job.future = self._pool.submit(self._run, job, fn)
        return job

    def _trim(self) -> None:
        finished = [k for k, j in self._jobs.items() if j.finished]
        for k in finished[: max(0, len(self._jobs) - self._settings.max_jobs_kept)]:
            del self._jobs[k]
            if self.durable is not None:
                self.durable.forget_job(k)

    def _run(self, job: Job, fn: Callable[[Job, ProgressFn], dict]) -> None:
        with self._lock:
            cancelled = job.cancel_requested.is_set()  # cancelled as it was about to start
            if not cancelled:
                job.status = "running"
        if cancelled:
            self._finish(job)
            return
        self._save(job)

        def progress(**fields: Any) -> None:
            if job.cancel_requested.is_set():
                raise JobCancelled(job.job_id)
            job.progress = {**job.progress, **fields}

        try:
            result = fn(job, progress)
            with self._lock:
                if job.cancel_requested.is_set():
                    raise JobCancelled(job.job_id)
                job.result = result
                job.status = "done"
        except JobCancelled:
            log.info("job %s (%s) cancelled", job.job_id, job.kind)
            job.status = "cancelled"
            job.artifacts.clear()
        except Exception as exc:
            if isinstance(exc, OriNetError):
                log.info("job %s (%s) failed: %s", job.job_id, job.kind, exc)
            else:
                log.exception("job %s (%s) failed", job.job_id, job.kind)
            job.error = message_of(exc)
            job.status = "cancelled" if job.cancel_requested.is_set() else "failed"
        self._finish(job)

    def _finish(self, job: Job) -> None:
        """Stamp the end, count it, run the completion hook (never under the lock: it may call back)."""
        job.finished_at = _now()
        self._save(job)
        self._metrics.jobs.labels(job.kind, job.status).inc()
        if job.on_done is not None:
            try:
                job.on_done(job)
            except Exception:
                log.exception("job %s: completion hook failed", job.job_id)

    def get(self, job_id: str) -> Job:
        j = self._jobs.get(job_id)
        if j is None and self.durable is not None:
            j = self.durable.load_job(job_id)  # another replica's job, in a shared store
        if j is None:
            raise UnknownJob(
                "unknown job id (never submitted, or dropped from the finished-job history; with "
                "ORINET_STATE_BACKEND=memory also when the service restarted)"
            )
        return j

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
