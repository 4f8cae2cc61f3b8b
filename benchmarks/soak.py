"""Soak: moderate load for --minutes; server memory at start and end, no leaked sessions.

    .venv/bin/python benchmarks/soak.py --minutes 10 --random-compact      # 5 slots, a random compact model
    .venv/bin/python benchmarks/soak.py --minutes 1 --methods sins-calibrated,sins-tilt

Starts `orinet serve` in a subprocess (loopback). --slots concurrent slots (default 5), each, until the
time is up: create a session (methods in turn from --methods), stream 20–60 s of 200 Hz samples in
frames of 10 in real time with --bad-frames bad frames among them, flush, delete it
(`benchmarks/load_ws.py`, with all its checks: nothing dropped, duplicated or reordered, every error
frame answered as expected). The server's VmRSS (`/proc/PID/status`) is sampled every --sample-s.
At the end `GET /sessions` must show 0 sessions and 0 connections (no leak). Prints RSS at start,
after the first minute (warm), at the end, and the sessions run. Exit status 1 on any problem. Stops by
itself (hard limit: --minutes + 3). A script, not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks import load_ws


async def soak(base: str, pid: int, minutes: float, methods: list[str], slots: int, bad_frames: int,
               sample_s: float, seed: int) -> dict:
    import httpx

    rng = random.Random(seed)
    t0 = time.monotonic()
    end = t0 + minutes * 60
    rss: list[tuple[float, int]] = [(0.0, load_ws.rss_kb(pid))]
    results: list[load_ws.SessionResult] = []
    started = asyncio.Event()
    started.set()
    counter = 0

    async def slot(k: int) -> None:
        nonlocal counter
        await asyncio.sleep(k * 2.0)  # stagger the slots
        while True:
            left = end - time.monotonic()
            if left < 5:
                return
            seconds = min(left - 2, rng.uniform(20, 60))
            method = methods[counter % len(methods)]
            plan = load_ws.SessionPlan(method, int(seconds * load_ws.SAMPLE_RATE_HZ), bad_frames=bad_frames,
                                       offset=rng.randrange(0, 20_000))
            counter += 1
            res = await load_ws.run_session(base, plan, started, [])
            results.append(res)

    async def sampler() -> None:
        while time.monotonic() < end:
            await asyncio.sleep(sample_s)
            rss.append((time.monotonic() - t0, load_ws.rss_kb(pid)))

    await asyncio.wait_for(asyncio.gather(sampler(), *(slot(k) for k in range(slots))), minutes * 60 + 180)
    async with httpx.AsyncClient(base_url=base, timeout=10) as http:
        summary = (await http.get("/sessions")).json()
    rss.append((time.monotonic() - t0, load_ws.rss_kb(pid)))
    warm = next((kb for t, kb in rss if t >= 60), rss[-1][1])
    problems = [f"session {i} ({r.plan.method}): {p}" for i, r in enumerate(results) for p in r.problems]
    if summary["sessions"] != 0 or summary["connected"] != 0:
        problems.append(f"GET /sessions at the end: {summary} (expected 0 sessions, 0 connected)")
    return {
        "minutes": minutes, "slots": slots, "methods": methods, "sessions_run": len(results),
        "samples_answered": sum(len(r.t_ns_got) for r in results),
        "error_frames": sum(sum(r.errors_got.values()) for r in results),
        "rss_kb_start": rss[0][1], "rss_kb_warm_1min": warm, "rss_kb_end": rss[-1][1],
        "rss_kb_max": max(kb for _, kb in rss), "rss_series": rss, "sessions_at_end": summary,
        "p99_ms": float(load_ws.np.percentile(load_ws.np.concatenate([r.latency_ms for r in results]), 99))
        if results else None,
        "problems": problems,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--slots", type=int, default=5, help="sessions alive at once")
    ap.add_argument("--methods", default=None, help="comma list; default: the network model, sins-calibrated, sins-tilt")
    ap.add_argument("--random-compact", action="store_true", help="serve a randomly initialised compact model")
    ap.add_argument("--bad-frames", type=int, default=3, help="bad frames per session")
    ap.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not 0 < args.minutes <= 60:
        ap.error("--minutes must be in (0, 60]")
    env: dict[str, str] = {}
    net = "orinet" if (REPO / "models" / "DEFAULT").is_file() and not args.random_compact else None
    if args.random_compact or (net is None and args.methods is None):
        root, name = load_ws.random_compact_models_dir()
        env["ORINET_MODELS_DIR"] = os.environ["ORINET_MODELS_DIR"] = str(root)
        net = f"orinet:{name}"
    methods = args.methods.split(",") if args.methods else [net, "sins-calibrated", "sins-tilt"]
    training = load_ws.training_running()
    proc, base = load_ws.start_server(env)
    try:
        out = asyncio.run(soak(base, proc.pid, args.minutes, methods, args.slots, args.bad_frames, args.sample_s,
                               args.seed))
    finally:
        rc = load_ws.stop_server(proc)
    out["training_running_at_start"] = training
    out["server_exit"] = rc
    mb = 1024.0
    print(f"\nsoak {args.minutes:g} min, {args.slots} slots, methods {', '.join(methods)}; `orinet train` running "
          f"at start: {training}")
    print(f"sessions run: {out['sessions_run']}, samples answered: {out['samples_answered']}, error frames "
          f"(injected, all answered as expected unless listed below): {out['error_frames']}, p99 {out['p99_ms']:.1f} ms")
    print(f"server RSS: start {out['rss_kb_start'] / mb:.1f} MB, after 1 min {out['rss_kb_warm_1min'] / mb:.1f} MB, "
          f"end {out['rss_kb_end'] / mb:.1f} MB, max {out['rss_kb_max'] / mb:.1f} MB")
    print(f"GET /sessions at the end: {json.dumps(out['sessions_at_end'])}")
    for p in out["problems"][:20]:
        print("PROBLEM:", p)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    print("OK" if not out["problems"] else f"FAILED ({len(out['problems'])} problems)")
    return 0 if not out["problems"] else 1


if __name__ == "__main__":
    sys.exit(main())
