"""Where a streamed sample's server time goes: py-spy on `orinet serve` while `load_ws` streams N sessions.

    .venv/bin/pip install py-spy   # a dev tool, not a runtime dependency
    .venv/bin/python benchmarks/profile_ws.py --sessions 30 --seconds 12 --method orinet:tilt-recipe
    .venv/bin/python benchmarks/profile_ws.py --sessions 60 --seconds 12 --method sins-tilt

Starts the server (`load_ws.start_server`), samples every thread of it with `py-spy record --format raw`
(100 Hz, idle frames left out) during the load, and sorts each sampled stack into one bucket, by the first
rule that matches (innermost-first where it matters):

- `onnx`: inside onnxruntime's `InferenceSession.run`;
- `engine`: `Engine.step_batch` / `flush_batch` and a classical streamer's `push` (numpy and Python state);
- `json decode`: `json.loads` (or orjson) inside frame parsing; `frame checks`: the rest of `parse_frame`;
- `json encode`: building and dumping reply frames;
- `worker hand-off`: the worker's queue and futures, `asyncio.wrap_future`, call_soon_threadsafe;
- `websocket`: uvicorn's and websockets' protocol code (framing, masking, transport writes);
- `event loop`: the rest of the loop thread (asyncio scheduling, Starlette, the connection's coroutines).

Printed as a table: samples per bucket, the share of the server's sampled (non-idle) time, and µs of
server CPU per streamed sample. A script, not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks import load_ws

BUCKETS = ["onnx", "engine", "json decode", "frame checks", "json encode", "worker hand-off", "websocket",
           "bookkeeping", "durable save", "event loop"]

_RULES: list[tuple[str, tuple[str, ...]]] = [  # (bucket, substrings of one frame "func (file:line)")
    ("onnx", ("onnxruntime",)),
    ("durable save", ("runtime/durable.py", "runtime/store.py", "runtime/snapshot.py", "sqlite3")),
    ("engine", ("step_batch", "flush_batch", "core/integrators.py", "core/library_filters.py", "core/streaming.py",
                "core/autostart.py", "core/engine.py", "core/quaternion.py", "advance_batch")),
    ("json decode", ("loads (", "decoder.py", "orjson")),
    ("frame checks", ("parse_frame", "parse_batch", "_vector3", "check_batch")),
    ("json encode", ("dumps (", "encoder.py", "_quat_items", "_batch_reply")),
    ("worker hand-off", ("runtime/worker.py", "concurrent/futures", "wrap_future", "_chain_future", "_copy_future_state",
                         "call_soon_threadsafe")),
    ("websocket", ("/websockets/", "uvicorn/protocols", "starlette/websockets.py", "selector_events", "starlette/_exception",
                   "fastapi/routing")),
    ("bookkeeping", ("core/timeline.py", "prometheus_client", "runtime/sessions.py", "runtime/throttle.py")),
]


def classify(stack: str) -> str | None:
    """One collapsed py-spy stack ("thread;frame;frame…", outermost first) → its bucket (None: idle, a thread
    waiting for work). The innermost frame that a rule names decides."""
    frames = stack.split(";")
    leaf = frames[-1] if frames else ""
    # waiting, not working: the worker's queue, the event loop in select (py-spy shows the Python frame
    # that called into C: Runner.run / run_forever / _run_once), the thread pool's idle workers
    if ("_take_round" in leaf or leaf.startswith(("get (", "wait (", "select (", "Runner.run", "run_forever", "_run_once (asyncio/base_events.py"))
            or "Condition.wait" in leaf):
        return None
    for f in reversed(frames):
        for bucket, needles in _RULES:
            if any(n in f for n in needles):
                return bucket
    return "event loop"


def profile(sessions: int, seconds: float, method: str, env: dict[str, str], rate_hz: float = 200.0) -> dict:
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    proc, base = load_ws.start_server({"ORINET_MAX_SESSIONS": "1000", **env})
    raw = Path(tempfile.mkdtemp(prefix="profile-ws-")) / "stacks.txt"
    try:
        rec = subprocess.Popen([spy, "record", "--pid", str(proc.pid), "--format", "raw", "--rate", "100",
                                "--nonblocking", "--output", str(raw), "--duration", str(int(seconds + 6))],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(1.0)
        report = asyncio.run(load_ws.run_load_async(base, sessions, seconds, method, rate_hz=rate_hz,
                                                    server_pid=proc.pid, timeout_s=seconds * 20 + 60))
        rec.wait(60)
    finally:
        load_ws.stop_server(proc)
    counts: Counter = Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        bucket = classify(stack)
        if bucket is not None:
            counts[bucket] += int(n)
            total += int(n)
    s = report.summary()
    samples = s["samples_answered"]
    server_cpu_s = s.get("server_cpu_share", float("nan")) * report.wall_s
    return {"raw": str(raw), "sessions": sessions, "method": method, "summary": s, "counts": dict(counts), "total": total,
            "samples": samples, "server_cpu_s": server_cpu_s, "load": os.getloadavg()[0],
            "problems": report.problems[:5]}


def reclassify(raw: Path) -> tuple[dict, int]:
    """Bucket counts of a raw py-spy file (to re-read an earlier run with the rules above)."""
    counts: Counter = Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        bucket = classify(stack) if n.isdigit() else None
        if bucket is not None:
            counts[bucket] += int(n)
            total += int(n)
    return dict(counts), total


def print_profile(p: dict) -> None:
    s = p["summary"]
    us = p["server_cpu_s"] / max(1, p["samples"]) * 1e6
    print(f"\n{p['method']}, {p['sessions']} sessions: p50 {s['p50_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms, "
          f"answered {s['answered_samples_per_s']:.0f}/{s['offered_samples_per_s']:.0f} samples/s, server CPU "
          f"{s.get('server_cpu_share', float('nan')):.0%} of a core = {us:.1f} µs/sample, client CPU "
          f"{s['client_cpu_share']:.0%}, load {p['load']:.2f}, "
          f"problems {s['problems']}")
    print("| bucket | share of sampled server time | µs per sample |")
    print("|---|---|---|")
    for b in BUCKETS:
        c = p["counts"].get(b, 0)
        share = c / p["total"] if p["total"] else 0.0
        print(f"| {b} | {share:.0%} | {share * us:.1f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", default="30,60", help="comma-separated levels")
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--method", default=None, help="default: orinet (models/DEFAULT)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--server-repo", type=Path, default=None, help="serve another checkout (the code before a change)")
    a = ap.parse_args(argv)
    if a.server_repo is not None:
        load_ws.REPO = a.server_repo.resolve()
        os.environ["PYTHONPATH"] = str(load_ws.REPO)
    method = a.method or load_ws.default_method()
    out = []
    for n in (int(x) for x in a.sessions.split(",")):
        p = profile(n, a.seconds, method, {})
        print_profile(p)
        out.append(p)
    if a.json:
        a.json.write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
