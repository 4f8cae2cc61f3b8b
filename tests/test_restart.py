"""Sessions and jobs across a restart of `orinet serve`, over real sockets.

- SIGTERM, restart on the same SQLite file: the client reconnects to the same id, reads `last_t_ns`,
  resends only the later samples (`Stream.resume`) and gets exactly the quaternions of an uninterrupted
  stream (classical: ≤ 1e-12, in fact equal; the ONNX default model: ≤ 1e-6).
- `kill -9` with four frames in flight (sent, replies not read): after a restart the first frame's
  backlog repeats the last replies, the resend after `last_t_ns` gives the rest; every t_ns exactly once
  (duplicates dropped by t_ns, and they equal the first copy), equal to the uninterrupted stream.
- Jobs: a job running when the server stopped is `failed` ("the server restarted …"), a finished one
  is still readable.
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from benchmarks.load_ws import imu_stream, start_server, stop_server
from service.client import Client, reply_quaternions

REPO = Path(__file__).resolve().parents[1]

Q0 = [0.06, -0.83, -0.02, -0.55]
BIAS = [-0.002229, 0.0207, 0.07635]
N = 1200
CUT = 500


def _env(tmp_path: Path) -> dict[str, str]:
    return {"ORINET_STATE_BACKEND": "sqlite", "ORINET_STATE_PATH": str(tmp_path / "state.sqlite")}


def _methods() -> list[tuple[str, float]]:
    out = [("sins-tilt", 1e-12), ("madgwick", 1e-12), ("fusion", 1e-12)]
    if (REPO / "models" / "DEFAULT").is_file():
        out.append(("orinet", 1e-6))
    return out


def _uninterrupted(base: str, method: str, st) -> tuple[list[int], np.ndarray]:
    with Client(base) as c:
        sid = c.create_session(method, initial_quaternion=Q0, gyro_bias=BIAS).session_id
        with c.stream(sid, frame_samples=100) as s:
            q = s.send(st.t_ns, st.gyro_rad_s, st.accel_m_s2)
            q = q.concat([q, s.flush()])
    return q.t_ns.tolist(), q.quat_wxyz


def _merge(parts) -> tuple[list[int], np.ndarray]:
    """Quaternions by t_ns, each once; a repeated t_ns must carry the same quaternion."""
    seen: dict[int, np.ndarray] = {}
    for q in parts:
        for t, v in zip(q.t_ns.tolist(), np.asarray(q.quat_wxyz), strict=True):
            if t in seen:
                assert np.array_equal(seen[t], v), (t, seen[t], v)
            seen[t] = v
    ts = sorted(seen)
    return ts, np.array([seen[t] for t in ts])


def test_sessions_resume_exactly_after_sigterm_and_a_restart(tmp_path):
    st = imu_stream(N)
    env = _env(tmp_path)
    proc, base = start_server(env)
    sids, heads = {}, {}
    try:
        with Client(base) as c:
            for m, _ in _methods():
                sids[m] = c.create_session(m, initial_quaternion=Q0, gyro_bias=BIAS).session_id
                with c.stream(sids[m], frame_samples=100) as s:
                    heads[m] = s.send(st.t_ns[:CUT], st.gyro_rad_s[:CUT], st.accel_m_s2[:CUT])
    finally:
        assert stop_server(proc) == 0
    proc, base = start_server(env)
    try:
        with Client(base) as c:
            for m, atol in _methods():
                with c.stream(sids[m], frame_samples=100) as s:
                    assert s.last_t_ns == int(st.t_ns[CUT - 1])
                    tail = s.resume(st.t_ns, st.gyro_rad_s, st.accel_m_s2)
                    tail = tail.concat([tail, s.flush()])
                    backlog = s.backlog
                ts, q = _merge([heads[m], backlog, tail])
                ref_t, ref_q = _uninterrupted(base, m, st)
                assert ts == ref_t
                np.testing.assert_allclose(q, ref_q, rtol=0, atol=atol, err_msg=m)
    finally:
        assert stop_server(proc) == 0


@pytest.mark.parametrize("interval_s", ["0", None], ids=["save-every-frame", "write-behind-default"])
def test_a_stream_killed_with_frames_in_flight_resumes_after_kill_9(tmp_path, interval_s):
    """kill -9 right after four frames were sent and one reply read. With `durable_save_interval_s` 0 the
    session's last save is the last frame the server applied (saved before its reply): nothing
    acknowledged is lost. With the default write-behind (1 s) the last save may be older (here: the
    first connection's end, sample CUT − 1, or a later one): the client resends from `last_t_ns` and
    the replies it gets again equal the first ones (`_merge` asserts it)."""
    from websockets.sync.client import connect

    st = imu_stream(N)
    env = _env(tmp_path)
    if interval_s is not None:
        env["ORINET_DURABLE_SAVE_INTERVAL_S"] = interval_s
    proc, base = start_server(env)
    got = []
    try:
        with Client(base) as c:
            sid = c.create_session("sins-tilt", initial_quaternion=Q0, gyro_bias=BIAS).session_id
            with c.stream(sid, frame_samples=100) as s:
                got.append(s.send(st.t_ns[:CUT], st.gyro_rad_s[:CUT], st.accel_m_s2[:CUT]))
        ws = connect(base.replace("http", "ws") + f"/sessions/{sid}/stream", open_timeout=10, max_size=None).__enter__()
        json.loads(ws.recv(timeout=10))
        for a in range(CUT, CUT + 400, 100):
            ws.send(json.dumps({"samples": [{"t_ns": int(st.t_ns[i]), "gyro": st.gyro_rad_s[i].tolist(),
                                             "accel": st.accel_m_s2[i].tolist()} for i in range(a, a + 100)]}))
        first = json.loads(ws.recv(timeout=10))
        got.append(reply_quaternions(first))
    finally:
        proc.kill()  # SIGKILL: no shutdown code runs
        proc.wait(10)
    # replies that reached the client before the kill are acknowledged too: read them, then the
    # connection is gone (whatever the library calls it); at most the three other frames' replies
    late = 0
    while True:
        try:
            msg = ws.recv(timeout=5)
        except Exception:  # noqa: BLE001
            break
        got.append(reply_quaternions(json.loads(msg)))
        late += 1
        assert late <= 3
    proc, base = start_server(env)
    try:
        with Client(base) as c:
            with c.stream(sid, frame_samples=100) as s:
                applied = s.last_t_ns
                if interval_s == "0":
                    assert applied >= int(st.t_ns[CUT + 99])  # at least the frame whose reply we read
                else:  # at least the first connection's end (it wrote its last frame)
                    assert applied >= int(st.t_ns[CUT - 1])
                got.append(s.backlog)
                tail = s.resume(st.t_ns, st.gyro_rad_s, st.accel_m_s2)
                got.append(tail.concat([tail, s.flush()]))
            ts, q = _merge(got)
            ref_t, ref_q = _uninterrupted(base, "sins-tilt", st)
        assert ts == ref_t
        np.testing.assert_allclose(q, ref_q, rtol=0, atol=1e-12)
    finally:
        assert stop_server(proc) == 0


def test_jobs_after_a_restart_running_ones_failed_finished_ones_readable(tmp_path):
    from datetime import UTC, datetime

    from service.api.runtime.durable import RESTARTED, Durability
    from service.api.runtime.jobs import Job
    from service.api.runtime.store import SqliteStore
    from service.api.settings import Settings

    env = _env(tmp_path)
    d = Durability(SqliteStore(env["ORINET_STATE_PATH"]), Settings(state_backend="sqlite"))
    now = datetime.now(UTC)
    d.save_job(Job("run1", "evaluation", status="running", progress={"sequences_done": 1}))
    d.save_job(Job("que1", "calibration", status="queued"))
    d.save_job(Job("done1", "estimate", status="done", result={"samples": 3, "rmse": float("nan")},
                   finished_at=now))
    d.close()
    proc, base = start_server(env)
    try:
        with httpx.Client(base_url=base, timeout=10) as h:
            r = h.get("/jobs/run1").json()
            assert r["status"] == "failed" and r["error"] == RESTARTED.format(status="running")
            assert r["progress"] == {"sequences_done": 1}
            assert h.get("/jobs/que1").json()["error"] == RESTARTED.format(status="queued")
            done = h.get("/jobs/done1").json()
            assert done["status"] == "done" and done["result"] == {"samples": 3, "rmse": None}
            assert {j["job_id"] for j in h.get("/jobs").json()["jobs"]} == {"run1", "que1", "done1"}
    finally:
        assert stop_server(proc) == 0
    proc, base = start_server(env)  # and again: the failed ones stay failed, nothing runs twice
    try:
        with httpx.Client(base_url=base, timeout=10) as h:
            assert h.get("/jobs/run1").json()["status"] == "failed"
            assert h.get("/jobs/done1").json()["status"] == "done"
    finally:
        assert stop_server(proc) == 0
