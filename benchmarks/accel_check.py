"""Does the accelerometer agree with the ground truth once the motion's acceleration is counted?

    .venv/bin/python benchmarks/accel_check.py ../shared/data/tumvi dataset-room1_512_16 dataset-room3_512_16 dataset-room5_512_16

The `tilt` fit's accelerometer alignment (`training.filters.tilt.accel_alignment`) compares the low-passed
accelerometer with gravity alone. Here the specific force the ground truth predicts, f = R(q_gt)ᵀ·(a_world +
g·z), with a_world the second derivative of the mocap positions (Savitzky–Golay, 41 samples at 200 Hz,
cubic), is compared with the accelerometer: the mean residual (an accelerometer bias, m/s²) and the angle
between the mean predicted and the mean measured vectors. The first and last 2 s are left out.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.core import quaternion as quat
from service.core.alignment import align_sequence
from service.formats.euroc import load_sequence
from training.filters.tilt import accel_up_offsets

GRAVITY_M_S2 = 9.81
RATE_HZ = 200.0


def check(path: Path) -> dict:
    seq = load_sequence(path)
    gt = seq.groundtruth
    t_s = (gt.t_ns - gt.t_ns[0]) * 1e-9  # ns → s
    grid = np.arange(t_s[0], t_s[-1], 1.0 / RATE_HZ)
    pos = np.stack([np.interp(grid, t_s, gt.position_m[:, k]) for k in range(3)], axis=1)
    acc_world = savgol_filter(pos, 41, 3, deriv=2, delta=1.0 / RATE_HZ, axis=0)
    a = align_sequence(seq)
    ti = (a.t_ns - gt.t_ns[0]) * 1e-9
    aw = np.stack([np.interp(ti, grid, acc_world[:, k]) for k in range(3)], axis=1)
    f_body = quat.rotate(quat.conjugate(a.quat_gt_wxyz), aw + np.array([0.0, 0.0, GRAVITY_M_S2]))
    keep = slice(int(2 * RATE_HZ), -int(2 * RATE_HZ))
    fm, am = f_body[keep].mean(axis=0), a.accel_m_s2[keep].mean(axis=0)
    angle = np.degrees(np.arccos(np.clip(fm @ am / np.linalg.norm(fm) / np.linalg.norm(am), -1, 1)))
    offset = np.degrees(np.linalg.norm(accel_up_offsets([a])[a.name]))
    return {"name": a.name, "bias_m_s2": (a.accel_m_s2 - f_body)[keep].mean(axis=0), "angle_deg": float(angle),
            "gravity_only_offset_deg": float(offset)}


def main(argv: list[str]) -> int:
    root = Path(argv[0])
    print("recording | accel − predicted, mean (m/s²) | angle, with the motion | offset, gravity only (the tilt fit's)")
    for name in argv[1:]:
        r = check(root / name)
        print(f"{r['name']} | {np.round(r['bias_m_s2'], 3).tolist()} | {r['angle_deg']:.2f}° | "
              f"{r['gravity_only_offset_deg']:.2f}°")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
