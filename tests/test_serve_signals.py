"""`orinet serve` stopped by SIGTERM (`kill`, `docker stop`, make forwarding it) or SIGINT (Ctrl-C) exits 0.

uvicorn re-raises the stop signal after its graceful shutdown; without `serve._stop_signals_exit_0` the
process died of it (status −15, i.e. 143 in a shell: `make: *** [Makefile:18: serve] Error 143`).
"""

from __future__ import annotations

import signal

import pytest

from benchmarks.load_ws import start_server


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_serve_exits_0_on_a_stop_signal(tmp_path, sig):
    log = tmp_path / "server.log"
    proc, _base = start_server(log=log, log_level="info")
    try:
        proc.send_signal(sig)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    text = log.read_text()
    assert rc == 0, (rc, text[-2000:])
    assert "Application shutdown complete" in text and "Traceback" not in text, text[-2000:]
