"""What a 2 s calibration window measures on a recording that moves from its first sample, and what VQF
makes of it.

    PYTHONPATH=. .venv/bin/python benchmarks/calibration_window.py ../shared/data/tumvi [--calib-seconds 2]

For every recording of ROOT and every piece the recipe scores it in (`training.filters.recipe.pieces`, 40 s):
the angle between the window's world up (`world_up_from_segment`, what the `gt` protocol gives a calibrated
method) and the recording's own (the mean of q_gt ⊗ a ⊗ q_gt* over every sample), the window's bias less
the piece's whole-span bias (`closed_form_bias` against `flight_bias`, mrad/s), and the window's mean
rotation rate. Then each recording whole through `vqf-calibrated` with the recipe's VQF gains (τ_acc 10 s,
motion bias estimation on): with the window's calibration, with a zero bias and +z as up, and with the
recording's own whole-span bias and +z (an oracle for a constant bias), mean θ_D.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from service.core import catalogue
from service.core import quaternion as quat
from service.core.metrics import score
from service.core.segment import (
    WORLD_UP_NONE,
    Protocol,
    calibrate,
    calibration_segment,
    closed_form_bias,
    flight_bias,
    world_up_from_segment,
)
from training.filters.recipe import pieces
from training.networks.windows import load_aligned, training_names

VQF_GAINS = {"tauAcc": 10.0, "motionBiasEstEnabled": True}


def angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    c = float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root")
    p.add_argument("--calib-seconds", type=float, default=2.0)
    args = p.parse_args(argv)
    seqs = load_aligned(args.root, training_names(args.root, None))
    print("| piece | window up − recording's up (°) | window bias − piece bias (mrad/s) | window's mean rate (rad/s) |")
    print("|---|---|---|---|")
    for a in seqs:
        up_all = np.mean(quat.rotate(a.quat_gt_wxyz, a.accel_m_s2), axis=0)
        for piece in pieces(a):
            seg = calibration_segment(piece, args.calib_seconds)
            rate = np.linalg.norm(quat.rate_from_quaternions(seg.quat_gt_wxyz, seg.dt_s), axis=1).mean()
            db = (closed_form_bias(piece, args.calib_seconds) - flight_bias(piece)) * 1e3
            print(f"| {piece.name} | {angle_deg(world_up_from_segment(piece, args.calib_seconds), up_all):.2f} "
                  f"| {', '.join(f'{x:+.1f}' for x in db)} | {rate:.2f} |")
    print()
    print("| recording | vqf-calibrated, the window's calibration | zero bias, +z | its own whole-span bias, +z |")
    print("|---|---|---|---|")
    for a in seqs:
        cal = calibrate(a, Protocol.GT, args.calib_seconds)
        runs = [cal, dataclasses.replace(cal, gyro_bias_rad_s=np.zeros(3), world_up=WORLD_UP_NONE.copy()),
                dataclasses.replace(cal, gyro_bias_rad_s=flight_bias(a), world_up=WORLD_UP_NONE.copy())]
        deg = [score(catalogue.run_offline("vqf-calibrated", a, args.calib_seconds, VQF_GAINS, calibration=c),
                     a.quat_gt_wxyz)["theta_d_mean_deg"] for c in runs]
        print(f"| {a.name} | " + " | ".join(f"{d:.3f}" for d in deg) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
