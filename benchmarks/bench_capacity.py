"""Capacity and fairness: the sessions knee, the fairness run beside floods, offline samples/s.

    .venv/bin/python benchmarks/bench_capacity.py knee --method orinet:tilt-recipe --levels 10,30,60,100,150,200
    .venv/bin/python benchmarks/bench_capacity.py knee --method sins-tilt --plot out/knee_sins-tilt.png
    .venv/bin/python benchmarks/bench_capacity.py fairness --method orinet:tilt-recipe --seconds 20
    .venv/bin/python benchmarks/bench_capacity.py offline --sequence V1_01_easy

`--method` defaults to `orinet` (whatever models/DEFAULT names). The server is `orinet serve` in a
subprocess with the DEFAULT settings (nothing overridden; `ORINET_MAX_SESSIONS` is removed from the
environment), loopback, one server for the whole run.

knee: for each level, that many sessions stream 200 Hz EuRoC samples in frames of 10 in real time for
--seconds (`load_ws.run_session`, one asyncio client process), flush, and are *kept* (not deleted): the
sessions of the earlier levels are still in the table when the next level starts, finished: a finished
session must not count against `max_sessions` (else new sessions get 503). Latency as in
load_ws (due time of the frame → quaternion received, minus the (N−1)-sample lag); the first second of
each session is left out (`--no-bias`: sessions created with nothing measured, which run a model card's
`none` method). Every level checks every t_ns back once, in order; --verify-sessions of them
are also compared with an offline run of the same samples. Writes a markdown table (stdout, and --md)
and a plot (--plot: p50 and p99 against sessions, log scale).

fairness: --rt real-time sessions (10) as in knee, beside --floods clients (3) that send 2,000-sample
frames as fast as they can and never read their replies while the real-time sessions run; each flood
sends at most --flood-frames frames (so that the check after the run is bounded). Then the floods read
every reply (their frames are served at the rate cap, 2× sensor time after a 10 s burst, so this takes
a while), flush, and are checked like the others: every t_ns back once, in order.

offline: samples/s of the default model, `orinet:tilt-recipe`, `sins-tilt`, `vqf-calibrated` and
`madgwick-calibrated` on one sequence, in one process (method time only: the calibration and the
scoring excluded), and the whole `orinet evaluate` process of that sequence per method (wall time).

Every figure is printed with `os.getloadavg()` and whether `orinet train` runs. A script, not a test.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Self

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks import load_ws

FLOOD_BATCH = 2000
WARMUP_S = 1.0  # the first second of each session is not counted


def _load() -> str:
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def _default_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ORINET_") or k in ("ORINET_EUROC", "ORINET_MODELS_DIR")}
    return env


SERVER_REPO = REPO  # --server-repo: serve another checkout (a "before" tree) with this client
SERVER_ENV: dict[str, str] = {}  # --server-env KEY=VALUE: settings changed from the defaults (said in the output)


def start_default_server() -> tuple[subprocess.Popen, str]:
    """`orinet serve` with the default settings (this process's ORINET_* settings left out, but the data
    and models paths), serving SERVER_REPO with SERVER_ENV."""
    extra = SERVER_ENV.get("PYTHONPATH")  # e.g. a folder with a sitecustomize.py that traces the server
    env = {**_default_env(), **SERVER_ENV, "PYTHONPATH": os.pathsep.join([str(SERVER_REPO), *([extra] if extra else [])])}
    return load_ws.start_server(env, timeout_s=90, cwd=SERVER_REPO, exact_env=True)


def _latencies(results: list[load_ws.SessionResult], rate_hz: float) -> np.ndarray:
    skip = int(WARMUP_S * rate_hz)
    parts = [r.latency_ms[skip:] for r in results if len(r.latency_ms) > skip]
    return np.concatenate(parts) if parts else np.zeros(0)


GOLDEN = 0.6180339887498949


def plans_for(n: int, seconds: float, method: str, rate_hz: float, offset0: int = 0, in_step: bool = False,
              no_bias: bool = False):
    """n real-time sessions, frames of 10; unless `in_step`, each starts at its own phase of the frame period
    (golden-ratio spread: independent sensors are not in step; in step, every frame of a period arrives at once).
    `no_bias`: created with nothing measured (a model card's `none` method runs)."""
    period = 10 / rate_hz
    extra = {"gyro_bias": None} if no_bias else {}
    return [load_ws.SessionPlan(method, round(seconds * rate_hz), 10, rate_hz, 0, offset=(offset0 + i * 1009) % 20_000,
                                phase_s=0.0 if in_step else (i * GOLDEN % 1.0) * period, **extra)
            for i in range(n)]


async def _sessions(base: str, n: int, seconds: float, method: str, rate_hz: float, offset0: int = 0,
                    extra=None, in_step: bool = False, no_bias: bool = False) -> list[load_ws.SessionResult]:
    plans = plans_for(n, seconds, method, rate_hz, offset0, in_step, no_bias)
    start = asyncio.Event()
    ready: list = []
    n_extra = len(extra) if extra else 0

    async def release() -> None:
        while len(ready) < n + n_extra:
            await asyncio.sleep(0.01)
        start.set()

    coros = [load_ws.run_session(base, p, start, ready, keep_session=True, defer=True) for p in plans]
    if extra:
        coros += [e(start, ready) for e in extra]
    out = await asyncio.wait_for(asyncio.gather(*coros, release()), seconds * 30 + 300)
    return [load_ws.finish(r) if isinstance(r, load_ws.SessionResult) else r for r in out[:-1]]


def _verify(results: list[load_ws.SessionResult], method: str, k: int) -> int:
    ref = load_ws.default_reference(method)
    if ref is None or k <= 0:
        return 0
    some = [r for r in results if not r.problems][:k]
    load_ws.verify(some, ref, 1e-5 if method.startswith("orinet") else 1e-9)
    return len(some)


class LoopSampler:
    """The server's event-loop thread (its main thread) CPU share, sampled every `period_s` from
    /proc/PID/task/PID/stat while a level runs: the process's average hides a loop saturated for seconds
    (session creation and the drain are in it too). `busiest` is the largest share of one period."""

    def __init__(self, pid: int, period_s: float = 1.0):
        import threading

        self._pid = pid
        self.shares: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period_s,), daemon=True)

    def _run(self, period_s: float) -> None:
        c0, t0 = load_ws._proc_cpu_s(self._pid, self._pid), time.perf_counter()  # the main thread's tid = pid
        while not self._stop.wait(period_s):
            c1, t1 = load_ws._proc_cpu_s(self._pid, self._pid), time.perf_counter()
            self.shares.append((c1 - c0) / (t1 - t0))
            c0, t0 = c1, t1

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)

    @property
    def busiest(self) -> float:
        return max(self.shares) if self.shares else math.nan


def knee(a) -> int:
    method = a.method or load_ws.default_method()
    proc, base = start_default_server()
    rows = []
    try:
        for n in (int(x) for x in a.levels.split(",")):
            load0 = _load()
            cpu0 = load_ws._proc_cpu_s(proc.pid)
            t0 = time.perf_counter()
            ccpu0 = load_ws._cpu_s()
            try:
                with LoopSampler(proc.pid) as loop:
                    results = load_ws.run_client(_sessions(base, n, a.seconds, method, a.rate_hz, offset0=n,
                                                           in_step=a.in_step, no_bias=a.no_bias))
            except Exception as exc:  # noqa: BLE001 - a level far past the knee: recorded, and the run ends
                rows.append({"sessions": n, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan, "samples_back": 0,
                             "samples_sent": 0, "in_order": False, "verified": 0, "server_cpu": math.nan,
                             "client_cpu": math.nan, "load_before": load0, "load_after": _load(),
                             "problems": [f"the client gave up: {type(exc).__name__}: {str(exc)[:100]}"]})
                print(json.dumps(rows[-1]), flush=True)
                break
            client_cpu = (load_ws._cpu_s() - ccpu0) / (time.perf_counter() - t0)
            wall = time.perf_counter() - t0
            server_cpu = (load_ws._proc_cpu_s(proc.pid) - cpu0) / wall
            verified = _verify(results, method, a.verify_sessions)
            lat = _latencies(results, a.rate_hz)
            problems = [p for r in results for p in r.problems]
            back = sum(len(r.t_ns_got) for r in results)
            sent = sum(len(r.t_ns_sent) for r in results if r.t_ns_sent is not None)
            late = np.concatenate([r.send_late_ms for r in results if len(r.send_late_ms)] or [np.zeros(1)])
            row = {"sessions": n, "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99), "max_ms": float(lat.max()) if len(lat) else math.nan,
                   "client_send_late_p99_ms": _pct(late, 99),
                   "samples_back": back, "samples_sent": sent, "in_order": not problems, "verified": verified,
                   "server_cpu": server_cpu, "loop_busiest_s": loop.busiest, "client_cpu": client_cpu, "load_before": load0, "load_after": _load(), "problems": problems[:3]}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if a.md:
                a.md.write_text(knee_table(method, a, rows))
    finally:
        load_ws.stop_server(proc)
    md = knee_table(method, a, rows)
    print(md)
    if a.md:
        a.md.write_text(md)
    if a.plot:
        plot_knee(method, rows, a.plot)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else math.nan


def knee_table(method: str, a, rows: list[dict]) -> str:
    lines = [(f"`{method}`, frames of 10 at {a.rate_hz:g} Hz, {a.seconds:g} s per session, default settings, "
              f"training running: {load_ws.training_running()}"), "",
             "| sessions | p50 ms | p99 ms | max ms | client sent late, p99 ms | samples back / sent, in order | verified offline | server CPU | server loop thread, busiest second | client CPU | load (1/5/15 min) before → after |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = "yes" if r["in_order"] and r["samples_back"] == r["samples_sent"] else f"**no** ({'; '.join(r['problems'])[:80]})"
        lines.append(f"| {r['sessions']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} | "
                     f"{r.get('client_send_late_p99_ms', math.nan):.1f} | "
                     f"{r['samples_back']}/{r['samples_sent']} {ok} | {r['verified']} | {r['server_cpu']:.0%} | "
                     f"{r.get('loop_busiest_s', math.nan):.0%} | {r['client_cpu']:.0%} | "
                     f"{r['load_before']} → {r['load_after']} |")
    return "\n".join(lines) + "\n"


def plot_knee(method: str, rows: list[dict], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    n = [r["sessions"] for r in rows]
    ax.plot(n, [r["p50_ms"] for r in rows], "o-", label="p50")
    ax.plot(n, [r["p99_ms"] for r in rows], "s-", label="p99")
    ax.axhline(100, color="grey", ls="--", lw=1, label="100 ms")
    ax.set_yscale("log")
    ax.set_xlabel("concurrent real-time sessions (200 Hz, frames of 10)")
    ax.set_ylabel("latency, ms")
    busy = ", training running" if load_ws.training_running() else ""  # the machine's state, as the table says
    ax.set_title(f"{method}: sessions knee (2-core VM, server and client on it{busy})")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


# ---------------------------------------------------------------------------------------------
# Fairness
# ---------------------------------------------------------------------------------------------


def flood(base: str, method: str, max_frames: int, rt_done: asyncio.Event, out: dict):
    """A client that sends 2,000-sample frames as fast as it can and reads nothing until `rt_done`."""
    import httpx
    from websockets.asyncio.client import connect

    async def run(start: asyncio.Event, ready: list) -> load_ws.SessionResult:
        res = load_ws.SessionResult(load_ws.SessionPlan(method, max_frames * FLOOD_BATCH, FLOOD_BATCH))
        async with httpx.AsyncClient(base_url=base, timeout=30) as http:
            r = await http.post("/sessions", json={"initial_quaternion": load_ws.Q0, "method": method})
            made = r.json()
            res.session_id = made["session_id"]
            stream = load_ws.imu_stream(max_frames * FLOOD_BATCH, 50_000)
            async with connect(base.replace("http", "ws", 1) + made["stream_url"], max_size=None, compression=None,
                               open_timeout=30) as ws:
                json.loads(await ws.recv())  # the first frame
                frames = load_ws._frames(res.plan, stream, True)
                res.t_ns_sent = stream.t_ns
                ready.append(res)
                await start.wait()
                t0 = time.perf_counter()
                sent = 0
                for _, payload, _ in frames:
                    if rt_done.is_set():
                        break
                    await ws.send(payload)  # as fast as the transport takes it (waits when the server stops reading)
                    sent += 1
                out.setdefault("sent", []).append((sent, time.perf_counter() - t0))
                await rt_done.wait()
                for _ in range(sent):
                    reply = json.loads(await asyncio.wait_for(ws.recv(), 300))
                    for item in reply.get("quaternions", []):
                        res.t_ns_got.append(item["t_ns"])
                        res.quats.append(item["q"])
                await ws.send('{"flush":true}')
                tail = json.loads(await asyncio.wait_for(ws.recv(), 60))
                for item in tail.get("quaternions", []):
                    res.t_ns_got.append(item["t_ns"])
                    res.quats.append(item["q"])
                n = sent * FLOOD_BATCH
                res.t_ns_sent = stream.t_ns[:n]
                res.plan = load_ws.SessionPlan(method, n, FLOOD_BATCH, offset=50_000, gyro_bias=(0.0, 0.0, 0.0))
                out.setdefault("drain_s", []).append(time.perf_counter() - t0)
        load_ws._check(res)
        return res

    return run


def fairness(a) -> int:
    method = a.method or load_ws.default_method()
    proc, base = start_default_server()
    info: dict = {}
    try:
        load0 = _load()

        async def both():
            rt_done = asyncio.Event()
            floods = [flood(base, method, a.flood_frames, rt_done, info) for _ in range(a.floods)]
            rt_task = asyncio.create_task(_rt_then_signal(base, a, method, rt_done, floods))
            return await rt_task

        rt, fl = load_ws.run_client(both())
    finally:
        load_ws.stop_server(proc)
    lat = _latencies(rt, a.rate_hz)
    rt_problems = [p for r in rt for p in r.problems]
    fl_problems = [p for r in fl for p in r.problems]
    row = {"method": method, "rt_sessions": a.rt, "floods": a.floods, "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99),
           "max_ms": float(lat.max()) if len(lat) else math.nan,
           "rt_back_in_order": not rt_problems, "rt_samples": sum(len(r.t_ns_got) for r in rt),
           "flood_back_in_order": not fl_problems, "flood_samples": sum(len(r.t_ns_got) for r in fl),
           "flood_frames_sent_and_s": info.get("sent"), "flood_drain_s": info.get("drain_s"),
           "load_before": load0, "load_after": _load(), "training_running": load_ws.training_running(),
           "problems": (rt_problems + fl_problems)[:5]}
    print(json.dumps(row, indent=2))
    if a.json:
        a.json.write_text(json.dumps(row, indent=2))
    return 0 if not (rt_problems or fl_problems) and row["p99_ms"] <= 100 else 1


async def _rt_then_signal(base, a, method, rt_done: asyncio.Event, floods):
    """The real-time sessions and the floods start together; the floods read once the real-time ones end."""
    plans = plans_for(a.rt, a.seconds, method, a.rate_hz)
    start = asyncio.Event()
    ready: list = []

    async def release() -> None:
        while len(ready) < len(plans) + len(floods):
            await asyncio.sleep(0.01)
        start.set()

    async def rt_sessions():
        out = await asyncio.gather(*(load_ws.run_session(base, p, start, ready, keep_session=True, defer=True)
                                     for p in plans))
        rt_done.set()
        return [load_ws.finish(r) for r in out]

    rel = asyncio.create_task(release())
    fl_tasks = [asyncio.create_task(f(start, ready)) for f in floods]
    rt = await asyncio.wait_for(rt_sessions(), a.seconds * 30 + 300)
    fl = await asyncio.wait_for(asyncio.gather(*fl_tasks), 900)
    await rel
    return list(rt), list(fl)


# ---------------------------------------------------------------------------------------------
# Offline
# ---------------------------------------------------------------------------------------------


def offline(a) -> int:
    from service import paths
    from service.core import catalogue
    from service.core.alignment import align_sequence
    from service.formats.euroc import load_sequence
    from service.workflows import model_runs

    seq_dir = paths.euroc_root() / a.sequence
    aligned = align_sequence(load_sequence(seq_dir))
    gains = catalogue.load_tuned_gains()
    # sins-tilt's compiled loop is loaded once per process (as `orinet serve` does at start-up): not in a
    # method's time; the `orinet evaluate` process times below include it
    from service.core import tilt_kernel

    print(f"tilt_kernel.warm(): {tilt_kernel.warm():.2f} s (numba: the compiled loop loaded or compiled)", flush=True)
    rows = []
    for m in a.methods.split(","):
        load0 = _load()
        t0 = time.perf_counter()
        if m == "orinet" or m.startswith("orinet:"):
            run = model_runs.run_model_detailed(m, [aligned], 2.0)
            rate = run.samples_per_s
        else:
            catalogue.run_offline(m, aligned, 2.0, catalogue.gains_for(catalogue.get(m), gains))
            rate = len(aligned) / (time.perf_counter() - t0)
        rows.append({"method": m, "samples": len(aligned), "samples_per_s": rate, "load": load0})
        print(json.dumps(rows[-1]), flush=True)
    if a.process:
        for r in rows:
            load0 = _load()
            t0 = time.perf_counter()
            cmd = [sys.executable, "-m", "service.cli", "evaluate", str(seq_dir), "--method", r["method"], "--calib-seconds", "2"]
            p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
            r["process_s"] = time.perf_counter() - t0
            r["process_rc"] = p.returncode
            r["process_load"] = load0
            print(json.dumps(r), flush=True)
    lines = [f"{a.sequence}, {len(aligned)} samples; training running: {load_ws.training_running()}", "",
             "| method | samples/s (method only) | `orinet evaluate` process, s | load (1/5/15 min) |", "|---|---|---|---|"]
    for r in rows:
        ps = f"{r['process_s']:.2f}" if "process_s" in r else "–"
        lines.append(f"| `{r['method']}` | {r['samples_per_s']:,.0f} | {ps} | {r['load']} |")
    md = "\n".join(lines) + "\n"
    print(md)
    if a.md:
        a.md.write_text(md)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("knee")
    k.add_argument("--method", default=None, help="default: orinet (models/DEFAULT)")
    k.add_argument("--levels", default="10,30,60,100,150,200")
    k.add_argument("--seconds", type=float, default=20.0)
    k.add_argument("--rate-hz", type=float, default=200.0)
    k.add_argument("--in-step", action="store_true", help="every session's frames at the same instant (the old load_ws schedule)")
    k.add_argument("--verify-sessions", type=int, default=3, help="sessions per level compared with an offline run")
    k.add_argument("--no-bias", action="store_true",
                   help="sessions created with nothing measured (no gyro_bias: a model card's `none` method runs)")
    k.add_argument("--md", type=Path)
    k.add_argument("--plot", type=Path)
    k.add_argument("--json", type=Path)
    f = sub.add_parser("fairness")
    f.add_argument("--method", default=None)
    f.add_argument("--rt", type=int, default=10)
    f.add_argument("--floods", type=int, default=3)
    f.add_argument("--flood-frames", type=int, default=6, help="frames of 2,000 samples each flood sends at most")
    f.add_argument("--seconds", type=float, default=20.0)
    f.add_argument("--rate-hz", type=float, default=200.0)
    f.add_argument("--json", type=Path)
    o = sub.add_parser("offline")
    o.add_argument("--sequence", default="V1_01_easy")
    o.add_argument("--methods", default="orinet,orinet:tilt-recipe,sins-tilt,vqf-calibrated,madgwick-calibrated")
    o.add_argument("--process", action="store_true", help="also time the whole `orinet evaluate` process per method")
    o.add_argument("--md", type=Path)
    for p in (k, f):
        p.add_argument("--server-repo", type=Path, default=REPO, help="serve this checkout (e.g. the code before)")
        p.add_argument("--server-env", action="append", default=[], help="KEY=VALUE for the server (default: none)")
    a = ap.parse_args(argv)
    global SERVER_REPO
    if a.cmd in ("knee", "fairness"):
        SERVER_REPO = a.server_repo.resolve()
        SERVER_ENV.update(kv.split("=", 1) for kv in a.server_env)
        print(f"server: {SERVER_REPO}, settings changed: {SERVER_ENV or 'none'}; load {_load()}", flush=True)
    return {"knee": knee, "fairness": fairness, "offline": offline}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
