"""The app context: what one app holds between requests (settings, metrics, the method registry, the
inference worker, the session and job tables), built once by `create_app` and reached by the routes
through `service.api.routes.deps`.

Threads: the event loop (HTTP + WebSocket handlers), the AnyIO thread pool (sync endpoints), the
job pool (`runtime.jobs`), and the inference worker (`runtime.worker`). Session and job tables are
guarded by locks; a session's streamer is only ever called by the inference worker.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from service.api.runtime.durable import Durability
from service.api.runtime.jobs import JobStore
from service.api.runtime.methods import MethodRegistry
from service.api.runtime.metrics import Metrics
from service.api.runtime.sessions import SessionStore
from service.api.runtime.worker import InferenceWorker
from service.api.settings import Settings


@dataclass
class AppContext:
    settings: Settings
    metrics: Metrics
    registry: MethodRegistry
    worker: InferenceWorker
    sessions: SessionStore
    jobs: JobStore
    durable: Durability | None = None
    started_s: float = field(default_factory=time.monotonic)

    @staticmethod
    def build(settings: Settings) -> AppContext:
        metrics = Metrics()
        registry = MethodRegistry(settings.model)
        worker = InferenceWorker(metrics, settings.worker_max_batch, batch_push=registry.batch_push,
                                 round_samples=settings.worker_round_samples)
        ctx = AppContext(
            settings=settings,
            metrics=metrics,
            registry=registry,
            worker=worker,
            sessions=SessionStore(settings, registry, metrics),
            jobs=JobStore(settings, metrics),
        )
        ctx.durable = ctx.sessions.durable = ctx.jobs.durable = Durability.open(settings)
        return ctx
