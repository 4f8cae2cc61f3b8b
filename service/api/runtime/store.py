"""Where sessions' snapshots and jobs are kept: in memory, in a SQLite file (the default) or in Redis.

    store = open_store(settings)        # Settings.state_backend: "sqlite" (state_path), "redis" (redis_url), "memory"

Rows: a session is (id, method, seq, last_t_ns, snapshot) — `seq` counts the saves, so a replica can
tell whether its copy in memory is older than the shared one; plus, for a session restored by replay
(`runtime.snapshot`), an append-only log of what its streamer was given. A job is (id, owner, JSON).

- `SqliteStore`: one file, WAL mode, `synchronous=NORMAL`: a committed write survives the process
  being killed (`kill -9`: the WAL is in the OS's page cache), not a power cut of the machine (the
  WAL is synced at checkpoints only). One connection guarded by a lock; every call is short.
- `RedisStore`: keys `orinet:s:ID` (a hash: method, seq, last_t_ns, snap), `orinet:l:ID` (a list),
  `orinet:j:ID` and the set `orinet:jobs`. Several replicas share it. Durability is Redis's own
  (appendonly on, fsync every second by default): say so where a deployment relies on it.
- `MemoryStore`: a dict; nothing survives the process (what the service did before; also used by
  tests that need no file).
"""

from __future__ import annotations

import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


@dataclass(frozen=True)
class StoredSession:
    session_id: str
    method: str
    seq: int
    last_t_ns: int | None
    snapshot: str


class StateStore(Protocol):
    shared: bool  # whether other replicas may write the same sessions

    def put_session(self, s: StoredSession) -> None: ...
    def put_sessions(self, rows: list[StoredSession]) -> None: ...  # several, at once (one transaction)
    def get_session(self, session_id: str) -> StoredSession | None: ...
    def session_seq(self, session_id: str) -> int | None: ...
    def delete_session(self, session_id: str) -> None: ...
    def append_log(self, session_id: str, entry: str) -> None: ...
    def read_log(self, session_id: str) -> list[str]: ...
    def put_job(self, job_id: str, owner: str, text: str) -> None: ...
    def get_job(self, job_id: str) -> str | None: ...
    def list_jobs(self) -> list[tuple[str, str]]: ...  # (owner, text)
    def delete_job(self, job_id: str) -> None: ...
    def close(self) -> None: ...


class MemoryStore:
    shared = False

    def __init__(self) -> None:
        self._s: dict[str, StoredSession] = {}
        self._log: dict[str, list[str]] = {}
        self._jobs: dict[str, tuple[str, str]] = {}
        self._lock = threading.Lock()

    def put_session(self, s: StoredSession) -> None:
        self.put_sessions([s])

    def put_sessions(self, rows: list[StoredSession]) -> None:
        for r in rows:
            self._s[r.session_id] = r

    def get_session(self, session_id: str) -> StoredSession | None:
        return self._s.get(session_id)

    def session_seq(self, session_id: str) -> int | None:
        s = self._s.get(session_id)
        return None if s is None else s.seq

    def delete_session(self, session_id: str) -> None:
        self._s.pop(session_id, None)
        self._log.pop(session_id, None)

    def append_log(self, session_id: str, entry: str) -> None:
        with self._lock:
            self._log.setdefault(session_id, []).append(entry)

    def read_log(self, session_id: str) -> list[str]:
        return list(self._log.get(session_id, []))

    def put_job(self, job_id: str, owner: str, text: str) -> None:
        self._jobs[job_id] = (owner, text)

    def get_job(self, job_id: str) -> str | None:
        j = self._jobs.get(job_id)
        return None if j is None else j[1]

    def list_jobs(self) -> list[tuple[str, str]]:
        return list(self._jobs.values())

    def delete_job(self, job_id: str) -> None:
        self._jobs.pop(job_id, None)

    def close(self) -> None:
        pass


_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    session_id TEXT PRIMARY KEY, method TEXT NOT NULL, seq INTEGER NOT NULL, last_t_ns INTEGER,
    snapshot TEXT NOT NULL, updated REAL NOT NULL DEFAULT (julianday('now')));
CREATE TABLE IF NOT EXISTS session_log (
    session_id TEXT NOT NULL, n INTEGER PRIMARY KEY AUTOINCREMENT, entry TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS session_log_id ON session_log (session_id, n);
CREATE TABLE IF NOT EXISTS jobs (job_id TEXT PRIMARY KEY, owner TEXT NOT NULL, job TEXT NOT NULL);
"""


class SqliteStore:
    """One SQLite file (WAL). See the module docstring for what a commit survives."""

    shared = False

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None, timeout=10)
        self._lock = threading.Lock()
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)

    def _exec(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    _PUT = ("INSERT INTO sessions (session_id, method, seq, last_t_ns, snapshot) VALUES (?, ?, ?, ?, ?) "
            "ON CONFLICT(session_id) DO UPDATE SET method=excluded.method, seq=excluded.seq, "
            "last_t_ns=excluded.last_t_ns, snapshot=excluded.snapshot, updated=julianday('now')")

    def put_session(self, s: StoredSession) -> None:
        self.put_sessions([s])

    def put_sessions(self, rows: list[StoredSession]) -> None:
        if not rows:
            return
        with self._lock:
            self._transaction([(self._PUT, [(r.session_id, r.method, r.seq, r.last_t_ns, r.snapshot) for r in rows])])

    def _transaction(self, steps: list[tuple[str, list[tuple]]]) -> None:
        """(SQL, rows of arguments) steps in one transaction, rolled back whole when any step or the commit
        fails (a transaction left open would swallow every later autocommit write). Hold `_lock`."""
        self._db.execute("BEGIN")
        try:
            for sql, rows in steps:
                self._db.executemany(sql, rows)
            self._db.execute("COMMIT")
        except BaseException:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise

    def get_session(self, session_id: str) -> StoredSession | None:
        rows = self._exec("SELECT session_id, method, seq, last_t_ns, snapshot FROM sessions WHERE session_id = ?",
                          (session_id,))
        return StoredSession(*rows[0]) if rows else None

    def session_seq(self, session_id: str) -> int | None:
        rows = self._exec("SELECT seq FROM sessions WHERE session_id = ?", (session_id,))
        return rows[0][0] if rows else None

    def delete_session(self, session_id: str) -> None:
        with self._lock:
            self._transaction([("DELETE FROM sessions WHERE session_id = ?", [(session_id,)]),
                               ("DELETE FROM session_log WHERE session_id = ?", [(session_id,)])])

    def append_log(self, session_id: str, entry: str) -> None:
        self._exec("INSERT INTO session_log (session_id, entry) VALUES (?, ?)", (session_id, entry))

    def read_log(self, session_id: str) -> list[str]:
        return [r[0] for r in self._exec("SELECT entry FROM session_log WHERE session_id = ? ORDER BY n", (session_id,))]

    def put_job(self, job_id: str, owner: str, text: str) -> None:
        self._exec("INSERT OR REPLACE INTO jobs (job_id, owner, job) VALUES (?, ?, ?)", (job_id, owner, text))

    def get_job(self, job_id: str) -> str | None:
        rows = self._exec("SELECT job FROM jobs WHERE job_id = ?", (job_id,))
        return rows[0][0] if rows else None

    def list_jobs(self) -> list[tuple[str, str]]:
        return [(r[0], r[1]) for r in self._exec("SELECT owner, job FROM jobs ORDER BY rowid")]

    def delete_job(self, job_id: str) -> None:
        self._exec("DELETE FROM jobs WHERE job_id = ?", (job_id,))

    def close(self) -> None:
        with self._lock:
            self._db.close()


class RedisStore:
    """Redis through redis-py (`redis_url`, e.g. redis://127.0.0.1:6379/0); shared by replicas."""

    shared = True

    def __init__(self, url: str, prefix: str = "orinet:"):
        import redis  # only needed with ORINET_STATE_BACKEND=redis

        self._r = redis.Redis.from_url(url, socket_timeout=5, socket_connect_timeout=5, decode_responses=True)
        self._p = prefix
        self._r.ping()

    def put_session(self, s: StoredSession) -> None:
        self.put_sessions([s])

    def put_sessions(self, rows: list[StoredSession]) -> None:
        if not rows:
            return
        pipe = self._r.pipeline()  # one round trip (MULTI/EXEC: all or none)
        for s in rows:
            pipe.hset(self._p + "s:" + s.session_id, mapping={
                "method": s.method, "seq": s.seq, "last_t_ns": "" if s.last_t_ns is None else s.last_t_ns,
                "snap": s.snapshot})
        pipe.execute()

    def get_session(self, session_id: str) -> StoredSession | None:
        h = self._r.hgetall(self._p + "s:" + session_id)
        if not h:
            return None
        t = h.get("last_t_ns", "")
        return StoredSession(session_id, h["method"], int(h["seq"]), int(t) if t else None, h["snap"])

    def session_seq(self, session_id: str) -> int | None:
        v = self._r.hget(self._p + "s:" + session_id, "seq")
        return None if v is None else int(v)

    def delete_session(self, session_id: str) -> None:
        self._r.delete(self._p + "s:" + session_id, self._p + "l:" + session_id)

    def append_log(self, session_id: str, entry: str) -> None:
        self._r.rpush(self._p + "l:" + session_id, entry)

    def read_log(self, session_id: str) -> list[str]:
        return list(self._r.lrange(self._p + "l:" + session_id, 0, -1))

    def put_job(self, job_id: str, owner: str, text: str) -> None:
        pipe = self._r.pipeline()
        pipe.hset(self._p + "j:" + job_id, mapping={"owner": owner, "job": text})
        pipe.sadd(self._p + "jobs", job_id)
        pipe.execute()

    def get_job(self, job_id: str) -> str | None:
        return self._r.hget(self._p + "j:" + job_id, "job")

    def list_jobs(self) -> list[tuple[str, str]]:
        out = []
        for jid in self._r.smembers(self._p + "jobs"):
            h = self._r.hgetall(self._p + "j:" + jid)
            if h:
                out.append((h["owner"], h["job"]))
        return out

    def delete_job(self, job_id: str) -> None:
        pipe = self._r.pipeline()
        pipe.delete(self._p + "j:" + job_id)
        pipe.srem(self._p + "jobs", job_id)
        pipe.execute()

    def close(self) -> None:
        self._r.close()


def open_store(backend: str, path: str | Path | None = None, redis_url: str | None = None) -> StateStore:
    """The store a setting names: "sqlite" (a file at `path`), "redis" (`redis_url`) or "memory"."""
    if backend == "memory":
        return MemoryStore()
    if backend == "sqlite":
        if not path:
            from service.api.settings import default_state_path

            path = default_state_path()
        return SqliteStore(path)
    if backend == "redis":
        if not redis_url:
            raise ValueError("state_backend redis needs ORINET_REDIS_URL (e.g. redis://127.0.0.1:6379/0)")
        return RedisStore(redis_url)
    raise ValueError(f"unknown state backend {backend!r}; use sqlite, redis or memory")
