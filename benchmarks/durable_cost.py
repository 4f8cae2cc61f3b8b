"""What durability costs per frame: `Durability.save` (snapshot + commit) after each applied frame.

    PYTHONPATH=. python benchmarks/durable_cost.py            # SQLite in a temporary folder; prints a table

For each method and frame size: the mean and p99 time of one save (µs) and the snapshot's size
(bytes), streaming 2000 samples, as the connection does it (the save runs before the reply is sent).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: the checkout's packages, `benchmarks` among them

from benchmarks.load_ws import imu_stream
from benchmarks.session_table import BIAS, Q0, push_frame, session_table
from service.api.runtime.store import SqliteStore


def measure(method: str, frame: int, n: int = 2000) -> tuple[float, float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        store = SqliteStore(Path(tmp) / "s.sqlite")
        table = session_table(store)
        s = table.create(method, Q0, BIAS, None)
        st = imu_stream(n)
        times = []
        for a in range(0, n, frame):
            from service.core.streaming import Samples

            _, op = push_frame(s, Samples(st.t_ns[a:a + frame], st.gyro_rad_s[a:a + frame], st.accel_m_s2[a:a + frame]))
            t0 = time.perf_counter()
            table.durable.save(s, ['{"quaternions":[]}'], op)
            times.append(time.perf_counter() - t0)
        size = len(store.get_session(s.session_id).snapshot)
        store.close()
    us = np.array(times) * 1e6
    return float(us.mean()), float(np.percentile(us, 99)), size


def main() -> None:
    methods = ["sins", "sins-tilt", "madgwick", "fusion"]
    if (REPO / "models" / "DEFAULT").is_file():
        methods.append("orinet")
    print("| method | samples/frame | save mean µs | save p99 µs | snapshot bytes |")
    print("|---|---|---|---|---|")
    for m in methods:
        for frame in (1, 100):
            mean, p99, size = measure(m, frame, 400 if frame == 1 else 2000)
            print(f"| {m} | {frame} | {mean:.0f} | {p99:.0f} | {size} |")


if __name__ == "__main__":
    main()
