"""The stall watchdog: an inference round past `ORINET_INFERENCE_STALL_ABORT_S` is
given up. The session whose frame was in it gets an error frame `stalled`, is put back at its last
saved state (`last_t_ns` unchanged) and, once the client resends, ends exactly as an uninterrupted
stream; a session queued behind the stall is served by the new inference thread at once, and
`/health` is 200 again.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
from server import recv_json, running_server, ws_connect
from test_faults import FlakyExact, batch, create, offline_exact

from benchmarks.load_ws import imu_stream
from service.api.settings import Settings


@pytest.mark.parametrize("interval_s", [0.0, 30.0], ids=["save-every-frame", "write-behind"])
def test_a_stalled_round_is_given_up_the_session_gets_stalled_and_resumes_exactly(interval_s):
    """With saves before every reply the session goes back to the frame answered last (sample 19); with
    write-behind (an interval longer than the test) to its last save, the session's creation
    (`last_t_ns` null): the client resends everything after `last_t_ns` and the replies it gets again
    equal the first ones."""
    model = FlakyExact()
    stream = imu_stream(40)
    settings = Settings(inference_stall_s=0.3, inference_stall_abort_s=1.0, durable_save_interval_s=interval_s)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        s.ctx.registry.register_model("stall", model)
        sid = create(c, "orinet:stall")
        other = create(c, "sins")
        with ws_connect(s, sid) as ws, ws_connect(s, other) as ws2:
            recv_json(ws), recv_json(ws2)
            ws.send(batch(stream, 0, 20))
            got = recv_json(ws)["quaternions"]
            model.delay_s = 6.0  # one window call hangs for 6 s: past the 1 s bound
            t0 = time.monotonic()
            ws.send(batch(stream, 20, 30))
            time.sleep(0.2)
            ws2.send(batch(stream, 0, 3))  # queued behind the stalled round
            err = recv_json(ws, timeout_s=10)
            waited = time.monotonic() - t0
            assert err["error"] == "stalled", err
            saved = int(stream.t_ns[19]) if interval_s == 0 else None
            assert f"(last_t_ns {saved})" in err["detail"]
            assert 1.0 <= waited < 3.0, waited
            assert len(recv_json(ws2, timeout_s=3)["quaternions"]) == 3  # the new thread served it
            assert s.ctx.worker.replaced == 1
            assert c.get("/health").status_code == 200
            assert c.get(f"/sessions/{sid}").json()["last_t_ns"] == saved
            model.delay_s = 0.0
            ws.send(batch(stream, 20 if saved else 0, 40))  # the client resends after last_t_ns
            again = recv_json(ws)["quaternions"]
            ws.send('{"flush": true}')
            again += recv_json(ws)["quaternions"]
    by_t = {g["t_ns"]: g["q"] for g in again}
    for g in got:  # a quaternion emitted twice is the same both times
        assert by_t.setdefault(g["t_ns"], g["q"]) == g["q"]
    assert sorted(by_t) == stream.t_ns.tolist()
    np.testing.assert_allclose([by_t[t] for t in sorted(by_t)], offline_exact(stream, 40), rtol=0, atol=1e-12)
