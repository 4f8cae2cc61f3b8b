"""The HTTP and WebSocket routes, one router per resource. `ROUTERS` is what `create_app` includes, in
this order (which is also the order of the paths in the API description):

| module | routes |
|---|---|
| `index` | `GET /` |
| `sessions` | `POST /sessions`, `GET /sessions`, `GET /sessions/{id}`, `DELETE /sessions/{id}` |
| `calibration` | `POST /sessions/{id}/calibration` (a job) |
| `stream` | `WS /sessions/{id}/stream` |
| `jobs` | `GET /jobs`, `GET /jobs/{id}`, `DELETE /jobs/{id}`, `GET /jobs/{id}/plot.png` |
| `evaluate` | `POST /evaluate` (a job) |
| `estimate` | `POST /estimate` (a job), `GET /jobs/{id}/estimate.csv` |
| `models` | `GET /models` |
| `health` | `GET /health` |
| `metrics` | `GET /metrics` |

A route reaches what the service holds (`service.api.runtime`) through the `Annotated` dependencies of
`routes.deps`, and does its work through the typed function API (`service.workflows.evaluation`,
`service.workflows.calibration`, …); its errors are mapped in `service.api.errors`.
"""

from __future__ import annotations

from service.api.routes import (
    calibration,
    estimate,
    evaluate,
    health,
    index,
    jobs,
    metrics,
    models,
    sessions,
    stream,
)

ROUTERS = (
    index.router,
    sessions.router,
    calibration.router,
    stream.router,
    jobs.router,
    evaluate.router,
    estimate.router,
    models.router,
    health.router,
    metrics.router,
)
