"""The sessions knee: how many 200 Hz sessions the service serves in real time (cross-session micro-batching).

    .venv/bin/python benchmarks/bench_sessions.py --random-compact            # a random compact model (torch)
    .venv/bin/python benchmarks/bench_sessions.py --method orinet             # the default model (models/DEFAULT)
    .venv/bin/python benchmarks/bench_sessions.py --method sins-calibrated --levels 1,50,100
    .venv/bin/python benchmarks/bench_sessions.py --jobs                      # /evaluate throughput, GA time

Starts `orinet serve` in a subprocess (loopback), then for each level in --levels runs that many
concurrent sessions for --seconds, each streaming 200 Hz IMU samples in frames of 10 (20 frames/s),
all from this one process on one asyncio loop (`benchmarks/load_ws.py`). A level passes when p99
end-to-end latency (sample due → its quaternion received, minus the (N − 1)-sample algorithmic lag;
see load_ws.py) is ≤ --max-p99-ms (100 ms), the answered sample rate keeps up with the offered one
(≥ 99 %), and every load_ws check holds (nothing dropped, duplicated, reordered; error frames counted).
A failing level is run again (--retries, default 1: a shared machine stalls now and then) and fails only
if every try fails. The knee is the first level that fails; the levels after it are skipped. Bad frames are not
injected here (--bad-frames 0). Prints a markdown table with the client's and the server's CPU share
(of one core; the machine has `nproc` cores), the latency counted from the actual send as well (the
difference is the client's own lateness: a busy client machine, or TCP backpressure from the server),
and whether `orinet train` was running.

--jobs instead times the HTTP jobs on EuRoC V1_01_easy (whole sequence, uploaded as the two CSVs):
`POST /evaluate` per method (upload → job done; samples/s = IMU samples in the ground-truth span / job
time, the upload excluded), and the GA calibration job (`POST /sessions/ID/calibration`, the first
--ga-seconds s of V1_01 as a segment with the ground-truth orientation at its first sample; wall time
from submission to done, and the generations run). A script, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks import load_ws
from service import paths


def retry_note(s: dict) -> str:
    return f" (try {s['attempt']})" if s.get("attempt", 1) > 1 else ""


def level_ok(s: dict, max_p99_ms: float) -> tuple[bool, str]:
    if s["problems"]:
        return False, f"{s['problems']} check(s) failed"
    if not s["p99_ms"] <= max_p99_ms:
        return False, f"p99 {s['p99_ms']:.0f} ms > {max_p99_ms:g} ms"
    if s["answered_samples_per_s"] < 0.99 * s["offered_samples_per_s"]:
        return False, f"answered {s['answered_samples_per_s']:.0f}/s < offered {s['offered_samples_per_s']:.0f}/s"
    return True, "ok"


def _wait_job(http, url: str, timeout_s: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = http.get(url).json()
        if job["status"] in ("done", "failed"):
            return job
        time.sleep(0.02)
    raise RuntimeError(f"job {url} not done within {timeout_s:g} s")


def bench_jobs(base: str, net_method: str, ga_seconds: float) -> list[dict]:
    """Time /evaluate per method and the GA calibration job on V1_01_easy (see the module docstring)."""
    import httpx

    from service.core.alignment import align_sequence
    from service.formats.euroc import GT_REL, IMU_REL, load_sequence

    d = load_ws.euroc_root() / "V1_01_easy"
    imu_b, gt_b = (d / IMU_REL).read_bytes(), (d / GT_REL).read_bytes()
    aligned = align_sequence(load_sequence(d))
    n = len(aligned.t_ns)
    rows = []
    with httpx.Client(base_url=base, timeout=120) as http:
        for m in (net_method, "sins-calibrated", "sins-tilt"):
            t0 = time.perf_counter()
            r = http.post("/evaluate", files={"imu": ("data.csv", imu_b), "groundtruth": ("gt.csv", gt_b)},
                          data={"methods": m, "calib_seconds": "2"})
            r.raise_for_status()
            t1 = time.perf_counter()
            job = _wait_job(http, r.json()["status_url"])
            t2 = time.perf_counter()
            row = next((x for x in (job.get("result") or {}).get("rows", []) if x["sequence"] != "mean"), {})
            rows.append({"what": f"POST /evaluate methods={m}", "status": job["status"], "upload_s": t1 - t0,
                         "job_s": t2 - t1, "samples": n, "samples_per_s": n / (t2 - t1),
                         "theta_d_mean_deg": row.get("theta_d_mean_deg"), "error": job.get("error")})
        k = int(ga_seconds * 200) + 1
        q0 = aligned.quat_gt_wxyz[0].tolist()
        sid = http.post("/sessions", json={"initial_quaternion": q0, "method": net_method}).json()["session_id"]
        body = {"samples": [{"t_ns": int(aligned.t_ns[i]), "gyro": aligned.gyro_rad_s[i].tolist(),
                             "accel": aligned.accel_m_s2[i].tolist()} for i in range(k)], "quaternion": q0}
        t0 = time.perf_counter()
        r = http.post(f"/sessions/{sid}/calibration", json=body)
        r.raise_for_status()
        job = _wait_job(http, r.json()["status_url"])
        rows.append({"what": f"GA calibration job, {ga_seconds:g} s segment ({k} samples), {net_method}",
                     "status": job["status"], "job_s": time.perf_counter() - t0,
                     "generations": (job.get("result") or {}).get("generations"),
                     "gyro_bias": (job.get("result") or {}).get("gyro_bias"), "error": job.get("error")})
        http.delete(f"/sessions/{sid}")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default=None, help="default: orinet with models/DEFAULT, else --random-compact")
    ap.add_argument("--random-compact", action="store_true", help="serve a randomly initialised compact model")
    ap.add_argument("--levels", default="1,10,20,30,40,50,60,80", help="session counts, ascending")
    ap.add_argument("--seconds", type=float, default=8.0, help="streaming time per level, s")
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--max-p99-ms", type=float, default=100.0)
    ap.add_argument("--budget-s", type=float, default=115.0, help="stop starting levels after this long")
    ap.add_argument("--verify", action="store_true", help="also compare every session with an offline run")
    ap.add_argument("--retries", type=int, default=1, help="re-runs of a failing level before it counts as failed")
    ap.add_argument("--jobs", action="store_true", help="time /evaluate and the GA calibration job instead")
    ap.add_argument("--ga-seconds", type=float, default=2.0, help="--jobs: calibration segment length, s")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    env: dict[str, str] = {}
    method = args.method
    if method is None and not args.random_compact and (paths.models_dir() / "DEFAULT").is_file():
        method = "orinet"
    if method is None or args.random_compact:
        root, name = load_ws.random_compact_models_dir()
        env["ORINET_MODELS_DIR"] = os.environ["ORINET_MODELS_DIR"] = str(root)
        method = method or f"orinet:{name}"
    levels = [int(x) for x in args.levels.split(",")]
    training = load_ws.training_running()
    busy = load_ws.busy_processes()
    jitter = load_ws.timer_jitter_ms()
    print(f"other busy processes at the start: {busy or 'none'}; load average {os.getloadavg()}; idle asyncio "
          f"timer lateness p50/p99/max {jitter['p50_ms']:.1f}/{jitter['p99_ms']:.1f}/{jitter['max_ms']:.1f} ms",
          file=sys.stderr)
    if args.jobs:
        proc, base = load_ws.start_server(env)
        try:
            rows = bench_jobs(base, method, args.ga_seconds)
        finally:
            load_ws.stop_server(proc)
        print(f"\nV1_01_easy, `orinet train` running: {training}; other busy processes: {'; '.join(busy) or 'none'}\n")
        print("| job | status | upload s | job s | samples/s | θ_D mean ° | note |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            sps = f"{r['samples_per_s']:.0f}" if "samples_per_s" in r else "—"
            th = f"{r['theta_d_mean_deg']:.2f}" if r.get("theta_d_mean_deg") is not None else "—"
            up = f"{r['upload_s']:.2f}" if "upload_s" in r else "—"
            note = r.get("error") or (f"{r['generations']} generations, bias {r['gyro_bias']}" if "generations" in r else "")
            print(f"| {r['what']} | {r['status']} | {up} | {r['job_s']:.2f} | {sps} | {th} | {note} |")
        if args.json:
            args.json.write_text(json.dumps({"method": method, "training_running": training, "busy": busy, "rows": rows},
                                            indent=2))
        return 0
    t_start = time.monotonic()
    proc, base = load_ws.start_server({**env, "ORINET_MAX_SESSIONS": str(max(levels) + 8)})
    rows: list[dict] = []
    knee = None
    try:
        import httpx

        window = None
        for n in levels:
            if time.monotonic() - t_start > args.budget_s:
                print(f"(budget of {args.budget_s:g} s used: levels from {n} on not run)", file=sys.stderr)
                break
            for attempt in range(1 + args.retries):  # a shared machine stalls now and then: retry a failed level
                report = load_ws.run_load(base, n, args.seconds, method, batch=args.batch, server_pid=proc.pid,
                                          timeout_s=args.seconds * 6 + 60,
                                          reference=load_ws.default_reference(method) if args.verify else None,
                                          atol=1e-5 if method.startswith("orinet") else 1e-9)
                s = report.summary()
                window = window or (report.results[0].window_size if report.results else None)
                s["ok"], s["why"] = level_ok(s, args.max_p99_ms)
                s["attempt"] = attempt + 1
                rows.append(s)
                print(f"{n} sessions (try {attempt + 1}): p99 {s['p99_ms']:.1f} ms, {s['why']}", file=sys.stderr)
                if s["ok"]:
                    break
            if not s["ok"]:
                knee = n
                break
        metrics = httpx.get(f"{base}/metrics", timeout=10).text
    finally:
        load_ws.stop_server(proc)
    batch_line = next((ln for ln in metrics.splitlines() if ln.startswith("orinet_batch_size_sum")), "")
    count_line = next((ln for ln in metrics.splitlines() if ln.startswith("orinet_batch_size_count")), "")
    mean_batch = (float(batch_line.split()[-1]) / float(count_line.split()[-1])) if batch_line and count_line else None
    passed = [r["sessions"] for r in rows if r["ok"]]
    mb = f"{mean_batch:.1f}" if mean_batch else "n/a"
    print(f"\nmethod {method} (window N = {window}), {args.batch} samples/frame at 200 Hz, {args.seconds:g} s per level, "
          f"`orinet train` running: {training}; mean worker batch (sessions per engine call) over the run: {mb}")
    print(f"other busy processes at the start: {'; '.join(busy) or 'none'}; noise floor (an idle asyncio timer at "
          f"20 Hz, fired late by) p50/p99/max {jitter['p50_ms']:.1f}/{jitter['p99_ms']:.1f}/{jitter['max_ms']:.1f} ms")
    print("\n| sessions | p50 ms | p99 ms | max ms | p50 / p99 ms from send | client late p99 ms | "
          "answered/offered samples/s | client CPU | server CPU | server RSS MB | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for s in rows:
        print(f"| {s['sessions']} | {s['p50_ms']:.1f} | {s['p99_ms']:.1f} | {s['max_ms']:.1f} | "
              f"{s['p50_from_send_ms']:.1f} / {s['p99_from_send_ms']:.1f} | {s['client_send_late_p99_ms']:.1f} | "
              f"{s['answered_samples_per_s']:.0f}/{s['offered_samples_per_s']:.0f} | {s['client_cpu_share']:.0%} | "
              f"{s['server_cpu_share']:.0%} | {s['server_rss_kb_end'] / 1024:.0f} | {s['why']}"
              f"{retry_note(s)} |")
    if knee is not None:
        print(f"\nknee: {knee} sessions (the last level served in real time: {max(passed) if passed else 'none'})")
    else:
        print(f"\nno knee up to {max(passed) if passed else 0} sessions (every level run passed)")
    if args.json:
        args.json.write_text(json.dumps({"method": method, "window_n": window, "training_running": training,
                                         "busy": busy, "timer_jitter": jitter, "knee": knee, "mean_batch": mean_batch, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
