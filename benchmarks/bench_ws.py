"""End-to-end WebSocket latency per sample, at 1 and 20 concurrent sessions (loopback only).

    .venv/bin/python benchmarks/bench_ws.py                          # starts `orinet serve` itself
    .venv/bin/python benchmarks/bench_ws.py --method sins-calibrated --sessions 1,20 --seconds 5
    .venv/bin/python benchmarks/bench_ws.py --url http://127.0.0.1:8000   # an already running server

Each session streams EuRoC V1_01_easy IMU samples paced at --rate-hz (200 = the sensor rate; 0 = as
fast as the replies come), --batch samples per frame as a batch `{"samples": [...]}` (always answered
by exactly one frame; default 1 sample per frame), and times send → reply of each frame. That is the
service's processing latency (parse, queue, inference worker, JSON, loopback); a network method adds
its algorithmic lag of window_size − 1 samples on top (sample k's quaternion comes with sample
k + N − 1). frames/s is measured over the streaming phase (all sessions connected first). Each
session is a `service.client.AsyncClient` stream with one frame in flight (one `send` per frame), so
the time also holds the client's JSON encoding of the frame (a few µs per sample).
Method default: `orinet` when models/DEFAULT exists, else `sins-calibrated`. Bounded in time
(--seconds per run, plus a hard --timeout). Prints a markdown table. A script, not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service import paths
from service.client import AsyncClient
from service.formats.euroc import IMU_REL, read_imu_csv


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_method() -> str:
    models_dir = paths.models_dir()
    return "orinet" if (models_dir / "DEFAULT").is_file() else "sins-calibrated"


def start_server(port: int) -> subprocess.Popen:
    env = {**os.environ, "ORINET_MAX_SESSIONS": "256"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--log-level", "warning"],
        cwd=REPO, env=env,
    )
    import httpx

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise SystemExit(f"the server exited with {proc.returncode}")
        time.sleep(0.2)
    proc.terminate()
    raise SystemExit("the server did not answer /health within 30 s")


async def one_session(base: str, method: str, q0: list[float], frames: list[slice], imu, rate_hz: float,
                      lat: list[float], spans: list[tuple[float, float]], start: asyncio.Event) -> None:
    """One session: `frames` are the slices of `imu` sent as one frame each (a StreamError ends the run)."""
    async with AsyncClient(base, timeout_s=10) as client:
        sid = (await client.create_session(method, initial_quaternion=q0)).session_id
        async with client.stream(sid, frame_samples=max(f.stop - f.start for f in frames), in_flight=1) as stream:
            mine = len(spans)
            spans.append((math.inf, -math.inf))
            await start.wait()  # every session connected: stream together
            t0 = time.perf_counter()
            for k, f in enumerate(frames):
                if rate_hz > 0:
                    delay = t0 + k / rate_hz - time.perf_counter()
                    if delay > 0:
                        await asyncio.sleep(delay)
                sent = time.perf_counter()
                await stream.send(imu.t_ns[f], imu.gyro_rad_s[f], imu.accel_m_s2[f])
                lat.append(time.perf_counter() - sent)
            spans[mine] = (t0, time.perf_counter())
        await client.delete_session(sid)


async def run_level(base: str, method: str, n_sessions: int, frames: list[slice], imu, q0, rate_hz: float,
                    timeout_s: float) -> dict:
    lat: list[float] = []
    spans: list[tuple[float, float]] = []
    start = asyncio.Event()

    async def release() -> None:
        while len(spans) < n_sessions:
            await asyncio.sleep(0.01)
        start.set()

    await asyncio.wait_for(
        asyncio.gather(release(), *(one_session(base, method, q0, frames, imu, rate_hz, lat, spans, start)
                                    for _ in range(n_sessions))), timeout_s
    )
    wall = max(b for _, b in spans) - min(a for a, _ in spans)  # the streaming phase only
    ms = np.array(lat) * 1e3
    return {
        "sessions": n_sessions, "samples": len(ms), "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "frames_per_s": len(ms) / wall,
        "offered_per_s": n_sessions * rate_hz,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default=None, help="a running server; default: start one on a free port")
    ap.add_argument("--method", default=None)
    ap.add_argument("--sessions", default="1,20", help="comma list of concurrency levels")
    ap.add_argument("--seconds", type=float, default=5.0, help="stream length per session, s of data")
    ap.add_argument("--rate-hz", type=float, default=200.0, help="samples per second per session (0 = unpaced)")
    ap.add_argument("--batch", type=int, default=1, help="samples per frame (1 = a one-sample batch per sample)")
    ap.add_argument("--timeout", type=float, default=120.0, help="hard limit per level, s")
    ap.add_argument("--euroc", default=str(paths.euroc_root()))
    args = ap.parse_args()
    method = args.method or default_method()
    n = int(args.seconds * 200)
    lines = (Path(args.euroc) / "V1_01_easy" / IMU_REL).read_text().splitlines()[: n + 1]
    imu, _ = read_imu_csv("\n".join(lines))
    b = max(1, args.batch)
    frames = [slice(i, min(i + b, len(imu))) for i in range(0, len(imu), b)]
    q0 = [0.060514, -0.828459, -0.058956, -0.553641]
    proc = None
    base = args.url
    if base is None:
        port = free_port()
        proc = start_server(port)
        base = f"http://127.0.0.1:{port}"
    try:
        rows = [asyncio.run(run_level(base, method, int(c), frames, imu, q0, args.rate_hz / b, args.timeout))
                for c in args.sessions.split(",")]
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
    print(f"\nmethod {method}, {len(imu)} samples per session, paced at {args.rate_hz:g} Hz, "
          f"{b} sample(s) per frame; latency = send → reply of one frame\n")
    print("| sessions | frames | p50 ms | p99 ms | max ms | frames/s (offered) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        offered = f"{r['offered_per_s']:.0f}" if r["offered_per_s"] > 0 else "unpaced"
        print(f"| {r['sessions']} | {r['samples']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['max_ms']:.1f} | "
              f"{r['frames_per_s']:.0f} ({offered}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
