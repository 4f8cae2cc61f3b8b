"""Durable sessions and jobs: what the service writes to its state store (`runtime.store`) and how it
reads a session or a job back after a restart, a `kill -9`, or on another replica.

Sessions (`Durability.save`, by the session routes after a change, and by the connection: write-behind,
at most every `Settings.durable_save_interval_s` while frames are applied, and when the connection ends):
the session's snapshot (`runtime.snapshot`) with its creation spec, counters, `last_t_ns`, timeline and
streamer state, and the reply frames of the last `Settings.durable_reply_frames` frames. Between two
saves the connection only `note`s what each frame did (its replies, and the op when the streamer must be
replayed), which costs nothing measurable; the save writes it all. The connection's save reads the
snapshot on the event loop, between two frames, where the streamer and the session's fields agree
(`enqueue`, ~50 µs), and one writer thread commits what is waiting, in the order it was enqueued, a
batch per transaction (`SqliteStore.put_sessions`; a Redis pipeline): no stream waits for a commit. The
routes' `save` goes through the same writer and waits for its commit. Why one writer: a save read and
committed in a thread of its own while the connection waits for it, under one lock, makes the saves
queue behind each other, and at 100 sessions they hold up every stream (measured: BENCHMARKS.md,
"Capacity").

The bound for `kill -9`: what was applied after the last save (at most `durable_save_interval_s` of
frames, 1 s by default) is lost, replies the client may already hold. The restored session's
`last_t_ns` (the first frame) says where it stands: the client resends the samples after it and gets
the same quaternions again (bit-equal for classical methods; the protocol's rule: drop the replies with
`t_ns` up to the last you hold). SIGTERM, a closed connection and a deleted session lose nothing. With
`durable_save_interval_s = 0` every frame is saved before its reply is sent (a reply the client holds
then always belongs to a committed snapshot), at ~0.2–1 ms of server time per frame (BENCHMARKS.md):
at 30 sessions of 20 frames/s such saves take 66 % of the server's time (`benchmarks/profile_ws.py`,
"durable save"), which is why write-behind is the default. A session the process does not hold is
looked up in the store on first use (`restore`, lazily: nothing is read at start-up) and rebuilt from
its spec with the stored state overlaid; the stored replies become the first frame's backlog
(`hello.backlog`), so a client that did not get them (the process died between commit and send) gets
them then. They may repeat replies it already has: the same `t_ns`, bit-equal quaternions; drop the ones with `t_ns` up to
the last you hold. A replica that holds a session checks the shared store's `seq` when a connection
opens (`stale`): a newer one (the session moved away and back) is restored over its copy.

Jobs (`save_job` on each status change): id, kind, status, progress, result, error, times, and the
replica that ran it (`Settings.replica_id`). Inputs are not kept (uploads can be large), so a job
queued or running when its replica stopped cannot be re-run: on start-up (`recover_jobs`) the
replica marks its own unfinished jobs `failed` with the error "the server restarted while the job was
…; submit it again". Finished jobs stay readable (`GET /jobs/ID`); their server-side artifacts (the
evaluation plot's arrays, an estimate's CSV and plot) are not stored, and those routes answer 410
`artifact_gone` after a restart, saying so (`routes.jobs.require_artifacts`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING, Any

from service.api.runtime import snapshot as snap
from service.api.runtime.store import StateStore, StoredSession, open_store
from service.api.runtime.worker import Target
from service.core.autostart import AutoStart
from service.core.no_rest import NONE, NoRestStart

if TYPE_CHECKING:
    from service.api.runtime.jobs import Job, JobStore
    from service.api.runtime.sessions import Session, SessionStore
    from service.api.settings import Settings

log = logging.getLogger("orinet.durable")

# Session attributes stored as they are (everything else is rebuilt from the spec or overlaid).
_FIELDS = ("initial_quaternion", "gyro_bias_rad_s", "warnings", "created_at", "samples_in", "samples_out",
           "last_t_ns", "last_emitted_t_ns", "last_quaternion", "flushed", "calibration", "undelivered",
           "resolved_method")
_JOB_FIELDS = ("job_id", "kind", "status", "progress", "result", "error", "created_at", "finished_at")
RESTARTED = "the server restarted while the job was {status}; its inputs are not kept: submit it again"
STREAMER_LOCK_TIMEOUT_S = 2.0  # a save waits this long for a push in progress, then is skipped


def _enc(v: Any) -> Any:
    return snap._Capture().value(v)


@dataclass(frozen=True)
class _Write:
    """One session's save, read and ready to commit: its row and the replay-log entries before it."""

    session: Session
    row: StoredSession
    log: list[str]


class Durability:
    """The service's state store and the rules above. `save_s` / `saves`: time spent saving (figures)."""

    def __init__(self, store: StateStore, settings: Settings):
        self.store = store
        self.settings = settings
        self.saves = 0
        self.save_s = 0.0
        self._prep_lock = threading.Lock()  # snapshots are read on the event loop and in the routes' threads
        self._io_lock = threading.Lock()  # store writes: the writer thread, and `forget`
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="orinet-save")  # commits in order
        self._queue: list[tuple[list[_Write], Future]] = []
        self._queue_lock = threading.Lock()
        self._draining = False
        self._closed = False

    @staticmethod
    def open(settings: Settings) -> Durability:
        return Durability(open_store(settings.state_backend, settings.state_path, settings.redis_url), settings)

    def close(self) -> None:
        """Commit what is enqueued, then close the store; a save after this raises (a job still running)."""
        with self._queue_lock:
            self._closed = True
        self._writer.shutdown(wait=True)
        self.store.close()

    # ---- sessions ----

    def capture(self, s: Session) -> dict:
        """The session's snapshot: its spec and fields, the timeline, and the streamer's base state
        (`base_seq`: the save that took it; the ops logged after it are replayed over it)."""
        spec = s.durable.get("spec")
        if spec is None:  # the creation spec never changes: encoded once
            spec = s.durable["spec"] = {k: _enc(v) for k, v in s.spec.items()}
        return {
            "version": snap.VERSION,
            "session_id": s.session_id,
            "spec": spec,
            "fields": {k: _enc(getattr(s, k)) for k in _FIELDS},
            "timeline": snap.encode_state(s.timeline)[0],
            "streamer": s.durable["base"],
            "base_seq": s.durable["base_seq"],
            "replies": list(s.durable.get("replies", [])),
        }

    def note(self, s: Session, replies: list[str] | None = None, op: tuple | None = None) -> None:
        """Record what a frame did, for the next `save` (nothing is written; cheap, on the event loop).
        `replies`: its reply frames (the last few are kept, for the backlog after a restore). `op`: (name,
        payload) the streamer was given: logged when the streamer holds state that cannot be read
        (`runtime.snapshot`: replay), so every op since the last base is kept until written."""
        d = s.durable
        if replies:
            kept = d.setdefault("replies", [])
            kept.extend(replies)
            del kept[: max(0, len(kept) - self.settings.durable_reply_frames)]
        if op is not None:
            d.setdefault("ops", []).append(op)
        d["dirty"] = True

    @staticmethod
    def dirty(s: Session) -> bool:
        """Whether the session holds changes `note`d and not yet saved."""
        return bool(s.durable.get("dirty"))

    def save(self, s: Session, replies: list[str] | None = None, op: tuple | None = None) -> None:
        """Commit the session's snapshot, with what was `note`d since the last save (and `replies`, `op`
        as `note` takes them), and return once it is written. From a thread (and at shutdown), not the
        event loop while it serves: the connection uses `enqueue`. A session `forget` was given is not
        written back."""
        self.note(s, replies, op)
        lock = getattr(s.target, "lock", None)  # not in the middle of a push (`worker.Target.lock`)
        if lock is not None and not lock.acquire(timeout=STREAMER_LOCK_TIMEOUT_S):
            # a round stuck in this streamer (the watchdog will give it up): keep what was noted
            log.warning("session %s: its streamer is busy; save skipped", short_id(s.session_id))
            return
        try:
            fut = self._prepare_and_submit(s)
        finally:
            if lock is not None:
                lock.release()
        if fut is not None:
            fut.result()

    def enqueue(self, s: Session) -> Future | None:
        """Read the session's snapshot now, on the event loop, between two of its frames (so the streamer
        and the session's fields agree), and hand it to the writer thread; returns at once, with a future
        that is done when it is committed (None: nothing to write, or its streamer is busy in a round:
        what was noted stays for the next save). Writes are committed in the order they were enqueued,
        the rows of each batch the writer finds waiting in one transaction."""
        lock = getattr(s.target, "lock", None)
        if lock is not None and not lock.acquire(blocking=False):
            return None
        try:
            return self._prepare_and_submit(s)
        finally:
            if lock is not None:
                lock.release()

    def flush(self) -> None:
        """Wait until every write enqueued so far is committed."""
        self._submit([]).result()

    def _prepare_and_submit(self, s: Session) -> Future | None:
        """Read what a save of `s` writes (its streamer's state now) and queue it; None for a removed
        session. Under `_prep_lock` from the read to the queueing, so two saves of one session from two
        threads (a calibration job's, the connection's) reach the writer in the order of their `seq`."""
        with self._prep_lock:
            d = s.durable
            if d.get("removed"):
                return None
            d["dirty"] = False  # before reading: a note landing meanwhile makes it dirty again
            ops = d.get("ops") or []
            pending = ops[: len(ops)]
            del ops[: len(pending)]
            state, opaque = snap.encode_state(s.streamer)
            seq = int(d.get("seq", 0)) + 1
            entries: list[str] = []
            if not opaque or "base" not in d:  # every bit of the state was read: a new base, no replay
                d["base"], d["base_seq"] = state, seq
            else:
                entries = [snap.dumps({"base": d["base_seq"], "op": name, "p": _enc(payload)}) for name, payload in pending]
            d["seq"] = seq
            body = self.capture(s)
            body["seq"] = seq
            row = StoredSession(s.session_id, s.method.name, seq, s.last_t_ns, snap.dumps(body))
            return self._submit([_Write(s, row, entries)])

    def _submit(self, writes: list[_Write]) -> Future:
        fut: Future = Future()
        with self._queue_lock:
            if self._closed:
                raise RuntimeError("the state store is closed (the server is stopping): nothing more is saved")
            self._queue.append((writes, fut))
            if not self._draining:
                try:
                    self._writer.submit(self._drain)
                except BaseException:
                    self._queue.pop()
                    raise
                self._draining = True
        return fut

    def _drain(self) -> None:
        """The writer thread: commit everything enqueued so far, in order (the rows in one transaction;
        replay-log entries, for the few streamers that need them, just before). A waiter that gave up
        (a cancelled future) is skipped; its write is committed all the same."""
        with self._queue_lock:
            batch, self._queue = self._queue, []
            self._draining = False  # a write enqueued from now on schedules the next drain (after this one)
        writes = [w for ws, _ in batch for w in ws]
        waiting = [fut for _, fut in batch if fut.set_running_or_notify_cancel()]
        error: BaseException | None = None
        try:
            if writes:
                self._commit(writes)
        except Exception as exc:  # each session restores from its previous save; the stream goes on
            error = exc
            log.exception("could not save %d session(s) (%s)", len(writes),
                          ", ".join(sorted({short_id(w.session.session_id) for w in writes})))
        except BaseException as exc:
            error = exc
            raise
        finally:
            for fut in waiting:
                if error is None:
                    fut.set_result(None)
                else:
                    fut.set_exception(error)

    def _commit(self, writes: list[_Write]) -> None:
        with self._io_lock:  # `forget` deletes under it: a write checked here is never resurrected after
            t0 = time.perf_counter()
            live = [w for w in writes if not w.session.durable.get("removed")]
            for w in live:
                for entry in w.log:
                    self.store.append_log(w.row.session_id, entry)
            self.store.put_sessions([w.row for w in live])
            self.saves += len(live)
            self.save_s += time.perf_counter() - t0

    def forget(self, session_id: str, session: Session | None = None) -> None:
        """Delete a session from the store (deleted, evicted or expired). `session`: the object held, marked
        so that a save still on its way does not write it back. Waits for a batch being committed (a few
        ms), also on the event loop."""
        if session is not None:
            session.durable["removed"] = True
        with self._io_lock:
            self.store.delete_session(session_id)

    def stale(self, s: Session) -> bool:
        """Whether a shared store holds a newer save of this session than this replica's copy."""
        if not self.store.shared:
            return False
        seq = self.store.session_seq(s.session_id)
        return seq is not None and seq > int(s.durable.get("seq", 0))

    def restore(self, session_id: str, sessions: SessionStore) -> Session | None:
        """Rebuild a stored session (None when the store has none). Loads the model when needed: call
        from a thread, not the event loop."""
        row = self.store.get_session(session_id)
        if row is None:
            return None
        body = snap.loads(row.snapshot)
        spec = {k: snap.decode_value(v) for k, v in body["spec"].items()}
        s = sessions.build(**spec, session_id=session_id)
        registry = sessions.registry
        fields = {k: snap.decode_value(v) for k, v in body["fields"].items()}
        st = body["streamer"]
        fresh = s.streamer
        if snap._name(fresh) != st["__obj"] and isinstance(fresh, AutoStart):  # it had started: its inner
            fresh = fresh._factory(fields["initial_quaternion"], fields["gyro_bias_rad_s"],
                                   fields.get("resolved_method") or fresh.method_name)
        fresh = _stored_as(fresh, st["__obj"])
        s.streamer = snap.overlay(fresh, _none_method_changed(fresh, st), _build_inner)
        s.target = Target(s.streamer, registry.batch_key(s.streamer))
        base_seq = int(body["base_seq"])
        for entry in self.store.read_log(session_id):  # ops after the base (a streamer that cannot be read)
            e = json.loads(entry)
            if e["base"] != base_seq:
                continue
            payload = snap.decode_value(e["p"])
            getattr(s.streamer, e["op"])(*(() if payload is None else (payload,)))
            s.adopt_started(registry.batch_key)
        snap.overlay(s.timeline, body["timeline"])
        for k, v in fields.items():
            setattr(s, k, v)
        s.window_size = registry.window_size(s.streamer)  # an `auto` session's choice may lag otherwise
        replies = list(body.get("replies", []))
        s.undelivered = [f for f in s.undelivered if f not in replies] + replies
        s.durable.update(seq=int(body.get("seq", row.seq)), replies=replies, base=st, base_seq=base_seq)
        log.info("session %s restored from the store (seq %d, last_t_ns %s)", short_id(session_id), row.seq, s.last_t_ns)
        return s

    def reset(self, s: Session, sessions: SessionStore) -> None:
        """Put a live session back at its last save, in place (after a stalled round: `runtime.watchdog`)."""
        self.flush()  # its last save may still be on its way to the store
        got = self.restore(s.session_id, sessions)
        if got is None:
            raise snap.SnapshotError("the session has no saved state to go back to")
        removed = s.durable.get("removed")  # `forget` may have run meanwhile: the mark must stay
        for k in ("streamer", "target", "timeline", "durable", *_FIELDS):
            if k != "undelivered":
                setattr(s, k, getattr(got, k))
        if removed:
            s.durable["removed"] = True

    # ---- jobs ----

    def save_job(self, job: Job) -> None:
        body = {k: _enc(getattr(job, k)) for k in _JOB_FIELDS}
        self.store.put_job(job.job_id, self.settings.replica_id, snap.dumps(body))

    def forget_job(self, job_id: str) -> None:
        self.store.delete_job(job_id)

    def load_job(self, job_id: str) -> Job | None:
        text = self.store.get_job(job_id)
        return None if text is None else _job_of(text)

    def recover_jobs(self, jobs: JobStore) -> int:
        """At start-up: load the kept jobs; fail this replica's unfinished ones. Returns how many failed."""
        failed = 0
        for owner, text in self.store.list_jobs():
            job = _job_of(text)
            if job.status in ("queued", "running") and owner == self.settings.replica_id:
                job.error = RESTARTED.format(status=job.status)
                job.status = "failed"
                job.finished_at = datetime.now(job.created_at.tzinfo)
                self.save_job(job)
                failed += 1
            jobs.adopt(job)
        return failed


def _job_of(text: str) -> Job:
    from service.api.runtime.jobs import Job

    body = json.loads(text)
    return Job(**{k: snap.decode_value(body[k]) for k in _JOB_FIELDS})


def _stored_as(fresh: Any, stored: str) -> Any:
    """The fresh streamer to overlay a stored state of class `stored` on: a `NoRestStart` whose state was
    stored by a version without it (a session with nothing measured ran the card's own method then) is
    restored as that own method, so it goes on as it ran."""
    if isinstance(fresh, NoRestStart) and snap._name(fresh) != stored and snap._name(fresh.own) == stored:
        return fresh.own
    return fresh


def _none_method_changed(fresh: Any, st: dict) -> dict:
    """The stored state of a `NoRestStart` whose card named another `none` method when it was stored (a card
    re-exported with `--none-only`): the stored `none` method never ran unless it was chosen, so the fresh one
    takes its place (and its name); one that ran it cannot go on to the bit (SnapshotError saying so)."""
    if not isinstance(fresh, NoRestStart) or st.get("__obj") != snap._name(fresh):
        return st
    attrs = st["a"]
    stored = (attrs.get("none_method") or {}).get("__obj")
    if stored is None or stored == snap._name(fresh.none_method):
        return st
    if snap.decode_value(attrs.get("chosen")) == NONE:
        raise snap.SnapshotError(f"the session ran {snap.decode_value(attrs.get('none_name'))!r} ({stored}), its card's "
                                 f"method with nothing measured when it was stored; the card now runs {fresh.none_name!r} "
                                 f"({snap._name(fresh.none_method)}) then, so the session cannot go on as it ran")
    return {**st, "a": {k: v for k, v in attrs.items() if k not in ("none_method", "none_name")}}


def _build_inner(owner: Any, attr: str, cls: str) -> Any:
    """A missing stateful object in a fresh build: an `AutoStart`'s estimator, once it had started."""
    if isinstance(owner, AutoStart) and attr == "inner":
        return _stored_as(owner._factory(owner.start_quaternion, owner._bias, owner.method_name), cls)
    raise snap.SnapshotError(f"cannot rebuild {cls} for {type(owner).__name__}.{attr}")


def short_id(session_id: str) -> str:
    """What logs show of a session id: a short hash, never the id (`middleware.SessionIdFilter`)."""
    import hashlib

    return "s-" + hashlib.sha256(session_id.encode()).hexdigest()[:10]

