"""The server's own cost of one streamed frame, without the socket: `Connection._answer` (parse, timeline,
rate cap, the push, the reply) and `_save` (note, and the write-behind save when due) for frames of 10
samples at 200 Hz, over N sessions of the default model, in one process. A script, not a test.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_frame.py [--sessions 100] [--frames 200] [--profile]

Prints µs per frame (wall and CPU). The WebSocket stack (uvicorn, websockets, Starlette) is what
`benchmarks/profile_ws.py` adds on top; this isolates the code in `service/`. Before/after comparisons
must run in the same window (on a 2-core x86 VM, no GPU, the speed changes by up to 2× within an hour):
run it on both trees.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks import load_ws
from service.api.runtime.connection import Connection
from service.api.runtime.context import AppContext
from service.api.settings import Settings


def _frames(n_frames: int) -> list[str]:
    """Batch frames of 10 samples with accel, as the load client sends them (`load_ws._frames`)."""
    plan = load_ws.SessionPlan("orinet", 10 * n_frames)
    return [text for _, text, _ in load_ws._frames(plan, load_ws.imu_stream(plan.n_samples), True)]


class _NoSocket:  # `_answer` and `_save` never touch the socket
    pass


async def _run(n_sessions: int, n_frames: int, profile: bool) -> tuple[float, float]:
    state = Path(tempfile.mkdtemp(prefix="bench-frame-")) / "state.sqlite"
    ctx = AppContext.build(Settings(state_backend="sqlite", state_path=str(state)))
    sessions = [ctx.sessions.create("orinet", np.array([1.0, 0, 0, 0]), np.zeros(3), None) for _ in range(n_sessions)]
    frames = _frames(n_frames)
    conns = [Connection(_NoSocket(), s, ctx) for s in sessions]

    async def go(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            for c in conns:
                out, _ = await c._answer(("text", frames[k]))
                if c._applied is not None:
                    await c._save(out)

    warm = min(20, n_frames // 5)
    await go(0, warm)
    prof = cProfile.Profile() if profile else None
    t, c = time.perf_counter(), time.process_time()
    if prof:
        prof.enable()
    await go(warm, n_frames)
    if prof:
        prof.disable()
    n = (n_frames - warm) * n_sessions
    wall, cpu = (time.perf_counter() - t) / n * 1e6, (time.process_time() - c) / n * 1e6
    ctx.durable.close()
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(20)
    return wall, cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=100)
    ap.add_argument("--frames", type=int, default=200, help="frames per session (the first fifth, ≤ 20, warm up)")
    ap.add_argument("--profile", action="store_true", help="cProfile the timed frames (slows them ~2×)")
    a = ap.parse_args()
    wall, cpu = asyncio.run(_run(a.sessions, a.frames, a.profile))
    print(f"{wall:.1f} µs per frame of 10 samples (wall), {cpu:.1f} µs CPU; {a.sessions} sessions of the default model")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
