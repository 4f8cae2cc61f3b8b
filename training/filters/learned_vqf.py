"""The learned VQF: VQF 6D, unchanged, inside a correction learned for one IMU through whole rollouts.

The same fit learns the learned IMU (`IMU_PARTS`, `training.filters.recipe.learned_imu_candidate`): the full
3×3 gyro matrix (the cross-axis terms too) and the accelerometer offset a₀ besides, sixteen numbers,
started from a closed-form fit on the ground truth's increments (`increments_fit`).

What is learned (`service.core.gyro_correction`): the gyro's per-axis scale (the diagonal of M), a gyro
offset b₀ and the output time shift τ; seven numbers, fitted on recordings with ground truth by
Levenberg–Marquardt on the orientation error of whole-recording rollouts of the library's own VQF. The
residuals are √θ_k (every `stride`-th sample, each recording weighted by 1/its length), so the sum of
squares LM minimises is the mean θ_D the recipe validates on. Jacobians by finite differences: one VQF
rollout (C++, ~17 ms for a 2-minute 200 Hz recording) per parameter.

Why these parts (TUM-VI's three rooms, leave one room out as the recipe runs it, each subset refitted:
`benchmarks/ablation_learned_vqf.py --data ../shared/data/tumvi`, 2026-12-17): nothing learned 1.120°;
b₀ alone 1.064°; τ alone 1.120°; the scale alone 1.239°; b₀ + τ 1.081°; all seven 0.877°. The scale only
helps together with the offset (alone it absorbs the bias and misfits).

Why VQF: it is the best classical filter on TUM-VI (1.168°, leave one room out; the benchmark's 2 s
calibration there is worse than none), and its C++ batch update makes a rollout cheap. The base (VQF with
or without the calibration, and its gains) is chosen per fold on the training recordings from the
recipe's grids, so nothing is chosen on the held-out recording.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from service.core import catalogue
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.errors import ConfigError

# The fitted vector, in units that are O(1) at the optimum: b₀ in mrad/s, scale − 1 in ‰, τ in ms, the gyro
# matrix's off-diagonal terms (row by row: xy, xz, yx, yz, zx, zy) in ‰, the accelerometer offset a₀ in
# cm/s². The learned VQF fits PARTS; the learned IMU (`IMU_PARTS`) all five.
PARTS = ("offset", "scale", "shift")
IMU_PARTS = ("offset", "scale", "shift", "cross", "accel")
_SLICES = {"offset": slice(0, 3), "scale": slice(3, 6), "shift": slice(6, 7), "cross": slice(7, 13),
           "accel": slice(13, 16)}
_SIZE = 16
_UNITS = np.r_[np.full(13, 1e-3), np.full(3, 1e-2)]
_OFF_DIAGONAL = [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
STRIDE = 10
MAX_NFEV = 80  # LM evaluations per fit (each: one rollout per recording). TUM-VI converges in 30–46 (7–17 s); on EuRoC
# the fits reach the cap (48 s on 5 flights; the candidate 409 s beside a test run), and the held-out mean is
# 1.355° against 1.352° with a cap of 200 (1,012 s)


@dataclass(frozen=True)
class Base:
    """The filter the correction wraps: a catalogue VQF method and its gains (from the recipe's grid)."""

    method: str
    gains: dict


def part_slice(part: str) -> slice:
    """Where `part` (one of `IMU_PARTS`) lies in the fitted vector."""
    if part not in _SLICES:
        raise ConfigError(f"learned_vqf: unknown part {part!r} (one of {', '.join(IMU_PARTS)})")
    return _SLICES[part]


def correction_gains(x: np.ndarray) -> dict:
    """The fitted vector (7 or 16 numbers, in `_UNITS`) as the catalogue's correction gains (the
    accelerometer offset only when it is learned: nonzero)."""
    v = np.zeros(_SIZE)
    v[:len(x)] = np.asarray(x, dtype=float)
    v = v * _UNITS
    m = np.diag(1.0 + v[3:6])
    for (i, j), c in zip(_OFF_DIAGONAL, v[7:13]):
        m[i, j] = c
    gains = {"gyro_offset_rad_s": [float(u) for u in v[0:3]],
             "gyro_matrix": [float(u) for u in m.ravel()],
             "output_shift_s": float(v[6])}
    if np.any(v[13:16]):
        gains["accel_offset_m_s2"] = [float(u) for u in v[13:16]]
    return gains


def increments_fit(seqs: list[AlignedSequence], samples: int = 8) -> np.ndarray:
    """A closed-form start for the learned IMU's fit (16 numbers, `_UNITS`): M and b₀ of ω' = M·(ω − b₀) by
    least squares on the ground truth's rotation over every `samples` consecutive intervals (log(q_k* ⊗
    q_k+n) against Σ_{j=k}^{k+n−1} ω_j·Δt_j: sample j over (t_j, t_j+1], where the library applies it over
    (t_j−1, t_j], a one-sample offset the rollout fit starts from), every recording's increments
    together. It pins the
    matrix (handheld rates span it) but not the bias to the ~1 mrad/s a whole rollout needs (TUM-VI raw
    rooms: the same held-out increment residual as the dataset's own calibration, bias errors of 1.3–1.8
    mrad/s), so it only starts the rollout fit. τ and a₀ start at zero."""
    rows_g, rows_t, rows_r = [], [], []
    for a in seqs:
        if len(a) < 2 * samples + 2:
            continue
        dt = a.dt_s
        idx = np.arange(0, len(a) - samples, samples)
        q = a.quat_gt_wxyz
        rows_r.append(quat.log_rotvec(quat.multiply(quat.conjugate(q[idx]), q[idx + samples])))
        cum = np.r_[np.zeros((1, 3)), np.cumsum(a.gyro_rad_s[:-1] * dt[:, None], axis=0)]
        cum_t = np.r_[0.0, np.cumsum(dt)]
        rows_g.append(cum[idx + samples] - cum[idx])
        rows_t.append(cum_t[idx + samples] - cum_t[idx])
    x = np.zeros(_SIZE)
    if not rows_g:
        return x
    g, t, r = np.vstack(rows_g), np.concatenate(rows_t), np.vstack(rows_r)
    w, *_ = np.linalg.lstsq(np.c_[g, t], r, rcond=None)
    m, o = w[:3].T, w[3]  # rotation ≈ M·Σω·Δt + o·T
    if not np.linalg.cond(m) < 1e3:
        return x
    b0 = -np.linalg.solve(m, o)
    x[0:3] = b0
    x[3:6] = np.diag(m) - 1.0
    x[7:13] = [m[i, j] for i, j in _OFF_DIAGONAL]
    return x / _UNITS


def describe(gains: dict) -> str:
    off = np.asarray(gains.get("gyro_offset_rad_s", [0, 0, 0])) * 1e3
    m = np.asarray(gains.get("gyro_matrix", np.eye(3).ravel())).reshape(3, 3)
    scale = (np.diag(m) - 1.0) * 1e3
    text = (f"b₀ {np.round(off, 3).tolist()} mrad/s, scale−1 {np.round(scale, 2).tolist()} ‰, "
            f"τ {gains.get('output_shift_s', 0.0) * 1e3:.2f} ms")
    cross = np.array([m[i, j] for i, j in _OFF_DIAGONAL]) * 1e3
    if np.any(cross):
        text += f", cross-axis {np.round(cross, 2).tolist()} ‰"
    if "accel_offset_m_s2" in gains:
        text += f", a₀ {np.round(np.asarray(gains['accel_offset_m_s2']), 3).tolist()} m/s²"
    return text


def theta_deg(base: Base, gains: dict, a: AlignedSequence, calib_seconds: float, stride: int = 1) -> np.ndarray:
    """θ_D (°) of the corrected VQF on `a`, every `stride`-th sample: the catalogue's own offline run, with
    the benchmark's calibration measured with M (as `orinet evaluate` runs the model)."""
    est = catalogue.run_offline(base.method, a, calib_seconds, {**base.gains, **gains})
    return quat.distance_deg(est[::stride], a.quat_gt_wxyz[::stride])


def fit(base: Base, seqs: list[AlignedSequence], calib_seconds: float, parts: tuple[str, ...] = PARTS,
        max_nfev: int = MAX_NFEV, stride: int = STRIDE, log: Callable[[str], None] | None = None,
        prior: float | dict[str, float] = 0.0, x0: np.ndarray | None = None) -> dict:
    """The correction's gains fitted on `seqs` under the benchmark's calibration (an uncalibrated base
    uses none). `parts`: which of PARTS (or IMU_PARTS) are learned (the others stay at `x0`, else the
    identity). `prior` (° per unit², the units of `_UNITS`: mrad/s, ‰, ms, cm/s²): a Gaussian prior toward
    no correction, weighed by 1/len(seqs), so that the objective is mean θ + prior/len(seqs)·|x|²: with few
    recordings the correction stays near none, with many it may move (0: no prior; it pulls toward zero,
    not toward `x0`); a dict {part: weight} weighs each part on its own (the parts it leaves out: 0), e.g.
    the gyro matrix held near the identity while the offset moves freely. `x0`: the start (16 numbers in
    `_UNITS`, e.g. `increments_fit`; None: no correction)."""
    mask = np.zeros(_SIZE, dtype=bool)
    for p in parts:
        mask[part_slice(p)] = True  # a clear error for an unknown part
    weights = np.zeros(_SIZE)
    for p, w in (prior.items() if isinstance(prior, dict) else ((q, prior) for q in _SLICES)):
        if p not in _SLICES or not (np.isfinite(w) and w >= 0):
            raise ConfigError(f"learned_vqf.fit: prior weight for {p!r} must be a known part and ≥ 0, got {w!r}")
        weights[_SLICES[p]] = w
    root_w = np.sqrt(weights[mask] / len(seqs))
    t0 = time.perf_counter()

    start = np.zeros(_SIZE) if x0 is None else np.asarray(x0, dtype=float).copy()

    def residuals(y: np.ndarray) -> np.ndarray:
        x = start.copy()
        x[mask] = y
        g = correction_gains(x)
        out = []
        for a in seqs:
            try:
                th = theta_deg(base, g, a, calib_seconds, stride)
            except ConfigError:  # a trial point the correction refuses (a singular M): as bad as can be
                th = np.full(len(a.t_ns[::stride]), 180.0)
            out.append(np.sqrt(th / (len(th) * len(seqs))))
        if root_w.any():
            out.append(root_w * y)
        return np.concatenate(out)

    y0 = start[mask]
    r0 = residuals(y0)
    res = least_squares(residuals, y0, method="lm", diff_step=1e-3, max_nfev=max_nfev)
    x = start.copy()
    x[mask] = res.x
    gains = correction_gains(x)
    if log:
        log(f"    learned-vqf fit on {len(seqs)} recordings: mean θ {float(r0 @ r0):.4f}° → {float(res.fun @ res.fun):.4f}° "
            f"({describe(gains)}; {res.nfev} evaluations, {time.perf_counter() - t0:.0f} s)")
    return gains
