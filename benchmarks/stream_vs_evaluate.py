"""A live session equals the offline run: 60 s of V1_01_easy over one WebSocket equal `orinet evaluate`.

1. Cut the first 60 s of V1_01_easy's IMU inside the ground-truth span (and the ground truth over the
   same span) into an ASL folder.
2. `orinet evaluate CUT --method orinet --calib-seconds 0 --save-estimates DIR` (no calibration).
3. Start `orinet serve`, create an `orinet` session with q0 = the ground truth at the first sample
   and no bias, stream the same samples in frames of 10 with `service.client.Client` (one frame in
   flight: a frame's round trip is one `send`), flush, and compare every quaternion with the saved CSV
   (max abs difference; the target is ≤ 1e-6).

    .venv/bin/python benchmarks/stream_vs_evaluate.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks.load_ws import start_server, stop_server
from service.client import Client, Quaternions
from service.core.alignment import align_sequence
from service.formats.estimates import read_estimate_csv
from service.formats.euroc import GT_REL, IMU_REL, load_sequence


def cut_sequence(src: Path, dst: Path, seconds: float) -> np.ndarray:
    """Write the IMU rows in [t0, t0 + seconds] (t0 = first IMU sample inside the ground truth) and
    all ground-truth rows; returns the IMU t_ns written."""
    a = align_sequence(load_sequence(src))
    t0 = int(a.t_ns[0])
    t1 = t0 + round(seconds * 1e9)  # s → ns
    for rel, lo, hi in ((IMU_REL, t0, t1), (GT_REL, None, None)):
        lines = (src / rel).read_text().splitlines()
        keep = [lines[0]]
        for ln in lines[1:]:
            t = int(ln.split(",", 1)[0])
            if lo is None or lo <= t <= hi:  # ground truth: every row (evaluation crops to the IMU span)
                keep.append(ln)
        out = dst / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("\n".join(keep) + "\n")
    return a.t_ns[(a.t_ns >= t0) & (a.t_ns <= t1)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("ORINET_EUROC", ROOT.parent / "shared/data/euroc")))
    ap.add_argument("--seconds", type=float, default=60.0)
    a = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        cut = Path(tmp) / "V1_01_easy"
        t_ns = cut_sequence(a.data / "V1_01_easy", cut, a.seconds)
        est_dir = Path(tmp) / "est"
        subprocess.run([sys.executable, "-m", "service.cli", "evaluate", str(cut), "--method", "orinet",
                        "--calib-seconds", "0", "--save-estimates", str(est_dir), "--quiet"], check=True, cwd=ROOT)
        offline = read_estimate_csv(est_dir / "V1_01_easy" / "orinet.csv")
        seq = align_sequence(load_sequence(cut))
        imu = seq
        proc, base = start_server()
        try:
            parts: list[Quaternions] = []
            lat_ms: list[float] = []
            with Client(base) as client:
                sid = client.create_session("orinet", initial_quaternion=seq.quat_gt_wxyz[0]).session_id
                with client.stream(sid, frame_samples=10, in_flight=1) as stream:
                    for i in range(0, len(imu), 10):
                        t_send = time.perf_counter()
                        parts.append(stream.send(imu.t_ns[i : i + 10], imu.gyro_rad_s[i : i + 10]))
                        lat_ms.append((time.perf_counter() - t_send) * 1e3)
                    parts.append(stream.flush())
        finally:
            stop_server(proc)
    got = Quaternions.concat(parts)
    t_stream, q_stream = got.t_ns, got.quat_wxyz
    same_t = np.array_equal(t_stream, offline.t_ns) and np.array_equal(t_stream, t_ns)
    diff = float(np.abs(q_stream - offline.quat_wxyz).max()) if same_t else float("nan")
    print(f"{len(t_ns)} samples ({a.seconds:g} s of V1_01_easy), frames of 10: timestamps identical: {same_t}; "
          f"max |q_stream − q_evaluate| = {diff:.3g} (target ≤ 1e-6); frame round trip p50 "
          f"{np.percentile(lat_ms, 50):.2f} ms, p99 {np.percentile(lat_ms, 99):.2f} ms (sent back to back)")
    return 0 if same_t and diff <= 1e-6 else 1


if __name__ == "__main__":
    sys.exit(main())
