"""The two PyPI peers (`service.core.peers`) on the EuRoC test split, with the project's metrics.

Protocol as every calibrated row of docs/results.md ("Protocol", `gt`): bias = `closed_form_bias(aligned, 2.0)` (measured −
true rate over the first 2 s of the ground-truth span), metrics of `service.core.metrics.score`.

- `fusion`: Fusion AHRS (NWU, gain 0.5, gyro range 2000 °/s, acceleration rejection 10°, magnetic
  rejection 0, rejection timeout 5 s, its bias corrector on), raw gyro, started at q_gt[0].
- `fusion, library defaults`: raw gyro with imufusion's default `AhrsSettings` (no gyro range, no
  acceleration rejection, no rejection timeout; NWU and gain 0.5 are its defaults too): BASELINES.md's
  95.12° row. With the settings above the raw row is worse: its tilt error soon exceeds 10°, so the
  accelerometer is rejected except during the recovery bursts the 5 s timeout allows.
- `fusion-calibrated`: `fusion`'s settings on gyro − bias, started as `catalogue.run_offline` starts the calibrated
  library filters: in the world whose z axis is the up measured on the segment,
  q_start = rotation_between(world_up_from_segment, +z) ⊗ q_gt[0]; then first-state aligned.
- `fusion-calibrated, no turn`: started exactly at q_gt[0] (BASELINES.md's 1.86° row).
- `fusion gain 0`: gain 0, no bias corrector, gyro − bias: plain first-order integration (the units
  and conventions check; close to `sins-calibrated`'s 1.30°, with gyro[k] driving k−1 → k).
- `riann`, `riann-calibrated`: RIANN's raw output (raw gyro / gyro − bias), scored by tilt without
  any alignment (θ_D and heading do not apply: its heading is its own); `riann-calibrated, aligned`:
  the same estimate first-state aligned, all three columns.

    PYTHONPATH=. .venv/bin/python benchmarks/peers.py     # about 15 s on one core
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, align_sequence, first_state_align
from service.core.geometry import WORLD_UP, rotation_between
from service.core.metrics import score
from service.core.peers import run_fusion, run_riann
from service.core.segment import closed_form_bias, world_up_from_segment
from service.formats.euroc import load_sequence
from service.paths import euroc_root

CALIB_S = 2.0
COLUMNS = (("θ_D", "theta_d_mean_deg"), ("tilt", "theta_tilt_mean_deg"), ("heading", "theta_heading_mean_deg"))


def estimates(a: AlignedSequence) -> dict[str, tuple[np.ndarray, float, bool]]:
    """Per method: (estimate (K, 4), seconds it took, whether θ_D and heading apply)."""
    bias = closed_form_bias(a, CALIB_S)
    q_gt0 = a.quat_gt_wxyz[0]
    q_turned = quat.multiply(rotation_between(world_up_from_segment(a, CALIB_S), WORLD_UP), q_gt0)
    g_cal = a.gyro_rad_s - bias
    runs = {
        "fusion": (lambda: run_fusion(a.t_ns, a.gyro_rad_s, a.accel_m_s2, q_gt0), True, True),
        "fusion, library defaults": (lambda: run_fusion(a.t_ns, a.gyro_rad_s, a.accel_m_s2, q_gt0, gyroscope_range_dps=0.0,
                                                        acceleration_rejection_deg=0.0, recovery_trigger_period_s=0.0),
                                     True, True),
        "fusion-calibrated": (lambda: run_fusion(a.t_ns, g_cal, a.accel_m_s2, q_turned), True, True),
        "fusion-calibrated, no turn": (lambda: run_fusion(a.t_ns, g_cal, a.accel_m_s2, q_gt0), True, True),
        "fusion gain 0": (lambda: run_fusion(a.t_ns, g_cal, a.accel_m_s2, q_gt0, gain=0.0, bias_corrector=False),
                          True, True),
        "riann": (lambda: run_riann(a.t_ns, a.gyro_rad_s, a.accel_m_s2), False, False),
        "riann-calibrated": (lambda: run_riann(a.t_ns, g_cal, a.accel_m_s2), False, False),
    }
    out = {}
    for name, (fn, align, full) in runs.items():
        t0 = time.perf_counter()
        est = fn()
        dt = time.perf_counter() - t0
        out[name] = (first_state_align(est, a.quat_gt_wxyz) if align else est, dt, full)
    est, dt, _ = out["riann-calibrated"]
    out["riann-calibrated, aligned"] = (first_state_align(est, a.quat_gt_wxyz), dt, True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=euroc_root())
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    names = json.loads((args.data / "split.json").read_text(encoding="utf-8"))["test"]
    table: dict[str, dict[str, dict[str, float | None]]] = {}
    cost: dict[str, list[float]] = {}
    for name in names:
        a = align_sequence(load_sequence(args.data / name))
        for method, (est, dt, full) in estimates(a).items():
            s = score(est, a.quat_gt_wxyz)
            row = {key: (s[key] if full or key == "theta_tilt_mean_deg" else None) for _, key in COLUMNS}
            table.setdefault(method, {})[name] = row
            cost.setdefault(method, [0.0, 0.0])
            cost[method][0] += len(a)
            cost[method][1] += dt
    w = max(len(m) for m in table) + 2
    for label, key in COLUMNS:
        print(f"\n{label} mean (deg), EuRoC test split, {CALIB_S:g} s calibration")
        print(f"{'method':<{w}}" + "".join(f"{n:>17}" for n in names) + f"{'mean':>9}")
        for method, per in table.items():
            vals = [per[n][key] for n in names]
            if vals[0] is None:
                cells = "".join(f"{'–':>17}" for _ in names) + f"{'–':>9}"
            else:
                cells = "".join(f"{v:>17.2f}" for v in vals) + f"{np.mean(vals):>9.2f}"
            print(f"{method:<{w}}" + cells)
    print(f"\n{'method':<{w}}{'samples/s':>12}  (one run, this machine)")
    for method, (k, dt) in cost.items():
        if method.endswith(", aligned"):
            continue  # the riann-calibrated run, aligned afterwards
        print(f"{method:<{w}}{k / dt:>12.0f}")
    if args.json:
        args.json.write_text(json.dumps({"table": table, "samples_per_s": {m: k / dt for m, (k, dt) in cost.items()}},
                                        indent=2), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
