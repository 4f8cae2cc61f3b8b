"""The learned IMU on a raw IMU, leave one recording out, beside what a calibration can reach: the raw IMU,
the closed-form gyro fit alone (`learned_vqf.increments_fit`) and, when the same recordings exist with the
dataset's own calibration (`--calibrated ROOT`: its gyro and accelerometer are an affine map of the raw ones,
fitted here sample by sample), that calibration; each through `vqf-calibrated` with its tuned gains under
the benchmark's 2 s calibration. The learned IMU runs as the recipe runs it (no calibration).

    PYTHONPATH=. python benchmarks/learned_imu_probe.py --data ../shared/data/tumvi-raw --calibrated ../shared/data/tumvi
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from service.core import catalogue
from service.core import quaternion as quat
from training.data import load_aligned
from training.filters import learned_vqf
from training.filters.recipe import learned_imu_candidate

METHOD = "vqf-calibrated"


def _affine(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, o) with dst ≈ src·Mᵀ + o by least squares."""
    w, *_ = np.linalg.lstsq(np.c_[src, np.ones(len(src))], dst, rcond=None)
    return w[:3].T, w[3]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="root of the raw recordings (split.json's train)")
    ap.add_argument("--calibrated", help="root of the same recordings with the dataset's calibration (same order)")
    args = ap.parse_args(argv)
    names = json.loads((Path(args.data) / "split.json").read_text())["train"]
    raw = load_aligned(args.data, names)
    gains = dict(catalogue.load_tuned_gains().get(METHOD, {}))

    def theta(a) -> float:
        return float(np.mean(quat.distance_deg(catalogue.run_offline(METHOD, a, 2.0, gains), a.quat_gt_wxyz)))

    rows: dict[str, list[float]] = {"raw IMU": [theta(a) for a in raw], "closed-form gyro fit only": []}
    for i, a in enumerate(raw):
        x0 = learned_vqf.increments_fit([s for j, s in enumerate(raw) if j != i])
        m = np.reshape(learned_vqf.correction_gains(x0)["gyro_matrix"], (3, 3))
        b0 = np.asarray(learned_vqf.correction_gains(x0)["gyro_offset_rad_s"])
        rows["closed-form gyro fit only"].append(theta(dataclasses.replace(a, gyro_rad_s=(a.gyro_rad_s - b0) @ m.T)))
    res = learned_imu_candidate(raw, 2.0, log=lambda _m: None)
    rows["the learned IMU (no calibration)"] = [res.folds[a.name] for a in raw]
    if args.calibrated:
        cal = load_aligned(args.calibrated, json.loads((Path(args.calibrated) / "split.json").read_text())["train"])
        mg, og = _affine(raw[0].gyro_rad_s, cal[0].gyro_rad_s[:len(raw[0])])
        ma, oa = _affine(raw[0].accel_m_s2, cal[0].accel_m_s2[:len(raw[0])])
        print(f"the dataset's calibration: gyro scale − 1 {np.round((np.diag(mg) - 1) * 1e3, 1).tolist()} ‰, "
              f"accelerometer offset {np.round(oa, 3).tolist()} m/s²")
        rows["the dataset's own calibration"] = [
            theta(dataclasses.replace(a, gyro_rad_s=a.gyro_rad_s @ mg.T + og, accel_m_s2=a.accel_m_s2 @ ma.T + oa))
            for a in raw]
    print("learned IMU, all recordings:", res.extra["final_describe"])
    print("| leave one out | " + " | ".join(a.name for a in raw) + " | mean |")
    print("|---|" + "---|" * (len(raw) + 1))
    for k, v in rows.items():
        print(f"| {k} | " + " | ".join(f"{x:.2f}" for x in v) + f" | **{np.mean(v):.2f}** |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
