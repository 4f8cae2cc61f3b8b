"""A probe, not a product: can anything in a flight's own IMU signals tell its vertical gyro bias (EuRoC's
x axis, the one that drives the heading under `none`) better than the mean of the other flights? Leave one
training flight out, three ways: x from the other axes' whole-flight biases (least squares on the other
flights: y and z, z alone, y alone); x against each flight's vibration (20 Hz high-passed accelerometer and
gyro RMS per axis), its length and its mean absolute rate (correlation over the flights); and x within each
flight in 20 s windows (the closed-form bias of each window, `imu_profile.whole_recording_bias` of the recipe's
pieces).
docs/studies.md, "What the vertical bias could be read from".

    PYTHONPATH=. .venv/bin/python benchmarks/vertical_bias_probe.py
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from service import paths
from service.core.imu_profile import whole_recording_bias
from training.data import read_split
from training.filters.recipe import pieces
from training.networks.windows import load_aligned

WINDOW_S = 20.0


def _window_biases(a, seconds: float = WINDOW_S) -> np.ndarray:
    """(windows, 3) mrad/s: the closed-form bias of each consecutive window (the recipe's pieces)."""
    return np.array([whole_recording_bias(p) for p in pieces(a, seconds)]) * 1e3


def main() -> None:
    root = paths.euroc_root()
    names = read_split(root)["train"]
    flights = load_aligned(str(root), names)
    b = np.array([whole_recording_bias(a) for a in flights]) * 1e3
    print("whole-flight bias (mrad/s):")
    for a, row in zip(flights, b):
        print(f"  {a.name:16s} {row[0]:6.2f} {row[1]:6.2f} {row[2]:6.2f}")
    for label, cols in (("y and z", [1, 2]), ("z", [2]), ("y", [1])):
        err_mean, err_fit = [], []
        for i in range(len(b)):
            m = np.arange(len(b)) != i
            x = np.c_[np.ones(m.sum()), b[m][:, cols]]
            w = np.linalg.lstsq(x, b[m, 0], rcond=None)[0]
            err_mean.append(b[i, 0] - b[m, 0].mean())
            err_fit.append(b[i, 0] - np.r_[1.0, b[i, cols]] @ w)
        print(f"x from {label}: held-out error RMS {np.sqrt(np.mean(np.square(err_fit))):.2f} mrad/s "
              f"(the others' mean: {np.sqrt(np.mean(np.square(err_mean))):.2f})")
    feats = []
    for a in flights:
        sos = butter(4, 20, "highpass", fs=1e9 / np.median(np.diff(a.t_ns)), output="sos")
        va = np.sqrt((sosfiltfilt(sos, a.accel_m_s2, axis=0) ** 2).mean(0))
        vg = np.sqrt((sosfiltfilt(sos, a.gyro_rad_s, axis=0) ** 2).mean(0))
        feats.append([*va, *vg, (a.t_ns[-1] - a.t_ns[0]) * 1e-9, np.abs(a.gyro_rad_s).mean()])
    feats = np.array(feats)
    labels = ["vib acc x", "vib acc y", "vib acc z", "vib gyro x", "vib gyro y", "vib gyro z", "length", "mean |ω|"]
    print("correlation of x with: " + ", ".join(f"{n} {np.corrcoef(b[:, 0], feats[:, k])[0, 1]:+.2f}"
                                               for k, n in enumerate(labels)))
    for a in flights:
        wb = _window_biases(a)
        print(f"  {a.name:16s} x in {WINDOW_S:g} s windows: {np.round(wb[:, 0], 2).tolist()}")


if __name__ == "__main__":
    main()
