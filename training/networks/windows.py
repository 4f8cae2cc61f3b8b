"""Training windows from EuRoC sequences: the data side of OriNet. numpy only (torch not needed). The
recordings themselves (which ones, read and aligned, their noise density) are `training.data`, whose names
are re-exported here.

Indexing convention (the one the engine and the residual physics use; write-down of record):
a sequence aligned by `service.core.alignment.align_sequence` has K samples k = 0..K−1 at the IMU
instants t_ns[k], gyro[k] (rad/s) and ground truth q_gt[k] (slerp-interpolated, sign-continuous).
A window starting at s (1 ≤ s ≤ K−N) holds the N steps t = s..s+N−1; step t goes q_gt[t−1] → q_gt[t].
- `gyro_t`[j]    = ŵ_t     = gyro[t]       (the sample at the end of the step; the paper's ŵ_t)
- `gyro_prev`[j] = ŵ_{t−1} = gyro[t−1]     (the sample at its start: the rate held over the step,
                                              as `integrate_gyro(q0, gyro[:-1], dt)` uses it)
- `dt_s`[j]      = T_t     = (t_ns[t] − t_ns[t−1]) · 1e-9   (ns → s)
- `q_prev`       = Q_{s−1} = q_gt[s−1]     (the state just before the window)
- target[j]      = ΔQ_t    = q_gt[t] − q_gt[t−1]            (additive, sign-continuous track)
with j = t − s the 0-based position. Nothing assumes a sample rate; T_t comes from the timestamps.

Augmentation: Q → −Q. Flipping Q_{s−1} flips every target (q_gt and −q_gt are the same rotation,
the track −q_gt is also continuous), applied per window at random in training.

ΔQ_Net pairs (`dqnet_pairs`): for the step t, estimate index k (0..N−1) is taken from the window
starting at s = t−N+1+k, at 0-based position N−1−k (the estimate i = k+1 of the model contract, from
the window in which the step sits at 1-based position N+1−i). Only steps with all N windows inside
the same segment get a pair.

Split (`split_train_validation`): only the `train` list of split.json is ever read for fitting. The
validation set is the last `fraction` (15 %) of each training sequence, contiguous, with no window
straddling the cut (each window needs its N+1 samples on one side): a random window split would leak,
since neighbouring windows share N−1 of their N steps, and the tail of each flight (including its
landing) is unseen motion of every scene, like a test flight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.alignment import AlignedSequence
from service.errors import ConfigError, DataFormatError
from training.config import WINDOW_N
from training.data import (  # noqa: F401 - re-exported: the recordings' side lived here
    _recordings,
    default_euroc_root,
    load_aligned,
    read_split,
    sensor_noise_density,
    training_names,
)


@dataclass(frozen=True)
class Segment:
    """A contiguous run of samples of one sequence: [start, stop) into the sequence's arrays."""

    name: str
    start: int
    stop: int


def split_train_validation(
    seqs: list[AlignedSequence], fraction: float = 0.15
) -> tuple[list[tuple[AlignedSequence, Segment]], list[tuple[AlignedSequence, Segment]]]:
    """Head (1 − fraction) of each sequence for training, the tail for validation (see module doc)."""
    train, val = [], []
    for s in seqs:
        k = len(s)
        cut = int(np.floor(k * (1.0 - fraction)))
        if cut < WINDOW_N + 1 or k - cut < WINDOW_N + 1:
            raise DataFormatError(f"sequence too short ({k} samples) to split for training", source=s.name)
        train.append((s, Segment(s.name, 0, cut)))
        val.append((s, Segment(s.name, cut, k)))
    return train, val


class WindowSet:
    """All windows of some segments, gathered on demand (vectorised), never materialised.

    Arrays are concatenated over segments; `starts` (W,) holds the global index of each window's
    first step s, ordered by segment then by s. `gather(idx)` returns numpy float32 arrays of the
    windows idx (see the module doc for the convention).
    """

    def __init__(self, parts: list[tuple[AlignedSequence, Segment]], n: int = WINDOW_N, with_accel: bool = False):
        if not parts:
            raise ConfigError("a window set needs at least one segment")
        self.n = n
        gyro, accel, dt, q, dq, starts, seg_bounds, names = [], [], [], [], [], [], [], []
        offset = 0
        w_offset = 0
        for seq, seg in parts:
            t_ns = seq.t_ns[seg.start:seg.stop]
            k = len(t_ns)
            if k < n + 1:
                raise DataFormatError(f"segment of {k} samples is shorter than a window + 1", source=seg.name)
            qg = seq.quat_gt_wxyz[seg.start:seg.stop].astype(float)
            gyro.append(seq.gyro_rad_s[seg.start:seg.stop])
            accel.append(seq.accel_m_s2[seg.start:seg.stop])
            d = np.zeros(k)
            d[1:] = np.diff(t_ns).astype(float) * 1e-9  # ns → s; T_t of step t (index 0 unused)
            dt.append(d)
            q.append(qg)
            inc = np.zeros((k, 4))
            inc[1:] = np.diff(qg, axis=0)  # ΔQ_t of step t, float64 before the float32 cast
            dq.append(inc)
            s = offset + np.arange(1, k - n + 1)  # window starts: s ≥ 1, s + n − 1 ≤ k − 1
            starts.append(s)
            seg_bounds.append((w_offset, w_offset + len(s)))
            names.append(seg.name)
            offset += k
            w_offset += len(s)
        self.gyro = np.concatenate(gyro).astype(np.float32)
        self.accel = np.concatenate(accel).astype(np.float32) if with_accel else None
        self.dt_s = np.concatenate(dt).astype(np.float32)
        self.q = np.concatenate(q).astype(np.float32)
        self.dq = np.concatenate(dq).astype(np.float32)
        self.dt64 = np.concatenate(dt)
        self.starts = np.concatenate(starts)
        self.segments = seg_bounds  # window-index ranges per segment
        self.segment_names = names
        self._steps = np.arange(n)

    def __len__(self) -> int:
        return len(self.starts)

    def gather(self, idx: np.ndarray, flip: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Windows `idx` (B,) → dict gyro_t, gyro_prev (B,N,3), dt_s (B,N,1), q_prev (B,4), target (B,N,4)
        [, accel (B,N,3)]. `flip` (B,) bool negates Q_{s−1} and the targets of those windows."""
        s = self.starts[np.asarray(idx)]
        t = s[:, None] + self._steps[None, :]
        out = {
            "gyro_t": self.gyro[t],
            "gyro_prev": self.gyro[t - 1],
            "dt_s": self.dt_s[t][..., None],
            "q_prev": self.q[s - 1],
            "target": self.dq[t],
        }
        if self.accel is not None:
            out["accel"] = self.accel[t]
        if flip is not None:
            sign = np.where(np.asarray(flip, dtype=bool), -1.0, 1.0).astype(np.float32)
            out["q_prev"] = out["q_prev"] * sign[:, None]
            out["target"] = out["target"] * sign[:, None, None]
        return out

    def sample_rate_hz(self) -> float:
        """1 / median step length of the set's samples (from the timestamps)."""
        d = self.dt64[self.dt64 > 0]
        return float(1.0 / np.median(d))


def fit_scaling(ws: WindowSet) -> dict:
    """Scaling constants from the training samples (ModelConfig field names).

    gyro/accel: per-axis mean and std. dt: mean and, as the scale, the mean itself (EuRoC's T_t is
    nearly constant, its std ~1e-7 s would blow a changed rate up to huge inputs; scaled by the mean,
    a halved rate reads +1). q: with the ±Q augmentation the mean is 0 and the std is the RMS per
    component. dq: the RMS per component of the targets (mean ≈ 0).
    """
    used = np.zeros(len(ws.gyro), dtype=bool)
    t = ws.starts[:, None] + np.arange(-1, ws.n)[None, :]
    used[t.ravel()] = True
    g = ws.gyro[used].astype(float)
    d = ws.dt64[ws.starts[:, None] + np.arange(ws.n)[None, :]].ravel()
    q = ws.q[used].astype(float)
    dq = ws.dq[(ws.starts[:, None] + np.arange(ws.n)[None, :]).ravel()].astype(float)
    out = {
        "gyro_mean_rad_s": tuple(float(v) for v in g.mean(0)),
        "gyro_std_rad_s": tuple(float(max(v, 1e-6)) for v in g.std(0)),
        "dt_mean_s": float(d.mean()),
        "dt_std_s": float(d.mean()),
        "q_mean": (0.0, 0.0, 0.0, 0.0),
        "q_std": tuple(float(max(v, 1e-3)) for v in np.sqrt(np.mean(q * q, axis=0))),
        "dq_scale": tuple(float(max(v, 1e-9)) for v in np.sqrt(np.mean(dq * dq, axis=0))),
    }
    if ws.accel is not None:
        a = ws.accel[used].astype(float)
        out["accel_mean_m_s2"] = tuple(float(v) for v in a.mean(0))
        out["accel_std_m_s2"] = tuple(float(max(v, 1e-6)) for v in a.std(0))
    return out


def dqnet_pairs(window_dq: np.ndarray, ws: WindowSet) -> tuple[np.ndarray, np.ndarray]:
    """ΔQ_Net training pairs from per-window predictions `window_dq` (W, N, 4), ordered as ws.starts.

    Returns (estimates (M, N, 4), targets (M, 4)): for every step with all N windows in its segment,
    estimate k from window (m − N + 1 + k) at position N − 1 − k (see the module doc).
    """
    n = ws.n
    window_dq = np.asarray(window_dq)
    if window_dq.shape != (len(ws), n, 4):
        raise ConfigError(f"window predictions must be ({len(ws)}, {n}, 4), got {window_dq.shape}")
    k = np.arange(n)
    ests, targets = [], []
    for lo, hi in ws.segments:
        w = hi - lo
        if w < n:
            continue
        m = np.arange(n - 1, w)  # the step that window m starts with, for m with N windows before
        win = lo + m[:, None] - (n - 1) + k[None, :]
        pos = (n - 1 - k)[None, :].repeat(len(m), 0)
        ests.append(window_dq[win, pos])
        targets.append(ws.dq[ws.starts[lo + m]])
    if not ests:
        return np.zeros((0, n, 4), np.float32), np.zeros((0, 4), np.float32)
    return np.concatenate(ests), np.concatenate(targets)
