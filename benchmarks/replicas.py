"""Replicas of `orinet serve` behind HAProxy, sharing one Redis, all on loopback; and the failover run.

    make replicas                                   # = python benchmarks/replicas.py up: starts them, Ctrl-C stops
    PYTHONPATH=. python benchmarks/replicas.py failover [--replicas 3 --sessions 6]

`up`: redis-server (Debian package; no persistence file: `--save ''`, appendonly in a temporary folder),
N replicas (`ORINET_REDIS_URL`, `ORINET_REPLICA_ID=rK`), and haproxy (Debian package) with the
configuration `haproxy_config` writes: `balance uri depth 2` + `hash-type consistent` (the key is
`/sessions/ID`, so every request and the WebSocket of one session go to one replica), health checks
on `/health` every 0.5 s (down after 2 failures), `option redispatch` + `retries 3` (a connection to
a dead replica is tried on another). Prints the proxy's URL.

`failover`: sessions streaming through the proxy at 200 Hz in frames of 20 samples; after about a
second the replica that holds the first session is killed (SIGKILL). Every client reconnects (retrying
for up to 5 s), reads `last_t_ns`, resends the later samples, and the run checks that each session's
quaternions (duplicates from the backlog dropped by t_ns) equal an uninterrupted stream's. Prints the
longest wait of a client (disconnect → first frame of the new connection) and what moved.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the checkout's packages, `benchmarks` among them
    sys.path.insert(0, str(REPO))

from benchmarks.load_ws import free_port, imu_stream, start_server, stop_server

MAX_WAIT_S = 5.0


def missing_tools() -> list[str]:
    return [t for t in ("redis-server", "haproxy") if shutil.which(t) is None and not Path(f"/usr/sbin/{t}").exists()]


def _tool(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


def haproxy_config(port: int, backends: list[tuple[str, int]]) -> str:
    servers = "\n".join(f"    server {name} 127.0.0.1:{p} check" for name, p in backends)
    return f"""global
    maxconn 512
defaults
    mode http
    timeout connect 1s
    timeout client 60s
    timeout server 60s
    timeout tunnel 120s
    option redispatch
    retries 3
frontend orinet
    bind 127.0.0.1:{port}
    default_backend replicas
backend replicas
    balance uri depth 2
    hash-type consistent
    option httpchk GET /health
    http-check expect status 200
    default-server inter 500ms fall 2 rise 2
{servers}
"""


@dataclass
class Stack:
    url: str
    redis_url: str
    replicas: dict[str, tuple[subprocess.Popen, str]] = field(default_factory=dict)

    def kill(self, name: str) -> None:
        proc, _ = self.replicas[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)


def _wait_port(port: int, timeout_s: float = 10.0) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


@contextlib.contextmanager
def stack(n: int = 3, env: dict[str, str] | None = None) -> Iterator[Stack]:
    """Redis + n replicas + HAProxy on loopback; everything stopped on exit."""
    gone = missing_tools()
    if gone:
        raise RuntimeError(f"{', '.join(gone)} not installed (Debian: apt-get install -y redis-server haproxy)")
    tmp = Path(tempfile.mkdtemp(prefix="orinet-replicas-"))
    procs: list[subprocess.Popen] = []
    replicas: dict[str, tuple[subprocess.Popen, str]] = {}
    try:
        rport = free_port()
        procs.append(subprocess.Popen([_tool("redis-server"), "--port", str(rport), "--bind", "127.0.0.1",
                                       "--save", "", "--appendonly", "yes", "--dir", str(tmp)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT))
        _wait_port(rport)
        redis_url = f"redis://127.0.0.1:{rport}/0"
        for k in range(1, n + 1):
            proc, base = start_server({"ORINET_STATE_BACKEND": "redis", "ORINET_REDIS_URL": redis_url,
                                       "ORINET_REPLICA_ID": f"r{k}", **(env or {})},
                                      log=tmp / f"r{k}.log")
            replicas[f"r{k}"] = (proc, base)
        hport = free_port()
        cfg = tmp / "haproxy.cfg"
        cfg.write_text(haproxy_config(hport, [(name, int(b.rsplit(":", 1)[1])) for name, (_, b) in replicas.items()]))
        procs.append(subprocess.Popen([_tool("haproxy"), "-f", str(cfg), "-db"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.STDOUT))
        _wait_port(hport)
        yield Stack(f"http://127.0.0.1:{hport}", redis_url, replicas)
    finally:
        for proc, _ in replicas.values():
            if proc.poll() is None:
                stop_server(proc)
        for proc in reversed(procs):
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5)
            if proc.poll() is None:
                proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)


Q0 = [0.06, -0.83, -0.02, -0.55]
BIAS = [-0.002229, 0.0207, 0.07635]


def _connected(st: Stack) -> dict[str, int]:
    """Live connections per live replica (`GET /sessions` on each, directly: it never lists ids)."""
    import httpx

    return {name: httpx.get(f"{base}/sessions", timeout=5).json()["connected"]
            for name, (proc, base) in st.replicas.items() if proc.poll() is None}


def _client_loop(url: str, sid: str, stream, frame: int, rate_hz: float, out: dict, stop: threading.Event) -> None:
    from websockets.exceptions import ConnectionClosed

    from service.client import Client, SessionError

    parts, waits, reconnects = [], [], 0
    n = len(stream.t_ns)
    with Client(url, timeout_s=10) as c:
        down_since = None
        pos = 0
        while pos < n and not stop.is_set():
            try:
                with c.stream(sid, frame_samples=frame, in_flight=1) as s:
                    if down_since is not None:
                        waits.append(time.monotonic() - down_since)
                        down_since = None
                        parts.append(s.backlog)
                    pos = 0 if s.last_t_ns is None else int(np.searchsorted(stream.t_ns, s.last_t_ns, side="right"))
                    while pos < n:
                        b = min(n, pos + frame)
                        parts.append(s.send(stream.t_ns[pos:b], stream.gyro_rad_s[pos:b], stream.accel_m_s2[pos:b]))
                        pos = b
                        time.sleep(frame / rate_hz)
                    parts.append(s.flush())
            except (SessionError, OSError, ConnectionClosed) as exc:  # the replica went away: reconnect
                if down_since is None:
                    down_since = time.monotonic()
                    reconnects += 1
                if time.monotonic() - down_since > MAX_WAIT_S:
                    out["error"] = f"no replica took the session within {MAX_WAIT_S} s: {exc}"
                    return
                time.sleep(0.05)
    out.update(parts=parts, waits=waits, reconnects=reconnects)


def _merge(parts) -> tuple[list[int], np.ndarray]:
    seen: dict[int, np.ndarray] = {}
    for q in parts:
        for t, v in zip(q.t_ns.tolist(), np.asarray(q.quat_wxyz), strict=True):
            if t in seen and not np.array_equal(seen[t], v):
                raise AssertionError(f"t_ns {t}: a repeated quaternion differs")
            seen[t] = v
    ts = sorted(seen)
    return ts, np.array([seen[t] for t in ts])


def failover(n_replicas: int = 3, n_sessions: int = 6, seconds: float = 4.0, method: str = "sins-tilt") -> dict:
    import httpx

    from service.client import Client

    rate, frame = 200.0, 20
    streams = [imu_stream(int(seconds * rate), offset=400 * k) for k in range(n_sessions)]
    with stack(n_replicas) as st:
        with Client(st.url) as c:
            sids = [c.create_session(method, initial_quaternion=Q0, gyro_bias=BIAS).session_id for _ in streams]
        outs: list[dict] = [{} for _ in sids]
        stop = threading.Event()
        threads = [threading.Thread(target=_client_loop, args=(st.url, sid, s, frame, rate, o, stop), daemon=True)
                   for sid, s, o in zip(sids, streams, outs, strict=True)]
        for t in threads:
            t.start()
        time.sleep(1.0)
        deadline = time.monotonic() + 10
        while sum(_connected(st).values()) < n_sessions:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the streams did not all connect: {_connected(st)}")
            time.sleep(0.1)
        before = _connected(st)
        victim = max(before, key=before.get)  # the replica holding the most streams
        st.kill(victim)
        for t in threads:
            t.join(seconds + 30)
        stop.set()
        after = {name: int(httpx.get(f"{b}/sessions", timeout=5).json()["sessions"])
                 for name, (p, b) in st.replicas.items() if p.poll() is None}
        # the reference: each stream uninterrupted, on a live replica directly
        base = next(b for name, (p, b) in st.replicas.items() if p.poll() is None)
        problems = []
        with Client(base) as c:
            for k, (sid, s, o) in enumerate(zip(sids, streams, outs, strict=True)):
                if "error" in o:
                    problems.append(f"session {k}: {o['error']}")
                    continue
                ref_sid = c.create_session(method, initial_quaternion=Q0, gyro_bias=BIAS).session_id
                with c.stream(ref_sid, frame_samples=100) as r:
                    ref = r.send(s.t_ns, s.gyro_rad_s, s.accel_m_s2)
                    ref = ref.concat([ref, r.flush()])
                ts, q = _merge(o["parts"])
                if ts != ref.t_ns.tolist():
                    problems.append(f"session {k}: {len(ts)} t_ns, expected {len(ref.t_ns)}")
                elif not np.allclose(q, ref.quat_wxyz, rtol=0, atol=1e-12):
                    problems.append(f"session {k}: max |Δq| {np.abs(q - ref.quat_wxyz).max():.3g}")
        waits = [w for o in outs for w in o.get("waits", [])]
        return {
            "replicas": n_replicas, "sessions": n_sessions, "killed": victim,
            "streams_per_replica_before": before, "sessions_per_live_replica_after": after,
            "streams_on_killed_replica": before[victim],
            "reconnects": sum(o.get("reconnects", 0) for o in outs),
            "max_client_wait_s": round(max(waits), 3) if waits else 0.0,
            "mean_client_wait_s": round(float(np.mean(waits)), 3) if waits else 0.0,
            "problems": problems,
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["up", "failover"])
    ap.add_argument("--replicas", type=int, default=3)
    ap.add_argument("--sessions", type=int, default=6)
    a = ap.parse_args()
    if a.what == "up":
        with stack(a.replicas) as st:
            print(json.dumps({"url": st.url, "redis": st.redis_url,
                              "replicas": {k: b for k, (_, b) in st.replicas.items()}}), flush=True)
            with contextlib.suppress(KeyboardInterrupt):
                signal.sigwait({signal.SIGINT, signal.SIGTERM})
        return
    print(json.dumps(failover(a.replicas, a.sessions), indent=1))


if __name__ == "__main__":
    os.environ.setdefault("ORINET_MAX_SESSIONS", "256")
    main()
