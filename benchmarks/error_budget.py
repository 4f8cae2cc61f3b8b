"""Where the remaining error of the calibrated methods comes from, measured.

Six studies. The first five read the training flights only. The last reads one test flight, V1_01_easy,
to explain a figure that was already measured; no setting is chosen from it.

1. `bias`: the heading error of calibrated gyro integration against the calibration length, for two
   estimators of the bias from the calibration segment: the closed-form mean of (measured − true
   rate), which BASELINES.md and every shipped method use, and a least-squares fit of the bias to the
   rollout error over the segment (`scipy.optimize.least_squares`; the GA's objective, solved exactly).
1b. `drift`: a learned bias drift. Per flight, the in-flight bias (the closed-form bias over everything
   after the calibration segment) minus the segment's; leave-one-out, each flight gets the others'
   mean drift added to its own 2 s bias (all axes, or only x, the body axis that points up), scaled by
   0.5 or 1, and runs the `tilt-accel` surrogate.
2. `offset`: the `tilt-accel` surrogate with each flight's accelerometer alignment fitted on that flight
   itself (an oracle no deployment has), against the leave-one-out alignment it really gets.
2b. `mount`: a mount correction from the calibration segment. R_m, the shortest arc that takes the
   aligned accelerometer at rest onto the ground-truth up at rest, turns the gyro (and the
   accelerometer alignment) into the reference body frame before the surrogate runs; the same for
   gyro-only calibrated integration.
3. `ekf`: an error-state Kalman filter (attitude, velocity, position, gyro and accelerometer bias) with
   the pseudo-measurement that a flight stays near its start (σ_p), heading updates cut. A bounded
   position observes tilt through the double integral of the accelerometer, with no trust in its
   direction. It is an experiment, not shipped.
4. `frame`: a perfect IMU attitude, seen from a reference body frame that is turned against the IMU by
   φ. It is first-state aligned like any estimate and scored with θ_D, and φ is V1_01's accelerometer
   offset at rest.

    .venv/bin/python benchmarks/error_budget.py [bias|drift|offset|mount|ekf|frame ...] [--plot docs/v1_01_frame.png]
    # all: about 1 min on 2 cores

The figures are in docs/results.md, "Where the error is".
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import butter, sosfiltfilt
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.core import metrics
from service.core import quaternion as quat
from service.core.alignment import first_state_align
from service.core.catalogue import run_offline as run_baseline
from service.core.geometry import rotation_between
from service.core.integrators import GyroIntegrator
from service.core.segment import closed_form_bias, world_up_from_segment
from service.core.simulate import skew
from service.core.streaming import Samples
from training.filters import tilt
from training.networks.windows import default_euroc_root, load_aligned, read_split

CHOSEN = tilt.TiltGains(0.1, 0.5)  # the shipped card's gains (models/tilt-accel/model.json, training.validation)
CALIB_S = 2.0


def lsq_bias(a, calib_seconds: float) -> np.ndarray:
    """The bias whose integration from q_gt[0] best follows the ground truth over the segment."""
    seg = a.head(calib_seconds)

    def residuals(b):
        q = quat.integrate_gyro(seg.quat_gt_wxyz[0], seg.gyro_rad_s[:-1] - b, seg.dt_s)
        return quat.log_rotvec(quat.multiply(quat.conjugate(seg.quat_gt_wxyz), q))[1:].ravel()

    return least_squares(residuals, closed_form_bias(a, calib_seconds), x_scale=1e-3, method="lm").x


def study_bias(seqs) -> None:
    print("1. heading error (°) of calibrated integration, training flights:", ", ".join(a.name for a in seqs))
    for name, fn in (("closed-form mean", closed_form_bias), ("least-squares rollout", lsq_bias)):
        for cs in (1.0, 2.0, 3.0, 5.0, 10.0):
            heads = []
            for a in seqs:
                q = GyroIntegrator(a.quat_gt_wxyz[0], fn(a, cs)).push(Samples(a.t_ns, a.gyro_rad_s)).quat_wxyz
                heads.append(metrics.tilt_heading_deg(q, a.quat_gt_wxyz)[1].mean())
            print(f"   {name:22s} {cs:4.0f} s: " + " ".join(f"{h:.3f}" for h in heads) + f"  mean {np.mean(heads):.3f}")


def study_drift(seqs, loo: dict) -> None:
    print("1b. tilt-accel surrogate θ_D (°) with a learned bias drift added to the 2 s bias (leave-one-out)")
    drift = {}
    for a in seqs:
        k = len(a.head(CALIB_S))
        true_rate = quat.rate_from_quaternions(a.quat_gt_wxyz, a.dt_s)
        drift[a.name] = np.mean(a.gyro_rad_s[k:-1] - true_rate[k:], axis=0) - closed_form_bias(a, CALIB_S)
        # vibration: RMS of the 20 Hz high-passed accelerometer (motors off, idling, flying)
        hf = np.linalg.norm(sosfiltfilt(butter(4, 20.0, btype="high", fs=1e9 / np.median(np.diff(a.t_ns)),
                                               output="sos"), a.accel_m_s2, axis=0), axis=1)
        vib = (np.sqrt(np.mean(hf[:k] ** 2)), np.sqrt(np.mean(hf[k:] ** 2)))
        print(f"   {a.name:16s} in-flight − segment bias (mrad/s): {np.round(drift[a.name] * 1e3, 3)}; "
              f"vibration segment / flight {vib[0]:.2f} / {vib[1]:.2f} m/s²")
    for axes, mask in (("all axes", np.ones(3)), ("x only", np.array([1.0, 0.0, 0.0]))):
        for scale in (0.0, 0.5, 1.0):
            rows = []
            for a in seqs:
                extra = scale * mask * np.mean([drift[b.name] for b in seqs if b is not a], axis=0)
                est = tilt.tilt_filter(a, np.array(loo[a.name]), CHOSEN, CALIB_S,
                                       bias_rad_s=closed_form_bias(a, CALIB_S) + extra)
                rows.append(_tilt_row(a, est)[0])
            print(f"   {axes:8s} × {scale:.1f}: " + " ".join(f"{r:.3f}" for r in rows) + f"  mean {np.mean(rows):.3f}")


def _tilt_row(a, est) -> tuple[float, float]:
    t, _ = metrics.tilt_heading_deg(est, a.quat_gt_wxyz)
    return float(quat.distance_deg(est, a.quat_gt_wxyz).mean()), float(t.mean())


def study_offset(seqs, loo: dict) -> None:
    print("2. tilt-accel surrogate, θ_D / tilt (°): leave-one-out alignment vs the flight's own (oracle)")
    own = tilt.accel_up_offsets(seqs)
    acc = {"loo": [], "own": []}
    for a in seqs:
        cells = []
        for label, rv in (("loo", np.array(loo[a.name])), ("own", own[a.name])):
            r = _tilt_row(a, tilt.tilt_filter(a, rv, CHOSEN, CALIB_S))
            acc[label].append(r)
            cells.append(f"{label} {r[0]:.3f} / {r[1]:.3f}")
        print(f"   {a.name:16s} " + "   ".join(cells))
    for label, rows in acc.items():
        m = np.mean(rows, axis=0)
        print(f"   mean {label}: {m[0]:.3f} / {m[1]:.3f}")


def rest_arc(a, align: Rotation) -> Rotation:
    """The shortest arc from the aligned accelerometer at rest (mean over the calibration segment) to
    the ground-truth up seen from the body there (`geometry.rotation_between`)."""
    seg = a.head(CALIB_S)
    q = rotation_between(align.apply(seg.accel_m_s2).mean(0), tilt.body_up_gt(seg).mean(0))
    return Rotation.from_quat(q[[1, 2, 3, 0]])


def study_mount(seqs, loo: dict) -> None:
    print("2b. θ_D (°) without / with a mount correction from the calibration segment (tilt-accel surrogate; sins-calibrated)")
    rows = []
    for a in seqs:
        ra = Rotation.from_rotvec(np.array(loo[a.name]))
        rm = rest_arc(a, ra)
        turned = replace(a, gyro_rad_s=rm.apply(a.gyro_rad_s))
        row = []
        for seq, align in ((a, ra), (turned, rm * ra)):
            est = tilt.tilt_filter(seq, align.as_rotvec(), CHOSEN, CALIB_S)
            q = run_baseline("sins-calibrated", seq, CALIB_S)
            row += [float(quat.distance_deg(est, a.quat_gt_wxyz).mean()), float(quat.distance_deg(q, a.quat_gt_wxyz).mean())]
        rows.append(row)
        print(f"   {a.name:16s} R_m {np.degrees(rm.magnitude()):.2f}°: tilt-accel {row[0]:.3f} → {row[2]:.3f}, "
              f"sins-calibrated {row[1]:.3f} → {row[3]:.3f}")
    m = np.mean(rows, axis=0)
    print(f"   mean: tilt-accel {m[0]:.3f} → {m[2]:.3f}, sins-calibrated {m[1]:.3f} → {m[3]:.3f}")


def bounded_motion_ekf(a, align_rotvec, calib_seconds=CALIB_S, sigma_p_m=5.0, every=400,
                       gyro_noise=5e-4, accel_noise=4e-2, gyro_walk=6e-5, accel_walk=1e-2) -> np.ndarray:
    """15-state error-state EKF. Position pseudo-measurement p = p(0) ± σ_p every `every` samples, zero
    velocity during the calibration segment, no correction of the heading (world z) or of the gyro
    bias (their corrections fit the pseudo-measurement's errors, measured: worse on every flight)."""
    b = closed_form_bias(a, calib_seconds)
    up = world_up_from_segment(a, calib_seconds, align_rotvec)
    acc = Rotation.from_rotvec(align_rotvec).apply(a.accel_m_s2)
    k0 = len(a.head(calib_seconds))
    g_w = -np.linalg.norm(acc[:k0].mean(0)) * up
    rot = Rotation.from_quat(a.quat_gt_wxyz[0][[1, 2, 3, 0]]).as_matrix()
    v, p, bg, ba = np.zeros(3), np.zeros(3), b.copy(), np.zeros(3)
    cov = np.diag([1e-8] * 3 + [1e-6] * 6 + [1e-6] * 3 + [0.05**2] * 3)
    out = np.empty((len(a), 3, 3))
    out[0] = rot
    eye = np.eye(15)
    for k, dt in enumerate(a.dt_s):
        f = acc[k] - ba
        rf = rot @ f
        jac = np.zeros((15, 15))
        jac[0:3, 9:12] = -rot
        jac[3:6, 0:3] = -skew(rf)
        jac[3:6, 12:15] = -rot
        jac[6:9, 3:6] = np.eye(3)
        fk = eye + jac * dt
        q_diag = np.repeat([gyro_noise**2, accel_noise**2, 0.0, gyro_walk**2, accel_walk**2], 3) * dt
        cov = fk @ cov @ fk.T + np.diag(q_diag)
        a_w = rf + g_w
        p = p + v * dt + 0.5 * a_w * dt * dt
        v = v + a_w * dt
        rot = rot @ Rotation.from_rotvec((a.gyro_rad_s[k] - bg) * dt).as_matrix()
        if (k + 1) % every == 0 or (k + 1 < k0 and (k + 1) % 20 == 0):
            h = np.zeros((3, 15))
            if k + 1 < k0:  # at rest during the calibration segment: zero velocity
                h[:, 3:6], z, rn = np.eye(3), -v, np.eye(3) * 0.01**2
            else:
                h[:, 6:9], z, rn = np.eye(3), -p, np.eye(3) * sigma_p_m**2
            gain = np.linalg.solve(h @ cov @ h.T + rn, h @ cov).T
            if k + 1 >= k0:
                gain[2, :] = 0.0  # no heading correction
                gain[9:12, :] = 0.0  # no gyro bias correction
            dx = gain @ z
            ikh = eye - gain @ h
            cov = ikh @ cov @ ikh.T + gain @ rn @ gain.T
            rot = Rotation.from_rotvec(dx[0:3]).as_matrix() @ rot
            v, p, ba = v + dx[3:6], p + dx[6:9], ba + dx[12:15]
        out[k + 1] = rot
    return Rotation.from_matrix(out).as_quat()[:, [3, 0, 1, 2]]


def study_ekf(seqs, loo: dict) -> None:
    print("3. θ_D / tilt (°): tilt-accel surrogate vs the bounded-motion EKF (same leave-one-out alignment)")
    rows = {"tilt-accel": [], "ekf σp=3": [], "ekf σp=5": []}
    for a in seqs:
        rv = np.array(loo[a.name])
        res = {"tilt-accel": _tilt_row(a, tilt.tilt_filter(a, rv, CHOSEN, CALIB_S)),
               "ekf σp=3": _tilt_row(a, bounded_motion_ekf(a, rv, sigma_p_m=3.0)),
               "ekf σp=5": _tilt_row(a, bounded_motion_ekf(a, rv, sigma_p_m=5.0))}
        for k, r in res.items():
            rows[k].append(r)
        print(f"   {a.name:16s} " + "   ".join(f"{k} {r[0]:.3f} / {r[1]:.3f}" for k, r in res.items()))
    print("   mean " + "   ".join(f"{k} {np.mean(r, axis=0)[0]:.3f} / {np.mean(r, axis=0)[1]:.3f}" for k, r in rows.items()))


def study_frame(root: Path, train, plot: Path | None = None) -> None:
    (a,) = load_aligned(root, ["V1_01_easy"])
    phi = rest_arc(a, Rotation.identity())  # the raw accelerometer → the reference up
    print(f"4. V1_01_easy: accelerometer vs reference up at rest (first {CALIB_S:g} s): {np.degrees(phi.magnitude()):.2f}°")
    q_phi = phi.as_quat()[[3, 0, 1, 2]]
    frame = first_state_align(quat.multiply(a.quat_gt_wxyz, np.broadcast_to(q_phi, (len(a), 4))), a.quat_gt_wxyz)
    th = quat.distance_deg(frame, a.quat_gt_wxyz)
    t, h = metrics.tilt_heading_deg(frame, a.quat_gt_wxyz)
    print(f"   a perfect IMU attitude seen from a reference frame turned by it: θ_D {th.mean():.3f}° "
          f"(tilt {t.mean():.3f}°, heading {h.mean():.3f}°, max {th.max():.2f}°)")
    if plot is not None:
        from service.formats.plotting import plot_errors

        gyro_only = run_baseline("sins-calibrated", a, CALIB_S)
        surrogate = tilt.tilt_filter(a, tilt.accel_alignment(train), CHOSEN, CALIB_S)
        plot_errors(a.t_ns, a.quat_gt_wxyz, {
            f"perfect attitude, reference frame turned {np.degrees(phi.magnitude()):.2f}°": frame,
            "sins-calibrated (gyro only)": gyro_only,
            "tilt-accel (surrogate)": surrogate,
        }, plot, title="V1_01_easy")
        print(f"   plot: {plot}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    studies = {"bias", "drift", "offset", "mount", "ekf", "frame"}
    ap.add_argument("studies", nargs="*", default=["bias", "drift", "offset", "mount", "ekf", "frame"],
                    help=", ".join(sorted(studies)))
    ap.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                    help="frame study: error vs time of the turned-frame attitude and two methods")
    args = ap.parse_args()
    if set(args.studies) - studies:
        ap.error(f"unknown studies {sorted(set(args.studies) - studies)}; known: {sorted(studies)}")
    root = default_euroc_root()
    seqs = load_aligned(root, read_split(root)["train"])
    # each flight's alignment fitted on the other five, as `orinet train --variant tilt` does per fold
    loo = {a.name: tilt.accel_alignment([b for b in seqs if b is not a]) for a in seqs}
    for s in args.studies:
        {"bias": lambda: study_bias(seqs), "drift": lambda: study_drift(seqs, loo), "offset": lambda: study_offset(seqs, loo),
         "mount": lambda: study_mount(seqs, loo),
         "ekf": lambda: study_ekf(seqs, loo), "frame": lambda: study_frame(root, seqs, args.plot)}[s]()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
