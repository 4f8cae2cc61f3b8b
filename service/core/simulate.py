"""IMU simulator with known rotation trajectories, for tests and demos. Pure numpy (plus `write_asl`).

A trajectory gives, in closed form, the orientation q(t) (body → world, `[w, x, y, z]`), the true
body rate ω(t) (rad/s, body frame) and the world-frame acceleration a(t) (m/s²); `simulate` samples it
into a `service.core.types.Sequence` like a real EuRoC recording.

Sampling conventions (what the numbers in a simulated sequence mean):
- IMU instants: t_k = t0_ns + round(k · 1e9 / rate_hz) ns (int64), k = 0 … K−1 with
  K = floor(duration_s · rate_hz) + 1. No rate is assumed: 100, 200 and 400 Hz all work.
- Ground truth: the exact q(t_k) at every IMU instant (the same timestamps as the IMU).
- Gyro sample k = the MEAN true body rate over [t_k, t_{k+1}] + bias + white noise:
  ω̄_k = (1/Δt_k) ∫_{t_k}^{t_{k+1}} ω(t) dt (Gauss–Legendre quadrature, split at the end of the rest
  segment). With this convention the exact integration q_{k+1} = q_k ⊗ exp(ω̄_k·Δt_k) of the
  noise-free, bias-free samples reproduces the ground truth exactly (to rounding) wherever the
  rotation axis is fixed in the body (constant-rate segments, rest, the rest → motion step); for
  multi-axis motion it differs by the coning term, O(Δt²) per step.
- Accel sample k = the INSTANTANEOUS specific force at t_k in the body frame,
  f_k = R(q_k)ᵀ · (a_world(t_k) + g·up) + bias + white noise, world z up (up = [0, 0, 1]), so a device
  at rest reads +g along its body "up" axis.
- White noise: σ = density · √rate_hz per sample (continuous-time density in unit/√Hz sampled at
  rate_hz), independent per axis, from `numpy.random.default_rng(seed)`.
- The bias is constant: measured = true + b (the project's convention).

Run `python -m service.core.simulate OUT_FOLDER` to write a 20 s simulated sequence in the ASL layout.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.core import quaternion as quat
from service.core.types import GroundTruth, ImuData, Sequence
from service.errors import ConfigError

ADIS16448_GYRO_NOISE_DENSITY = 1.6968e-4  # rad/s/√Hz (EuRoC sensor.yaml)
ADIS16448_GYRO_RANDOM_WALK = 1.9393e-5  # rad/s²/√Hz (written to sensor.yaml only; bias here is constant)
ADIS16448_ACCEL_NOISE_DENSITY = 2.0e-3  # m/s²/√Hz
ADIS16448_ACCEL_RANDOM_WALK = 3.0e-3  # m/s³/√Hz (sensor.yaml only)
DEFAULT_GYRO_BIAS_RAD_S = (-0.0022, 0.0208, 0.0757)  # the size of EuRoC's estimated biases
DEFAULT_T0_NS = 1_403_636_580_838_555_648  # an EuRoC-like epoch, so int64 ns arithmetic is exercised
UP = np.array([0.0, 0.0, 1.0])

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(8)  # on [−1, 1]; exact for degree ≤ 15

IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GT_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
    "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
    "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)


def skew(v: np.ndarray) -> np.ndarray:
    """[v]×, (..., 3) → (..., 3, 3)."""
    x, y, z = np.moveaxis(v, -1, 0)
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)


def right_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """SO(3) right Jacobian J_r(φ) = I − (1−cos θ)/θ²·[φ]× + (θ − sin θ)/θ³·[φ]×², (..., 3) → (..., 3, 3).

    For R(t) = R0·Exp(φ(t)) the body rate is ω = J_r(φ)·φ̇. Series expansions below θ = 1e-4.
    """
    phi = np.asarray(rotvec, dtype=float)
    th = np.linalg.norm(phi, axis=-1)
    small = th < 1e-4
    ts = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ts - np.sin(ts)) / ts**3)
    k = skew(phi)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye - a[..., None, None] * k + b[..., None, None] * (k @ k)


@dataclass(frozen=True)
class Trajectory:
    """Base class: a body that stays at `q0_wxyz` for `rest_s` seconds, then moves.

    Subclasses define the motion with τ = t − rest_s ≥ 0: `_motion_quat(τ)` (relative to q0, identity at
    τ = 0), `_motion_rate(τ)` (body rate, rad/s) and optionally `_motion_accel(τ)` (world, m/s²).
    All times in seconds from the first IMU sample, arrays (K,) → (K, 4) / (K, 3).
    """

    q0_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    rest_s: float = 0.0

    def _motion_quat(self, tau_s: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _motion_rate(self, tau_s: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _motion_accel(self, tau_s: np.ndarray) -> np.ndarray:
        return np.zeros(np.shape(tau_s) + (3,))

    def quat_wxyz(self, t_s: np.ndarray) -> np.ndarray:
        """Orientation body → world at times t_s (s), (K,) → (K, 4), unit."""
        tau = np.maximum(np.asarray(t_s, dtype=float) - self.rest_s, 0.0)
        q0 = quat.normalize(np.asarray(self.q0_wxyz, dtype=float))
        return quat.multiply(q0, self._motion_quat(tau))

    def body_rate_rad_s(self, t_s: np.ndarray) -> np.ndarray:
        """True body rate (rad/s, body frame) at times t_s, (K,) → (K, 3); zero during the rest."""
        t = np.asarray(t_s, dtype=float)
        tau = np.maximum(t - self.rest_s, 0.0)
        return np.where((t >= self.rest_s)[..., None], self._motion_rate(tau), 0.0)

    def accel_world_m_s2(self, t_s: np.ndarray) -> np.ndarray:
        """World-frame acceleration (m/s², gravity excluded) at times t_s, (K,) → (K, 3)."""
        t = np.asarray(t_s, dtype=float)
        tau = np.maximum(t - self.rest_s, 0.0)
        return np.where((t >= self.rest_s)[..., None], self._motion_accel(tau), 0.0)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        """World position (m), (K,) → (K, 3). The base trajectories do not translate."""
        return np.zeros(np.shape(t_s) + (3,))

    def mean_body_rate_rad_s(self, t0_s: np.ndarray, t1_s: np.ndarray) -> np.ndarray:
        """(1/(t1−t0))·∫_{t0}^{t1} ω(t) dt per interval, (K,), (K,) → (K, 3).

        The rate is zero before `rest_s`, so only [max(t0, rest_s), t1] is integrated (8-point
        Gauss–Legendre on that part; the motion rates here are smooth, so this is exact to rounding
        at IMU rates).
        """
        t0 = np.asarray(t0_s, dtype=float)
        t1 = np.asarray(t1_s, dtype=float)
        a = np.clip(t0, self.rest_s, None)
        b = np.maximum(t1, a)
        half = 0.5 * (b - a)
        mid = 0.5 * (b + a)
        nodes = mid[:, None] + half[:, None] * _GL_NODES[None, :]  # (K, 8)
        rates = self._motion_rate(nodes - self.rest_s)  # (K, 8, 3)
        integral = half[:, None] * np.einsum("knj,n->kj", rates, _GL_WEIGHTS)
        return integral / (t1 - t0)[:, None]


@dataclass(frozen=True)
class ConstantRate(Trajectory):
    """Constant body rate `rate_rad_s` (rad/s, body frame) after the rest: q(t) = q0 ⊗ exp(ω·τ)."""

    rate_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.5)

    def _motion_quat(self, tau_s: np.ndarray) -> np.ndarray:
        return quat.exp_rotvec(np.asarray(tau_s, dtype=float)[..., None] * np.asarray(self.rate_rad_s))

    def _motion_rate(self, tau_s: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.rate_rad_s, dtype=float), np.shape(tau_s) + (3,)).copy()


@dataclass(frozen=True)
class SmoothMotion(Trajectory):
    """Multi-axis motion: q(t) = q0 ⊗ Exp(φ(τ)) with a sum of sines on the rotation vector,

    φ(τ) = Σ_i A_i·(sin(2π f_i τ + p_i) − sin p_i), per axis (A_i rad, f_i Hz, p_i rad: (n, 3) arrays),
    so φ(0) = 0 (continuous with the rest). Body rate in closed form: ω = J_r(φ)·φ̇.
    `translation_amplitude_m` / `translation_freq_hz` add a sinusoidal translation x_j(τ) =
    B_j·sin(2π g_j τ) per world axis, which shows in the accelerometer (a = −(2π g_j)²·x_j).
    """

    amplitude_rad: tuple[tuple[float, float, float], ...] = ((0.6, 0.4, 1.2), (0.2, 0.3, 0.25))
    freq_hz: tuple[tuple[float, float, float], ...] = ((0.11, 0.17, 0.07), (0.53, 0.71, 0.43))
    phase_rad: tuple[tuple[float, float, float], ...] = ((0.0, 1.0, 2.0), (0.5, 1.5, 2.5))
    translation_amplitude_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    translation_freq_hz: tuple[float, float, float] = (0.2, 0.3, 0.4)

    def _params(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.asarray(self.amplitude_rad, float),
            2.0 * np.pi * np.asarray(self.freq_hz, float),
            np.asarray(self.phase_rad, float),
        )

    def rotvec(self, tau_s: np.ndarray) -> np.ndarray:
        """φ(τ), (K,) → (K, 3) rad."""
        amp, w, ph = self._params()
        tau = np.asarray(tau_s, dtype=float)[..., None, None]
        return np.sum(amp * (np.sin(w * tau + ph) - np.sin(ph)), axis=-2)

    def rotvec_rate(self, tau_s: np.ndarray) -> np.ndarray:
        """φ̇(τ), (K,) → (K, 3) rad/s."""
        amp, w, ph = self._params()
        tau = np.asarray(tau_s, dtype=float)[..., None, None]
        return np.sum(amp * w * np.cos(w * tau + ph), axis=-2)

    def _motion_quat(self, tau_s: np.ndarray) -> np.ndarray:
        return quat.exp_rotvec(self.rotvec(tau_s))

    def _motion_rate(self, tau_s: np.ndarray) -> np.ndarray:
        jr = right_jacobian(self.rotvec(tau_s))
        return np.einsum("...ij,...j->...i", jr, self.rotvec_rate(tau_s))

    def _motion_accel(self, tau_s: np.ndarray) -> np.ndarray:
        b = np.asarray(self.translation_amplitude_m, float)
        w = 2.0 * np.pi * np.asarray(self.translation_freq_hz, float)
        tau = np.asarray(tau_s, dtype=float)[..., None]
        return -(w**2) * b * np.sin(w * tau)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        b = np.asarray(self.translation_amplitude_m, float)
        w = 2.0 * np.pi * np.asarray(self.translation_freq_hz, float)
        tau = np.maximum(np.asarray(t_s, dtype=float) - self.rest_s, 0.0)[..., None]
        return b * np.sin(w * tau)


def imu_times_ns(duration_s: float, rate_hz: float, t0_ns: int = DEFAULT_T0_NS, extra: int = 0) -> np.ndarray:
    """t_k = t0_ns + round(k·1e9/rate_hz), k = 0 … floor(duration_s·rate_hz) + extra, int64."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ConfigError(f"simulate: rate_hz must be a positive number, got {rate_hz}")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ConfigError(f"simulate: duration_s must be a positive number, got {duration_s}")
    count = math.floor(duration_s * rate_hz + 1e-9) + 1 + extra
    k = np.arange(count, dtype=np.int64)
    return np.int64(t0_ns) + np.round(k * (1e9 / rate_hz)).astype(np.int64)


def _renormalize_fixpoint(q: np.ndarray) -> np.ndarray:
    """Unit quaternions whose float64 norm is exactly 1.0, so that q / ‖q‖ (what the EuRoC reader does)
    changes nothing, bit for bit, and a written-and-reread ground truth is identical.

    Rows where plain renormalisation oscillates get their largest component nudged by a few ulps.
    """
    q = q / np.linalg.norm(q, axis=1)[:, None]
    for _ in range(4):
        bad = np.nonzero(np.linalg.norm(q, axis=1) != 1.0)[0]
        if bad.size == 0:
            return q
        q[bad] = q[bad] / np.linalg.norm(q[bad], axis=1)[:, None]
    for i in np.nonzero(np.linalg.norm(q, axis=1) != 1.0)[0]:
        j = int(np.argmax(np.abs(q[i])))
        base = q[i, j]
        for steps in (1, -1, 2, -2, 3, -3, 4, -4):
            cand = base
            toward = np.inf if steps > 0 else -np.inf
            for _ in range(abs(steps)):
                cand = np.nextafter(cand, toward)
            q[i, j] = cand
            if np.linalg.norm(q[i : i + 1], axis=1)[0] == 1.0:  # the reader's (axis=1) formula
                break
        else:
            q[i, j] = base  # left as is: at most 1 ulp from unit
    return q


def simulate(
    trajectory: Trajectory,
    duration_s: float,
    rate_hz: float = 200.0,
    gyro_bias_rad_s: tuple[float, float, float] = DEFAULT_GYRO_BIAS_RAD_S,
    noise_density: float = ADIS16448_GYRO_NOISE_DENSITY,
    seed: int = 0,
    gravity: float = 9.81,
    accel_noise_density: float = ADIS16448_ACCEL_NOISE_DENSITY,
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0),
    t0_ns: int = DEFAULT_T0_NS,
    name: str = "simulated",
) -> Sequence:
    """Sample `trajectory` into a Sequence (see the module docstring for the conventions).

    duration_s: span from the first to the last sample (s). rate_hz: IMU rate. gyro_bias_rad_s: constant
    bias (measured = true + b). noise_density: gyro white noise (rad/s/√Hz), σ = density·√rate_hz.
    gravity: m/s², along world +z in the specific force. Set the densities to 0 for noise-free data.
    """
    for label, value in (("noise_density", noise_density), ("accel_noise_density", accel_noise_density)):
        if not (value >= 0 and math.isfinite(value)):
            raise ConfigError(f"simulate: {label} must be a non-negative number, got {value}")
    t_ext = imu_times_ns(duration_s, rate_hz, t0_ns, extra=1)  # one extra instant closes the last interval
    t_ns = t_ext[:-1]
    # ns → s relative to the first sample: exact int64 subtraction, then a correctly rounded / 1e9
    # (so that e.g. 700_000_000 ns is exactly the double nearest 0.7 s, like a rest_s=0.7)
    t_s = (t_ext - t_ext[0]) / 1e9
    rng = np.random.default_rng(seed)
    k = len(t_ns)

    q_true = _renormalize_fixpoint(quat.make_continuous(trajectory.quat_wxyz(t_s[:-1])))
    sigma_g = noise_density * math.sqrt(rate_hz)
    gyro = (
        trajectory.mean_body_rate_rad_s(t_s[:-1], t_s[1:])
        + np.asarray(gyro_bias_rad_s, dtype=float)
        + sigma_g * rng.standard_normal((k, 3))
    )
    f_world = trajectory.accel_world_m_s2(t_s[:-1]) + gravity * UP
    f_body = quat.rotate(quat.conjugate(q_true), f_world)  # R^T · f_world
    sigma_a = accel_noise_density * math.sqrt(rate_hz)
    accel = f_body + np.asarray(accel_bias_m_s2, dtype=float) + sigma_a * rng.standard_normal((k, 3))

    imu = ImuData(t_ns=t_ns, gyro_rad_s=gyro, accel_m_s2=accel)
    gt = GroundTruth(t_ns=t_ns.copy(), quat_wxyz=q_true, position_m=trajectory.position_m(t_s[:-1]))
    return Sequence(name=name, imu=imu, groundtruth=gt, warnings=[])


def _fmt(values: list[float]) -> str:
    return ",".join(repr(float(v)) for v in values)


def write_asl(
    sequence: Sequence,
    folder: str | os.PathLike,
    *,
    gyro_bias_rad_s: tuple[float, float, float] | None = None,
    noise_density: float = ADIS16448_GYRO_NOISE_DENSITY,
) -> Path:
    """Write `folder/mav0/imu0/data.csv`, `.../imu0/sensor.yaml` and
    `folder/mav0/state_groundtruth_estimate0/data.csv` in the EuRoC ASL layout.

    Headers as in the original files; floats written with repr (full float64 precision) so that
    `load_sequence(folder)` gives back identical arrays. Ground truth has the 17 EuRoC columns;
    velocity is written as 0 and the bias columns as `gyro_bias_rad_s` (0 when not given) and 0.
    `rate_hz` in sensor.yaml is the median IMU rate. Returns the folder.
    """
    root = Path(folder)
    imu_dir = root / "mav0" / "imu0"
    gt_dir = root / "mav0" / "state_groundtruth_estimate0"
    imu_dir.mkdir(parents=True, exist_ok=True)
    gt_dir.mkdir(parents=True, exist_ok=True)
    imu = sequence.imu
    with (imu_dir / "data.csv").open("w", encoding="utf-8", newline="\n") as fh:
        fh.write(IMU_HEADER + "\n")
        for t, g, a in zip(imu.t_ns.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()):
            fh.write(f"{t},{_fmt(g)},{_fmt(a)}\n")
    gt = sequence.groundtruth
    bias = _fmt(list(gyro_bias_rad_s) if gyro_bias_rad_s is not None else [0.0, 0.0, 0.0])
    tail = f"0.0,0.0,0.0,{bias},0.0,0.0,0.0"
    with (gt_dir / "data.csv").open("w", encoding="utf-8", newline="\n") as fh:
        fh.write(GT_HEADER + "\n")
        for t, p, q in zip(gt.t_ns.tolist(), gt.position_m.tolist(), gt.quat_wxyz.tolist()):
            fh.write(f"{t},{_fmt(p)},{_fmt(q)},{tail}\n")
    # ns → s: × 1e-9; the rate is the inverse of the median interval
    rate_hz = 1.0 / (float(np.median(np.diff(imu.t_ns))) * 1e-9) if len(imu) > 1 else 0.0
    (imu_dir / "sensor.yaml").write_text(
        "#Default imu sensor yaml file\n"
        "sensor_type: imu\n"
        "comment: simulated IMU (ADIS16448 noise model), service.core.simulate\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        "T_BS:\n"
        "  cols: 4\n"
        "  rows: 4\n"
        "  data: [1.0, 0.0, 0.0, 0.0,\n"
        "         0.0, 1.0, 0.0, 0.0,\n"
        "         0.0, 0.0, 1.0, 0.0,\n"
        "         0.0, 0.0, 0.0, 1.0]\n"
        f"rate_hz: {rate_hz:g}\n"
        "\n"
        "# inertial sensor noise model parameters (static)\n"
        f'gyroscope_noise_density: {noise_density:.4e}     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )\n'
        f"gyroscope_random_walk: {ADIS16448_GYRO_RANDOM_WALK:.4e}       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )\n"
        f'accelerometer_noise_density: {ADIS16448_ACCEL_NOISE_DENSITY:.4e}  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )\n'
        f"accelerometer_random_walk: {ADIS16448_ACCEL_RANDOM_WALK:.4e}    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )\n",
        encoding="utf-8",
    )
    return root


def main(argv: list[str] | None = None) -> int:
    """`python -m service.core.simulate OUT_FOLDER`: 20 s of SmoothMotion (2 s rest) at 200 Hz."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m service.core.simulate OUT_FOLDER", file=sys.stderr)
        return 2
    seq = simulate(SmoothMotion(rest_s=2.0), 20.0, 200.0)
    out = write_asl(seq, args[0], gyro_bias_rad_s=DEFAULT_GYRO_BIAS_RAD_S)
    print(f"wrote {len(seq.imu)} samples to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
