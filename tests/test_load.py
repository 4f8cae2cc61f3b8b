"""A short load run against a real uvicorn (tests/server.py): `benchmarks/load_ws.py`'s checks, 8 sessions × 5 s.

Each session streams 200 Hz samples in frames of 10 in real time (20 frames/s) with 5 bad frames slipped
in; every t_ns must come back exactly once, in order, every bad frame must get its error frame, and
the quaternions must equal an offline run. The full-size runs and the latency figures are in
BENCHMARKS.md (`benchmarks/load_ws.py`, `benchmarks/bench_sessions.py`); no timing is asserted here.
"""

from __future__ import annotations

import re

import pytest
from server import running_server

from benchmarks import load_ws
from service.api.settings import Settings
from service.core import engine

pytestmark = pytest.mark.slow


def mean_batch(metrics_text: str) -> float:
    """Mean of the worker's batch-size histogram (sessions advanced per engine call) from /metrics."""
    total = float(re.search(r"^orinet_batch_size_sum (\S+)$", metrics_text, re.MULTILINE).group(1))
    count = float(re.search(r"^orinet_batch_size_count (\S+)$", metrics_text, re.MULTILINE).group(1))
    return total / count


def test_eight_network_sessions_for_five_seconds_lose_nothing():
    model = engine.ExactIntegrationModel(window_n=11)
    with running_server(Settings()) as srv:
        srv.ctx.registry.register_model("exact", model)
        report = load_ws.run_load(srv.url, 8, 5.0, "orinet:exact", bad_frames=5,
                                  reference=load_ws.engine_reference(model), atol=1e-12, timeout_s=60)
        metrics = srv.ctx.metrics.render().decode()
        assert srv.ctx.sessions.summary()["sessions"] == 0  # every session deleted by the client
    assert report.problems == []
    s = report.summary()
    assert s["samples_answered"] == 8 * 1000
    assert s["error_frames_got"] == s["error_frames_expected"] == 8 * 5
    assert all(r.window_size == 11 for r in report.results)
    # the sessions of one model were advanced together (cross-session micro-batching), not one by one
    assert mean_batch(metrics) > 1.5


def test_accel_sessions_under_load_equal_offline():
    with running_server(Settings()) as srv:
        report = load_ws.run_load(srv.url, 4, 3.0, "sins-tilt", bad_frames=5,
                                  reference=load_ws.classical_reference, atol=1e-12, timeout_s=60)
    assert report.problems == []
    assert report.summary()["samples_answered"] == 4 * 600
