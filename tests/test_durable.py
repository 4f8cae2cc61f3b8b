"""Durable sessions: a session saved after some frames and restored into a fresh session
table (another process, another replica) continues with the very same quaternions as an uninterrupted
stream, for every streamable method; the SQLite and memory stores; the access log's session ids.

The restart / `kill -9` tests over real sockets are in `tests/test_restart.py`; the stall watchdog in
`tests/test_watchdog.py`; replicas behind HAProxy with Redis in `tests/test_replicas.py`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.load_ws import imu_stream
from benchmarks.session_table import BIAS, Q0, push_frame, session_table
from service.api.runtime.durable import short_id
from service.api.runtime.middleware import mask_secrets
from service.api.runtime.store import MemoryStore, SqliteStore
from service.api.settings import Settings
from service.core.streaming import Emitted, Samples

REPO = Path(__file__).resolve().parents[1]


def _frames(n: int, size: int):
    st = imu_stream(n)
    for a in range(0, n, size):
        yield Samples(st.t_ns[a:a + size], st.gyro_rad_s[a:a + size], st.accel_m_s2[a:a + size])


def _run(table, sid_or_spec, frames, save=True):
    s = table.create(**sid_or_spec) if isinstance(sid_or_spec, dict) else table.get(sid_or_spec)
    outs = []
    for f in frames:
        out, op = push_frame(s, f)
        outs.append(out)
        if save:
            table.durable.save(s, [], op)
    return s, Emitted.concat(outs)


METHODS = ["sins", "sins-calibrated", "sins-tilt", "madgwick", "madgwick-calibrated", "fusion", "fusion-calibrated", "vqf",
           "vqf-calibrated"]


def _specs():
    for m in METHODS:
        yield pytest.param({"method": m, "initial_quaternion": Q0, "gyro_bias_rad_s": BIAS, "gate": None}, id=m)
        yield pytest.param({"method": m, "initial_quaternion": None, "gyro_bias_rad_s": None, "gate": None,
                            "auto_calibrate_s": 0.3}, id=f"{m}-autostart")
    if (REPO / "models" / "DEFAULT").is_file():
        yield pytest.param({"method": "orinet", "initial_quaternion": Q0, "gyro_bias_rad_s": BIAS, "gate": None},
                           id="orinet")
        yield pytest.param({"method": "orinet", "initial_quaternion": None, "gyro_bias_rad_s": None, "gate": None},
                           id="orinet-autostart")  # nothing measured: its card's none method (core.no_rest)
        yield pytest.param({"method": "orinet", "initial_quaternion": Q0, "gyro_bias_rad_s": None, "gate": None},
                           id="orinet-nothing-measured")


@pytest.mark.parametrize("spec", list(_specs()))
def test_a_restored_session_continues_bit_for_bit(spec, tmp_path):
    """Stream 600 samples in frames of 37; save after each; at sample 370 a fresh table (a new process)
    reads the session back from the SQLite file and streams the rest: the quaternions equal one
    uninterrupted stream's exactly (classical) or within 1e-12 (ONNX: the same batch shapes here)."""
    frames = list(_frames(600, 37))
    whole_table = session_table(MemoryStore())
    _, whole = _run(whole_table, spec, frames, save=False)

    store = SqliteStore(tmp_path / "state.sqlite")
    first, head = _run(session_table(store), spec, frames[:10])
    sid = first.session_id
    store.close()
    store2 = SqliteStore(tmp_path / "state.sqlite")
    again = session_table(store2)
    restored, rest = _run(again, sid, frames[10:])
    assert restored is not first and restored.last_t_ns == int(frames[-1].t_ns[-1])
    got = Emitted.concat([head, rest])
    assert got.t_ns.tolist() == whole.t_ns.tolist()
    atol = 1e-12 if spec["method"].startswith("orinet") else 0.0
    np.testing.assert_allclose(got.quat_wxyz, whole.quat_wxyz, rtol=0, atol=atol)
    flushed = restored.streamer.flush()
    ref = whole_table.all()[0].streamer.flush()
    np.testing.assert_allclose(flushed.quat_wxyz, ref.quat_wxyz, rtol=0, atol=atol)
    assert restored.samples_in == 600 and restored.durable["seq"] == len(frames) + 1  # + the save at create


def test_unknown_and_deleted_sessions_are_not_restored(tmp_path):
    store = SqliteStore(tmp_path / "s.sqlite")
    table = session_table(store)
    s = table.create("sins", Q0, None, None)
    assert store.get_session(s.session_id) is not None
    table.remove(s.session_id)
    assert store.get_session(s.session_id) is None
    from service.api.errors import UnknownSession

    with pytest.raises(UnknownSession):
        session_table(store).get(s.session_id)


def test_session_ids_are_hashed_in_log_lines():
    sid = "Qm9vb29vb29vb29vb29vb29vb29vb29vb29v"
    line = mask_secrets(f'127.0.0.1:5 - "GET /sessions/{sid}/stream?token=abc HTTP/1.1" 101')
    assert sid not in line and "abc" not in line
    assert line == f'127.0.0.1:5 - "GET /sessions/{short_id(sid)}/stream?token=*** HTTP/1.1" 101'
    assert mask_secrets("GET /sessions HTTP/1.1") == "GET /sessions HTTP/1.1"


@pytest.mark.parametrize("method", ["sins-tilt", "madgwick", "fusion"])
def test_frames_noted_between_saves_are_written_by_the_next_save(method, tmp_path):
    """Write-behind (`Durability.note`, then one `save`): 16 frames of 37, a save after every 5th only; a
    fresh table restores the last save (frame 15) and streams frames 16… : equal to one uninterrupted
    stream, bit for bit (fusion's state cannot be read: its noted ops are all logged and replayed, in order)."""
    spec = {"method": method, "initial_quaternion": Q0, "gyro_bias_rad_s": BIAS, "gate": None}
    frames = list(_frames(600, 37))
    _, whole = _run(session_table(MemoryStore()), spec, frames, save=False)
    store = SqliteStore(tmp_path / "state.sqlite")
    table = session_table(store)
    s = table.create(**spec)
    outs = []
    for k, f in enumerate(frames[:16]):
        out, op = push_frame(s, f)
        outs.append(out)
        table.durable.note(s, [], op)
        assert table.durable.dirty(s)
        if (k + 1) % 5 == 0:
            table.durable.save(s)
            assert not table.durable.dirty(s)
    assert store.get_session(s.session_id).last_t_ns == int(frames[14].t_ns[-1])  # frame 15 is not written
    store.close()
    again = session_table(SqliteStore(tmp_path / "state.sqlite"))
    restored, rest = _run(again, s.session_id, frames[15:])
    assert restored.durable["seq"] == 1 + 3 + (len(frames) - 15)
    got = Emitted.concat([*outs[:15], rest])
    assert got.t_ns.tolist() == whole.t_ns.tolist()
    np.testing.assert_array_equal(got.quat_wxyz, whole.quat_wxyz)


def test_write_behind_over_a_socket_saves_within_the_interval_at_disconnect_and_never_a_deleted_session(tmp_path):
    """A real uvicorn, SQLite store, `durable_save_interval_s` 0.5: 20 frames sent back to back are one or
    two saves, not 20; the save follows within the interval while the stream is idle; closing the
    connection writes the last frame; a session deleted while connected is not written back."""
    import time

    from server import running_server

    from service.client import Client

    settings = Settings(state_backend="sqlite", state_path=str(tmp_path / "s.sqlite"), durable_save_interval_s=0.5)
    st = imu_stream(400)
    with running_server(settings) as srv, Client(srv.url) as c:
        store = srv.ctx.durable.store
        sid = c.create_session("sins-tilt", initial_quaternion=Q0.tolist(), gyro_bias=BIAS.tolist()).session_id
        seq0 = store.get_session(sid).seq
        with c.stream(sid, frame_samples=10) as s:
            s.send(st.t_ns[:200], st.gyro_rad_s[:200], st.accel_m_s2[:200])
            row = store.get_session(sid)
            assert row.seq - seq0 <= 2, row.seq  # 20 frames, 20 replies read, at most two saves
            deadline = time.monotonic() + 5.0
            while store.get_session(sid).last_t_ns != int(st.t_ns[199]) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert store.get_session(sid).last_t_ns == int(st.t_ns[199])  # saved while idle, within ~0.5 s
            s.send(st.t_ns[200:300], st.gyro_rad_s[200:300], st.accel_m_s2[200:300])
        deadline = time.monotonic() + 5.0  # the connection's end is handled by the server after the close
        while store.get_session(sid).last_t_ns != int(st.t_ns[299]) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert store.get_session(sid).last_t_ns == int(st.t_ns[299])

        gone = c.create_session("sins-tilt", initial_quaternion=Q0.tolist(), gyro_bias=BIAS.tolist()).session_id
        with c.stream(gone, frame_samples=10) as s:
            s.send(st.t_ns[:50], st.gyro_rad_s[:50], st.accel_m_s2[:50])
            c.delete_session(gone)
        time.sleep(1.0)  # past the interval: a save still on its way would have landed
        assert store.get_session(gone) is None


@pytest.mark.parametrize("how", ["save", "enqueue"])
def test_a_save_while_the_streamer_is_busy_is_skipped_and_what_was_noted_kept(how, monkeypatch):
    """A round stuck in a push holds the streamer's lock (`worker.Target.lock`). A route's `save` gives up
    after STREAMER_LOCK_TIMEOUT_S instead of waiting for ever; the connection's `enqueue`, on the event
    loop, gives up at once. Either keeps what was noted, and the next save writes it."""
    from service.api.runtime import durable

    monkeypatch.setattr(durable, "STREAMER_LOCK_TIMEOUT_S", 0.05)
    store = MemoryStore()
    table = session_table(store)
    s = table.create("sins-tilt", Q0, BIAS, None)
    seq0 = store.get_session(s.session_id).seq
    (f,) = list(_frames(37, 37))
    _, op = push_frame(s, f)
    with s.target.lock:
        if how == "save":
            table.durable.save(s, [], op)
        else:
            table.durable.note(s, [], op)
            assert table.durable.enqueue(s) is None
    assert store.get_session(s.session_id).seq == seq0 and table.durable.dirty(s)
    if how == "save":
        table.durable.save(s)
    else:
        table.durable.enqueue(s).result(timeout=10)
    row = store.get_session(s.session_id)
    assert row.seq == seq0 + 1 and row.last_t_ns == int(f.t_ns[-1]) and not table.durable.dirty(s)


def test_enqueued_saves_are_committed_in_order_and_a_removed_session_is_not_written_back(tmp_path):
    """The connection's saves (`Durability.enqueue`: read on the caller's thread, committed by the writer
    thread): three saves between frames land in order (the last one wins, seq + 3); a save already queued
    when its session is removed (`forget` marks it first) is dropped by the writer."""
    store = SqliteStore(tmp_path / "state.sqlite")
    table = session_table(store)
    s = table.create("sins-tilt", Q0, BIAS, None)
    seq0 = store.get_session(s.session_id).seq
    futures = []
    *first, last = list(_frames(120, 30))
    for f in first:
        push_frame(s, f)
        futures.append(table.durable.enqueue(s))
    for fut in futures:
        fut.result(timeout=10)
    row = store.get_session(s.session_id)
    assert row.seq == seq0 + 3 and row.last_t_ns == s.last_t_ns
    push_frame(s, last)
    with table.durable._io_lock:  # the writer cannot commit yet
        fut = table.durable.enqueue(s)
        s.durable["removed"] = True  # what `forget` does before it deletes
    fut.result(timeout=10)
    assert store.get_session(s.session_id).seq == seq0 + 3  # not written back
    table.durable.forget(s.session_id, s)
    assert store.get_session(s.session_id) is None
    table.durable.close()


def test_sqlite_put_sessions_writes_every_row_in_one_transaction_or_none(tmp_path):
    from service.api.runtime.store import StoredSession

    store = SqliteStore(tmp_path / "state.sqlite")
    rows = [StoredSession(f"id{k}", "sins", k, 10 * k, f'{{"k":{k}}}') for k in range(3)]
    store.put_sessions(rows)
    assert [store.get_session(f"id{k}") for k in range(3)] == rows
    bad = [StoredSession("id0", "sins", 9, 0, "{}"), StoredSession("id1", "sins", 9, 0, object())]  # not bindable
    with pytest.raises(Exception):  # noqa: B017 - sqlite3's own error for the value it cannot bind
        store.put_sessions(bad)
    assert store.get_session("id0") == rows[0]  # the first row of the failed batch was rolled back
    assert not store._db.in_transaction  # nothing left open to swallow later writes
    store.put_session(StoredSession("id0", "sins", 4, None, "{}"))
    assert store.get_session("id0").seq == 4
    store.close()


def test_a_waiter_that_gave_up_strands_nobody_and_a_save_after_close_says_so():
    """A cancelled commit future (a connection torn down while it waited) is skipped by the writer: its
    write is committed and every other waiter of the batch is answered. After `close`, a save raises a
    clear error at once instead of waiting for a writer that is gone."""
    store = MemoryStore()
    table = session_table(store)
    a, b = (table.create("sins-tilt", Q0, BIAS, None) for _ in range(2))
    seq_a = store.get_session(a.session_id).seq
    import threading

    go = threading.Event()
    table.durable._writer.submit(go.wait, 10)  # the writer thread is busy: both saves wait in one batch
    fa, fb = table.durable.enqueue(a), table.durable.enqueue(b)
    assert fa.cancel()
    go.set()
    fb.result(timeout=10)
    table.durable.flush()
    assert store.get_session(a.session_id).seq == seq_a + 1  # the cancelled waiter's write is in
    table.durable.close()
    with pytest.raises(RuntimeError, match="the state store is closed"):
        table.durable.save(b)
