"""Replicas behind a real HAProxy sharing a real Redis: `benchmarks/replicas.py`
starts redis-server, three `orinet serve` replicas and haproxy on loopback; one replica is killed
(SIGKILL) in the middle of six streams. Its sessions continue on the others from the shared state:
every quaternion once, in order, equal to an uninterrupted stream; no client waits more than 5 s.

Needs the Debian packages redis-server and haproxy (CI installs them: `.ci/run`); skipped otherwise.
"""

from __future__ import annotations

import pytest

from benchmarks import replicas

pytestmark = pytest.mark.skipif(
    bool(replicas.missing_tools()),
    reason=f"{', '.join(replicas.missing_tools())} not installed (apt-get install -y redis-server haproxy)",
)


def test_a_killed_replicas_sessions_continue_on_the_others_without_loss():
    r = replicas.failover(n_replicas=3, n_sessions=6, seconds=4.0)
    assert r["problems"] == [], r
    assert r["streams_on_killed_replica"] >= 1 and r["reconnects"] >= r["streams_on_killed_replica"], r
    assert r["max_client_wait_s"] <= replicas.MAX_WAIT_S, r
