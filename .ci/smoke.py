"""Smoke test of a running service (the Docker container in CI), loopback only, every wait bounded.

    .venv/bin/python .ci/smoke.py --port 8123

1. waits for /health;
2. creates a session (`orinet` when the server has a default model, else `sins-calibrated`) starting
   at the ground-truth quaternion of EuRoC V1_01_easy's first IMU sample inside the ground truth,
   with the gyro bias of the first 2 s (measured − true rate, BASELINES.md);
3. streams 10 s of IMU over the WebSocket in batches of 10, flushes, and checks: one unit quaternion
   per sample, in order, and the mean angle to the ground truth (first-state aligned) under a bound;
4. POST /evaluate with that sequence's two CSV files (default methods), polls the job to done,
   checks the rows and that plot.png is a PNG.
Exit status 0 on success; 1 with the reason otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core import quaternion as quat
from service.core.alignment import align_sequence, first_state_align
from service.core.segment import closed_form_bias
from service.formats.euroc import GT_REL, IMU_REL, load_sequence

SEQ = "V1_01_easy"
STREAM_S = 10.0
BATCH = 10
MAX_MEAN_ERROR_DEG = {"sins-calibrated": 3.0, "orinet": 10.0}  # sins-calibrated: 2.1° on the first 20 s
MAX_MEAN_ERROR_CLOSED_FORM_DEG = 3.0  # a default model calibrated in closed form (variant tilt): 10 s of V1_01


def fail(msg: str) -> None:
    print(f"smoke: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def wait_health(http: httpx.Client, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            r = http.get("/health")
            if r.status_code == 200:
                return r.json()
            last = f"HTTP {r.status_code}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.5)
    fail(f"/health did not answer 200 within {timeout_s} s (last: {last})")
    raise AssertionError


async def stream(ws_url: str, frames: list[str], timeout_s: float) -> list[dict]:
    from websockets.asyncio.client import connect

    got: list[dict] = []
    async with asyncio.timeout(timeout_s), connect(ws_url, max_size=None) as ws:
        hello = json.loads(await ws.recv())
        if hello.get("last_emitted_t_ns", "missing") is not None:
            fail(f"unexpected hello frame {hello}")
        for f in frames:
            await ws.send(f)
            reply = json.loads(await ws.recv())
            if "quaternions" not in reply:
                fail(f"expected a batch reply, got {reply}")
            got.extend(reply["quaternions"])
        await ws.send(json.dumps({"flush": True}))
        got.extend(json.loads(await ws.recv())["quaternions"])
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--timeout", type=float, default=300.0, help="bound for the evaluation job, s")
    ap.add_argument("--max-error-deg", type=float, default=None,
                    help=f"bound on the streamed mean angle; default {MAX_MEAN_ERROR_DEG}")
    ap.add_argument("--euroc", default=os.environ.get("ORINET_EUROC", str(REPO.parent / "shared" / "data" / "euroc")))
    args = ap.parse_args()
    base = f"http://{args.host}:{args.port}"
    http = httpx.Client(base_url=base, timeout=30)
    health = wait_health(http, 90)
    method = "orinet" if health.get("default_model") else "sins-calibrated"
    print(f"smoke: server up ({health['version']}), default model {health.get('default_model')}, method {method}")

    folder = Path(args.euroc) / SEQ
    aligned = align_sequence(load_sequence(folder))
    # The classical session gets the closed-form bias, and so does a default model whose card says
    # `calibration_method: closed-form` (variant tilt: calibrated integration inside the graph). The
    # LSTM networks get none: they take the gyro as recorded and have learned this IMU's typical bias,
    # so subtracting the whole bias again would correct it twice (their GA finds only the remainder).
    cards = {c["name"]: c for c in http.get("/models").json()["models"]}
    card = cards.get(health.get("default_model") or "", {})
    closed_form = method == "sins-calibrated" or card.get("training", {}).get("calibration_method") == "closed-form"
    bias = closed_form_bias(aligned, 2.0) if closed_form else np.zeros(3)
    a = aligned.head(STREAM_S)
    r = http.post("/sessions", json={"initial_quaternion": a.quat_gt_wxyz[0].tolist(), "method": method,
                                     "gyro_bias": bias.tolist()})
    if r.status_code != 201:
        fail(f"POST /sessions: {r.status_code} {r.text}")
    sid = r.json()["session_id"]
    samples = [{"t_ns": int(a.t_ns[i]), "gyro": a.gyro_rad_s[i].tolist(), "accel": a.accel_m_s2[i].tolist()}
               for i in range(len(a))]
    frames = [json.dumps({"samples": samples[i : i + BATCH]}) for i in range(0, len(samples), BATCH)]
    t0 = time.perf_counter()
    got = asyncio.run(stream(f"ws://{args.host}:{args.port}/sessions/{sid}/stream", frames, 120))
    wall = time.perf_counter() - t0
    t = np.array([g["t_ns"] for g in got], dtype=np.int64)
    q = np.array([g["q"] for g in got])
    if len(t) != len(a) or not np.array_equal(t, a.t_ns):
        fail(f"got {len(t)} quaternions for {len(a)} samples, or out of order")
    norm_err = float(np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)))
    if norm_err > 1e-6:
        fail(f"quaternions are not unit (max |‖q‖ − 1| = {norm_err:.2e})")
    err = quat.distance_deg(first_state_align(q, a.quat_gt_wxyz), a.quat_gt_wxyz)
    bound = args.max_error_deg if args.max_error_deg is not None else (
        MAX_MEAN_ERROR_CLOSED_FORM_DEG if method == "orinet" and closed_form else MAX_MEAN_ERROR_DEG[method])
    print(f"smoke: streamed {len(a)} samples ({STREAM_S:g} s) in {wall:.2f} s; angle to ground truth: "
          f"mean {err.mean():.3f}°, max {err.max():.3f}° (bound: mean < {bound}°)")
    if not err.mean() < bound:
        fail(f"mean angle to ground truth {err.mean():.3f}° ≥ {bound}°")
    http.delete(f"/sessions/{sid}")

    files = {"imu": ("data.csv", (folder / IMU_REL).read_bytes()),
             "groundtruth": ("gt.csv", (folder / GT_REL).read_bytes())}
    t0 = time.perf_counter()
    r = http.post("/evaluate", files=files, data={"name": SEQ})
    if r.status_code != 202:
        fail(f"POST /evaluate: {r.status_code} {r.text}")
    url = r.json()["status_url"]
    deadline = time.monotonic() + args.timeout
    while True:
        job = http.get(url).json()
        if job["status"] in ("done", "failed"):
            break
        if time.monotonic() > deadline:
            fail(f"evaluation job not done within {args.timeout} s (progress {job['progress']})")
        time.sleep(1.0)
    if job["status"] != "done":
        fail(f"evaluation job failed: {job['error']}")
    rows = [x for x in job["result"]["rows"] if x["sequence"] == SEQ]
    if not rows or not all(math.isfinite(x["theta_d_mean_deg"]) for x in rows):
        fail(f"bad rows {rows}")
    print(f"smoke: /evaluate done in {time.perf_counter() - t0:.1f} s: " +
          ", ".join(f"{x['method']} {x['theta_d_mean_deg']:.2f}°" for x in rows) +
          (f"; warnings: {job['result']['warnings']}" if job["result"]["warnings"] else ""))
    png = http.get(f"/jobs/{job['job_id']}/plot.png")
    if png.status_code != 200 or png.content[:8] != b"\x89PNG\r\n\x1a\n":
        fail(f"plot.png: {png.status_code} {png.headers.get('content-type')}")
    print("smoke: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
