"""Run by .ci/check_install.sh with the python of a fresh venv into which the package was `pip
install`ed (not editable), from a folder that is not the checkout: the installed wheel alone must give a
working `orinet estimate`, `from service import Estimator` and `orinet serve`, with its shipped models
and without torch. Exits non-zero with the reason on the first failure."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

BIN = Path(sys.executable).parent


def fail(msg: str) -> None:
    raise SystemExit(f"check-install: {msg}")


def main() -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        fail("torch is importable in the runtime-only install")
    import service
    from service import Estimator, paths
    from service.core import simulate as sim

    pkg = Path(service.__file__).resolve().parent
    if "site-packages" not in str(pkg):
        fail(f"service is imported from {pkg}, not from the installed wheel")
    models = paths.models_dir()
    if not (models / "DEFAULT").is_file():
        fail(f"no shipped models: {models}/DEFAULT is missing")
    print(f"models from {models}: default {(models / 'DEFAULT').read_text().strip()}")

    version = subprocess.run([BIN / "orinet", "--version"], capture_output=True, text=True, check=True).stdout
    print(version.strip())

    work = Path(tempfile.mkdtemp())
    seq = sim.simulate(sim.SmoothMotion(rest_s=2.0), duration_s=10.0, rate_hz=200.0, seed=3)
    sim.write_asl(seq, work / "rec", gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    csv = work / "rec" / "mav0" / "imu0" / "data.csv"
    out = work / "estimate.csv"
    r = subprocess.run([BIN / "orinet", "estimate", str(csv), "--out", str(out)], capture_output=True, text=True)
    if r.returncode != 0:
        fail(f"orinet estimate exited {r.returncode}: {r.stderr.strip()[-2000:]}")
    rows = [ln for ln in out.read_text().splitlines() if ln and not ln.startswith("#")]
    if len(rows) < 1900:
        fail(f"orinet estimate wrote {len(rows)} rows for 2000 samples")
    print(f"orinet estimate: {len(rows)} rows")

    est = Estimator()
    est.calibrate_rest(seq.imu.t_ns[:300], seq.imu.gyro_rad_s[:300], seq.imu.accel_m_s2[:300])
    q = est.run(seq.imu.t_ns, seq.imu.gyro_rad_s, seq.imu.accel_m_s2)
    if q.shape != (len(seq.imu.t_ns), 4):
        fail(f"Estimator().run gave {q.shape}")
    print(f"Estimator().run: {len(q)} quaternions")

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    env = dict(os.environ, ORINET_STATE_BACKEND="memory")
    proc = subprocess.Popen([BIN / "orinet", "serve", "--host", "127.0.0.1", "--port", str(port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as resp:
                    body = resp.read().decode()
                    if resp.status == 200:
                        print(f"orinet serve /health: {body[:200]}")
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.time() > deadline:
                fail(f"orinet serve did not answer /health: {proc.stdout.read()[-2000:] if proc.stdout else ''}")
            time.sleep(0.5)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


if __name__ == "__main__":
    main()
