"""The `tilt` variant's fitting: a learned accelerometer alignment and the tilt-feedback gains.

Why this variant exists (measured, docs/results.md "Where the error is"): most of calibrated integration's error on
EuRoC is tilt, and the accelerometer observes tilt; but on every EuRoC sequence the low-passed
accelerometer direction and the ground-truth "up" seen from the body disagree by a nearly constant
0.4–1° (`accel_up_offsets`: the same direction, about 0.7° about the body z axis, in 9 of 11
sequences). A classical filter that trusts the accelerometer is pulled to that offset. The offset
is a property of the sensor (accelerometer bias / misalignment against the gyro frame that the
ground truth uses), which is what a model trained on one particular IMU can learn.

What is learned, on the training split only:
1. `accel_alignment`: the rotation R_a that maps the low-passed accelerometer direction onto the
   ground-truth up in the body frame: the mean rotation over every training sample of the shortest
   arc between the two (`scipy.spatial.transform.Rotation.mean`), edges of each flight dropped.
2. the tilt-feedback gain k (rad/s) and the gate width σ (m/s²) of
       ω ← ω̂ + k·exp(−((|ā| − g)/σ)²)·(ā/|ā| × v̂),   v̂ = R(q)ᵀ·u,
   ā the accelerometer after R_a averaged over the window (the network's window), u the world up;
   chosen by leave-one-sequence-out validation over the training sequences (`select_gains`):
   each fold refits R_a without the held-out flight and scores the whole held-out flight.

`tilt_filter` is the numpy surrogate of the graph used for that choice (the graph itself,
`training.networks.model.tilt_increments`, runs in the engine: N overlapping windows per step, fused). The
surrogate's ā_k is the triangular mean over samples k−N+1 … k+N−1 of the corrected accelerometer,
which is what the average of the N windows' means containing step k amounts to.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfiltfilt
from scipy.spatial.transform import Rotation

from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.core.gates import Gate
from service.core.integrators import TiltCorrectedIntegrator, TiltParams
from service.core.models import Variant
from service.core.segment import closed_form_bias, world_up_from_segment
from service.core.streaming import Samples
from service.core.types import median_dt_s
from service.errors import ConfigError
from training.data import load_aligned, training_names

GRAVITY_M_S2 = 9.81
LOWPASS_HZ = 0.5  # accelerometer low-pass for the alignment fit (gravity direction, not motion)
EDGE_S = 2.5  # seconds dropped at both ends of a flight for the alignment fit (filter edges)
GAIN_GRID_RAD_S = (0.03, 0.05, 0.1, 0.2)
SIGMA_GRID_M_S2 = (0.25, 0.5, 1.0, 1e9)  # 1e9: no gate


def _rate_hz(t_ns: np.ndarray) -> float:
    return 1.0 / median_dt_s(t_ns)


def body_up_gt(a: AlignedSequence) -> np.ndarray:
    """Ground-truth world up (+z) seen from the body, (K, 3)."""
    z = np.broadcast_to([0.0, 0.0, 1.0], (len(a), 3))
    return quat.rotate(quat.conjugate(a.quat_gt_wxyz), z)


def lowpassed_accel_dir(a: AlignedSequence) -> np.ndarray:
    """Unit directions of the zero-phase low-passed accelerometer (LOWPASS_HZ, 2nd-order Butterworth)."""
    fs = _rate_hz(a.t_ns)
    sos = butter(2, LOWPASS_HZ, fs=fs, output="sos")
    f = sosfiltfilt(sos, a.accel_m_s2, axis=0)
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def _fit_pairs(a: AlignedSequence) -> tuple[np.ndarray, np.ndarray]:
    edge = round(EDGE_S * _rate_hz(a.t_ns))
    if len(a) <= 2 * edge + 10:
        raise ConfigError(f"{a.name}: {len(a)} samples are too few to fit the accelerometer alignment")
    return lowpassed_accel_dir(a)[edge:-edge], body_up_gt(a)[edge:-edge]


def _shortest_arcs(acc_dir: np.ndarray, up: np.ndarray) -> Rotation:
    """Per sample, the shortest-arc rotation taking the accelerometer direction onto the up."""
    axis = np.cross(acc_dir, up)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.arctan2(s, np.sum(acc_dir * up, axis=1, keepdims=True))
    return Rotation.from_rotvec(axis / np.maximum(s, 1e-15) * ang)


def accel_up_offsets(sequences: list[AlignedSequence]) -> dict[str, np.ndarray]:
    """Per flight: rotation vector (rad) of its `accel_alignment` fitted on that flight alone."""
    return {a.name: _shortest_arcs(*_fit_pairs(a)).mean().as_rotvec() for a in sequences}


def accel_alignment(sequences: list[AlignedSequence]) -> np.ndarray:
    """Rotation vector (rad, (3,)) of R_a: the mean (`Rotation.mean`, chordal) over all samples of all
    sequences of the shortest-arc rotation taking the low-passed accelerometer direction onto the
    ground-truth up.

    Not Wahba's least squares (`Rotation.align_vectors`): with the body's up always near one axis the
    rotation about that axis is unobservable, and the least-squares fit wanders there (25° on the
    training split); shortest arcs carry no rotation about the up, only the tilt offset.
    """
    if not sequences:
        raise ConfigError("no sequence to fit the accelerometer alignment on")
    acc, up = zip(*(_fit_pairs(a) for a in sequences))
    return _shortest_arcs(np.concatenate(acc), np.concatenate(up)).mean().as_rotvec()


def window_mean_accel(accel_m_s2: np.ndarray, n: int) -> np.ndarray:
    """ā_k: triangular mean over samples k−n+1 … k+n−1 (ends: the samples present)."""
    w = np.concatenate([np.arange(1, n + 1), np.arange(n - 1, 0, -1)]).astype(float)
    num = np.stack([np.convolve(accel_m_s2[:, j], w, mode="same") for j in range(3)], axis=1)
    den = np.convolve(np.ones(len(accel_m_s2)), w, mode="same")[:, None]
    return num / den


@dataclass(frozen=True)
class TiltGains:
    gain_rad_s: float
    sigma_m_s2: float


def tilt_filter(
    a: AlignedSequence,
    align_rotvec: np.ndarray,
    gains: TiltGains,
    calib_seconds: float = 5.0,
    n: int = 11,
    gravity_m_s2: float = GRAVITY_M_S2,
    bias_rad_s: np.ndarray | None = None,
    up: np.ndarray | None = None,
) -> np.ndarray:
    """The surrogate: closed-form bias and world up from the first `calib_seconds` (or the given
    `bias_rad_s`, `up`), then the tilt feedback per sample from q_gt[0]. Returns (K, 4).

    It is `sins-tilt`'s loop (`integrators.TiltCorrectedIntegrator`) fed the window-mean corrected
    accelerometer ā, with no low-pass of its own (τ = 0) and the gate σ."""
    b = closed_form_bias(a, calib_seconds) if bias_rad_s is None else np.asarray(bias_rad_s, dtype=float)
    u = world_up_from_segment(a, calib_seconds, align_rotvec) if up is None else np.asarray(up, dtype=float)
    acc = window_mean_accel(Rotation.from_rotvec(align_rotvec).apply(a.accel_m_s2), n)
    params = TiltParams(gain_rad_s=float(gains.gain_rad_s), tau_s=0.0, gate_sigma_m_s2=float(gains.sigma_m_s2),
                        gravity_m_s2=float(gravity_m_s2))
    f = TiltCorrectedIntegrator(a.quat_gt_wxyz[0], b, u, params)
    return f.push(Samples(a.t_ns, a.gyro_rad_s, acc)).quat_wxyz


def _score(args) -> tuple[int, int, float]:
    fold, gi, a, rotvec, gains, calib_seconds, n = args
    est = tilt_filter(a, rotvec, gains, calib_seconds, n)
    return fold, gi, float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz)))


def select_gains(
    sequences: list[AlignedSequence],
    calib_seconds: float = 5.0,
    n: int = 11,
    gain_grid=GAIN_GRID_RAD_S,
    sigma_grid=SIGMA_GRID_M_S2,
    processes: int = 2,
    progress=None,
) -> dict:
    """Leave-one-sequence-out over `sequences`: per fold R_a from the others, every (k, σ) scored on
    the whole held-out flight (mean θ_D). Returns the grid, per-fold scores, the chosen gains (best
    mean over folds) and the folds' alignments."""
    if len(sequences) < 2:
        raise ConfigError("leave-one-out needs at least 2 training sequences")
    grid = [TiltGains(k, s) for k, s in itertools.product(gain_grid, sigma_grid)]
    rotvecs = [accel_alignment([b for j, b in enumerate(sequences) if j != i]) for i in range(len(sequences))]
    jobs = [(i, gi, a, rotvecs[i], g, calib_seconds, n) for i, a in enumerate(sequences) for gi, g in enumerate(grid)]
    scores = np.full((len(sequences), len(grid)), np.nan)
    if processes > 1:
        from multiprocessing import get_context

        with get_context("fork").Pool(processes) as pool:
            for done, (i, gi, v) in enumerate(pool.imap_unordered(_score, jobs), 1):
                scores[i, gi] = v
                if progress:
                    progress(done, len(jobs))
    else:
        for done, job in enumerate(jobs, 1):
            i, gi, v = _score(job)
            scores[i, gi] = v
            if progress:
                progress(done, len(jobs))
    means = scores.mean(axis=0)
    best = int(np.argmin(means))
    return {
        "calib_seconds": calib_seconds,
        "sequences": [a.name for a in sequences],
        "grid": [{"gain_rad_s": g.gain_rad_s, "sigma_m_s2": g.sigma_m_s2, "loo_mean_deg": float(m),
                  "per_sequence_deg": [float(v) for v in scores[:, gi]]} for gi, (g, m) in enumerate(zip(grid, means))],
        "chosen": {"gain_rad_s": grid[best].gain_rad_s, "sigma_m_s2": grid[best].sigma_m_s2},
        "loo_mean_deg": float(means[best]),
        "loo_per_sequence_deg": {a.name: float(scores[i, best]) for i, a in enumerate(sequences)},
        "fold_alignments_rotvec_rad": {a.name: [float(v) for v in rotvecs[i]] for i, a in enumerate(sequences)},
    }


CALIB_SECONDS_GRID = (2.0, 5.0)


def write_tilt_checkpoint(out_dir, seqs: list[AlignedSequence], rotvec: np.ndarray, gain_rad_s: float,
                          sigma_m_s2: float, preset: str, seed: int, training_extra: dict, t0: float) -> tuple:
    """Build the `tilt` network (R_a, k, σ in its graph; LSTM correction at its zero initialisation)
    and save RUN_DIR/best.pt with `training` = the record (`training_extra` merged in). Returns
    (model config, training record)."""
    import torch  # here, with the network and its windows: the rest of this module is numpy and scipy

    from training.config import TrainConfig, model_config
    from training.networks.model import build_model, save_checkpoint
    from training.networks.windows import Segment, WindowSet, fit_scaling

    out_dir = Path(out_dir)
    rate_hz = float(np.median([_rate_hz(a.t_ns) for a in seqs]))
    torch.manual_seed(seed)
    ws = WindowSet([(a, Segment(a.name, 0, len(a))) for a in seqs], with_accel=True)
    mcfg = model_config(
        preset, variant=Variant.TILT.value, use_accel=True, dropout=0.0,
        accel_align_rotvec_rad=tuple(float(v) for v in rotvec),
        tilt_gain_rad_s=float(gain_rad_s), tilt_sigma_m_s2=float(sigma_m_s2),
    ).with_scaling(fit_scaling(ws))
    model, dqnet = build_model(mcfg)
    minutes = (time.time() - t0) / 60.0
    names = [a.name for a in seqs]
    tcfg = TrainConfig(preset=preset, sequences=tuple(names), seed=seed, epochs=0, sample_rate_hz=rate_hz,
                       extra={"variant": Variant.TILT.value})
    training = {
        "sequences": names, "epochs": 0, "minutes": minutes, "seed": seed,
        "noise_density": None, "noise_density_source": "not used by this variant",
        "sample_rate_hz": rate_hz, "calibration_method": "closed-form",
        "learned": {"accel_align_rotvec_rad": [float(v) for v in rotvec],
                    "accel_align_deg": float(np.degrees(np.linalg.norm(rotvec))),
                    "gain_rad_s": float(gain_rad_s), "sigma_m_s2": float(sigma_m_s2)},
        **training_extra,
    }
    state = {"gate_weights": {"w1": 1.0, "w2": 0.0}, "gate_default": Gate.AVERAGE.value, "training": training,
             "stage": "done", "epoch": 0, "minutes": minutes}
    save_checkpoint(out_dir / "best.pt", model, dqnet, mcfg, tcfg.to_dict(), state)
    return mcfg, training


def fit_run(
    out_dir,
    data_root,
    sequences: list[str] | None = None,
    preset: str = "tiny",
    seed: int = 0,
    calib_grid=CALIB_SECONDS_GRID,
    processes: int = 2,
    progress: bool = True,
) -> dict:
    """`orinet train --variant tilt`: fit R_a, choose (calibration length, k, σ) by leave-one-out on the
    training sequences, and write RUN_DIR/best.pt (the checkpoint format of `training.networks.model`) and
    RUN_DIR/report.json. The LSTM correction stays at its zero initialisation (docs/methods.md "Decisions (and why)": the learned
    part of this variant is the alignment and the gains). Never reads the test list."""
    from training.report import write_report

    t0 = time.time()
    out_dir = Path(out_dir)
    names = training_names(data_root, sequences)
    seqs = load_aligned(data_root, names)
    per_calib = {}
    for cs in calib_grid:
        def show(done, total, cs=cs):
            if progress and (done == total or done % 8 == 0):
                print(f"  calibration {cs:g} s: {done}/{total} leave-one-out runs", flush=True)
        per_calib[cs] = select_gains(seqs, calib_seconds=cs, processes=processes, progress=show)
        print(f"calibration {cs:g} s: best leave-one-out mean θ_D {per_calib[cs]['loo_mean_deg']:.4f}° at "
              f"{per_calib[cs]['chosen']}", flush=True)
    best_cs = min(per_calib, key=lambda c: per_calib[c]["loo_mean_deg"])
    chosen = per_calib[best_cs]
    rotvec = accel_alignment(seqs)
    validation = {
        "rule": "leave-one-sequence-out over the training sequences, whole held-out flights, mean θ_D "
                "(surrogate filter training.filters.tilt.tilt_filter, closed-form bias over the calibration segment)",
        "calibration_seconds": best_cs,
        "loo_mean_deg": chosen["loo_mean_deg"],
        "loo_per_sequence_deg": chosen["loo_per_sequence_deg"],
        "per_calibration": {f"{c:g}": {"loo_mean_deg": r["loo_mean_deg"], "chosen": r["chosen"]}
                            for c, r in per_calib.items()},
    }
    mcfg, training = write_tilt_checkpoint(
        out_dir, seqs, rotvec, chosen["chosen"]["gain_rad_s"], chosen["chosen"]["sigma_m_s2"], preset, seed,
        {"validation": validation, "calibration_seconds": best_cs}, t0)
    minutes = training["minutes"]
    report = {"run_dir": str(out_dir), "variant": Variant.TILT.value, "preset": preset, "model_config": mcfg.to_dict(),
              "training": training, "leave_one_out": {f"{c:g}": r for c, r in per_calib.items()},
              "accel_up_offsets_rotvec_rad": {k: [float(x) for x in v] for k, v in accel_up_offsets(seqs).items()},
              "minutes": minutes, "checkpoints": {"best": str(out_dir / "best.pt")}}
    write_report(out_dir, report)
    print(f"tilt: calibration {best_cs:g} s, k {mcfg.tilt_gain_rad_s} rad/s, σ {mcfg.tilt_sigma_m_s2} m/s², "
          f"R_a {np.degrees(np.linalg.norm(rotvec)):.3f}°; leave-one-out mean θ_D {chosen['loo_mean_deg']:.4f}° "
          f"({minutes:.1f} min)", flush=True)
    return report

