"""OriNet service: orientation from one IMU. The in-process API is `service.Estimator`
(`service/workflows/live.py`); the CLI is `orinet` (`service/cli.py`); the web API `service.api`.

`Estimator` is looked up on first use (PEP 562), so that `import service.<module>` and the CLI's start
do not load the engine.
"""

from __future__ import annotations

__all__ = ["Estimator"]


def __getattr__(name: str):
    if name == "Estimator":
        from service.workflows.live import Estimator

        return Estimator
    raise AttributeError(f"module 'service' has no attribute {name!r}")
