"""A probe, not a product: how much of each flight's gyro bias can the IMU alone reveal under the `none`
protocol, if the filter carries the bias as a state with a prior learned from the other recordings?

An error-state Kalman filter (attitude error and gyro bias, six states; the accelerometer's direction as
the measurement of the up, gated at |‖a‖ − 9.81| < 2 m/s²) starts each training flight (or `--data ROOT --sequences …`) from its
ground-truth first state and a bias prior learned from the other five training flights: their mean
whole-flight bias (`segment.closed_form_bias`) and, with `--prior cov`, their covariance (+ (0.3 mrad/s)²
on the diagonal, `--prior-floor-mrad-s`); `--prior frozen` keeps the bias at that mean (the learned constant, run through the same
filter). Leave one flight out, so every figure is on a flight the prior did not see. Prints per flight the
mean θ_D, tilt and heading (degrees, no alignment: the initial state is the ground truth's) and the bias
error at 10 s, 30 s, 60 s and the end (mrad/s, per IMU axis). `--compose` also runs the default model's
filter (`learned-recipe`'s catalogue method and gains) on each flight three ways: with the learned constant,
with the Kalman filter's bias of each sample subtracted from the gyro (causal: the bias up to that sample),
with the flight's own whole-flight bias (an oracle: what a perfect per-flight constant would give), and
with a constant 3×3 gyro matrix and bias fitted on the other flights (least squares on 80 ms ground-truth
orientation increments, `_matrix_fit`).

    PYTHONPATH=. .venv/bin/python benchmarks/bias_ekf_probe.py --prior cov --sigma-accel 1.0
    PYTHONPATH=. .venv/bin/python benchmarks/bias_ekf_probe.py --prior frozen --sigma-accel 1.0
    PYTHONPATH=. .venv/bin/python benchmarks/bias_ekf_probe.py --data $TUMVI_RAW --prior-floor-mrad-s 5
    PYTHONPATH=. .venv/bin/python benchmarks/bias_ekf_probe.py --compose --sigma-accel 0.5

Results and what they mean: docs/studies.md, "A gyro corrector for the IMU alone".
"""

from __future__ import annotations

import argparse
import functools

import numpy as np

from service import paths
from service.core import catalogue
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.core.bias_observer import BiasObserver, ObserverParams, prior_from_recordings
from service.core.imu_profile import whole_recording_bias
from service.core.metrics import tilt_heading_deg
from service.core.models import read_card, resolve_model_path
from service.core.segment import WORLD_UP_NONE, Calibration, Protocol
from training.data import read_split
from training.networks.windows import load_aligned


def _theta_tilt_heading(est: np.ndarray, a: AlignedSequence) -> tuple[float, float, float]:
    tilt, heading = (float(np.mean(x)) for x in tilt_heading_deg(est, a.quat_gt_wxyz))
    return float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz))), tilt, heading


@functools.cache
def _default_card():
    return read_card(resolve_model_path("learned-recipe"))


def _default_method() -> tuple[str, dict]:
    return _default_card().classical


def _default_filter(a: AlignedSequence, gyro_rad_s: np.ndarray) -> tuple[float, float, float]:
    """The default model's filter on `a` with `gyro_rad_s` in place of its gyro, no bias of its own (`none`)."""
    method, gains = _default_method()
    b = AlignedSequence(a.name, a.t_ns, gyro_rad_s, a.accel_m_s2, a.quat_gt_wxyz, imu=None)
    cal = Calibration(Protocol.NONE, np.zeros(3), WORLD_UP_NONE.copy(), int(a.t_ns[0]), int(a.t_ns[0]))
    return _theta_tilt_heading(catalogue.run_offline(method, b, 2.0, gains, calibration=cal), a)


def _none_vqf(a: AlignedSequence, constant: np.ndarray, observer: ObserverParams | None) -> tuple[float, float, float]:
    """The default's `none` method (`vqf-calibrated`, its card's gains) from `constant`, with `observer` in front."""
    card = _default_card()
    method, gains = card.none_classical or card.classical
    if observer is not None:
        gains = {**gains, **observer.gains()}
    cal = Calibration(Protocol.NONE, constant, WORLD_UP_NONE.copy(), int(a.t_ns[0]), int(a.t_ns[0]))
    return _theta_tilt_heading(catalogue.run_offline(method, a, 2.0, gains, calibration=cal), a)


def _matrix_fit(seqs: list[AlignedSequence], samples: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(M, b) with true rate ≈ M ω − b: least squares of the ground truth's rotation over blocks of
    `samples` against the summed measured increments (small-angle, 80 ms at 200 Hz)."""
    xs, ys = [], []
    for a in seqs:
        dt = np.diff(a.t_ns) * 1e-9
        n = (len(dt) // samples) * samples
        s = (a.gyro_rad_s[:-1] * dt[:, None])[:n].reshape(-1, samples, 3).sum(1)
        t = dt[:n].reshape(-1, samples).sum(1)
        q = a.quat_gt_wxyz
        d = quat.multiply(quat.conjugate(q[0:n:samples]), q[samples:n + 1:samples])
        xs.append(np.c_[s, -t])
        ys.append(quat.log_rotvec(d))
    w, *_ = np.linalg.lstsq(np.concatenate(xs), np.concatenate(ys), rcond=None)
    return w[:3].T, w[3]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--prior", choices=["cov", "frozen"], default="cov")
    ap.add_argument("--sigma-accel", type=float, default=1.0, help="the up measurement's σ (unit vector)")
    ap.add_argument("--prior-scale", type=float, default=1.0, help="multiplies the prior covariance")
    ap.add_argument("--data", default=None, help="a root in the ASL layout (default: EuRoC)")
    ap.add_argument("--sequences", default=None, help="comma-separated (default: the root's split.json train list)")
    ap.add_argument("--prior-floor-mrad-s", type=float, default=0.3,
                    help="σ added on the prior covariance's diagonal (mrad/s)")
    ap.add_argument("--compose", action="store_true",
                    help="also run the default's filter with the constant, the Kalman bias and the oracle")
    ap.add_argument("--vqf", choices=["up", "x", "free"], default=None,
                    help="also run the default's `none` method (VQF) with the observer in front of it, the prior "
                         "frozen along the training recordings' mean up (`up`), the body x axis (`x`) or nowhere")
    args = ap.parse_args(argv)
    root = paths.euroc_root() if args.data is None else args.data
    train = args.sequences.split(",") if args.sequences else read_split(root)["train"]
    flights = {a.name: a for a in load_aligned(str(root), train)}
    whole = {n: whole_recording_bias(a) for n, a in flights.items()}
    scores, composed, vq = [], [], []
    for name, a in flights.items():
        others = np.array([whole[m] for m in train if m != name])
        floor = np.eye(3) * (args.prior_floor_mrad_s * 1e-3) ** 2
        prior = (np.cov(others.T) if len(others) > 1 else 0.0) + floor if args.prior == "cov" else np.eye(3) * 1e-14
        obs = BiasObserver(ObserverParams(args.sigma_accel, prior * args.prior_scale), a.quat_gt_wxyz[0], others.mean(0))
        bias, out = obs.step_with_attitude(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
        theta, tilt, heading = _theta_tilt_heading(out, a)
        t_s = (a.t_ns - a.t_ns[0]) * 1e-9
        errs = [np.round((bias[min(np.searchsorted(t_s, s), len(t_s) - 1)] - whole[name]) * 1e3, 1).tolist()
                for s in (10, 30, 60, 1e9)]
        scores.append(theta)
        print(f"{name:16s} θ_D {theta:5.2f}  tilt {tilt:5.2f}  heading {heading:5.2f}  "
              f"bias error 10/30/60 s/end {errs}", flush=True)
        if args.compose:
            runs = {"constant": a.gyro_rad_s - others.mean(0), "kalman bias": a.gyro_rad_s - bias,
                    "oracle": a.gyro_rad_s - whole[name]}
            m, b = _matrix_fit([flights[n] for n in train if n != name])
            runs["matrix"] = a.gyro_rad_s @ m.T - b
            res = {k: _default_filter(a, g) for k, g in runs.items()}
            composed.append([r[0] for r in res.values()])
            print("  default's filter θ_D / tilt / heading: " + ";  ".join(
                f"{k} {r[0]:.2f} / {r[1]:.2f} / {r[2]:.2f}" for k, r in res.items()), flush=True)
        if args.vqf:
            up = {"up": np.mean([flights[m].accel_m_s2.mean(0) for m in train if m != name], axis=0),
                  "x": np.array([1.0, 0, 0]), "free": None}[args.vqf]
            cov = prior_from_recordings(others, up, args.prior_floor_mrad_s * 1e-3)
            vq.append([_none_vqf(a, others.mean(0), None), _none_vqf(a, others.mean(0), ObserverParams(args.sigma_accel, cov))])
            print(f"  VQF under none θ_D / tilt / heading: constant {vq[-1][0][0]:.2f} / {vq[-1][0][1]:.2f} / "
                  f"{vq[-1][0][2]:.2f};  observer {vq[-1][1][0]:.2f} / {vq[-1][1][1]:.2f} / {vq[-1][1][2]:.2f}", flush=True)
    print(f"mean θ_D {np.mean(scores):.3f} ({args.prior}, σ_a {args.sigma_accel}, prior ×{args.prior_scale})")
    if vq:
        v = np.array(vq)  # (flights, 2, 3)
        d = v[:, 0, 0] - v[:, 1, 0]
        print("VQF under none, mean θ_D / tilt / heading: constant {:.3f} / {:.3f} / {:.3f}, observer ({}) {:.3f} / "
              "{:.3f} / {:.3f}; constant − observer {:+.3f} ± {:.3f}° (paired standard error over flights)".format(
                  *v[:, 0].mean(0), args.vqf, *v[:, 1].mean(0), d.mean(), d.std(ddof=1) / np.sqrt(len(d))))
    if composed:
        c = np.array(composed)
        d = c[:, 0] - c[:, 1]
        print("default's filter, mean θ_D: constant {:.3f}, Kalman bias {:.3f}, oracle {:.3f}, matrix {:.3f}; "
              "constant − Kalman "
              "{:+.3f} ± {:.3f}° (paired standard error over flights)".format(
                  *c.mean(0), d.mean(), d.std(ddof=1) / np.sqrt(len(d))))


if __name__ == "__main__":
    main()
