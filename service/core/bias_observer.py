"""A gyro-bias observer for a recording or a stream with nothing measured (the `none` protocol): the bias of
each sample estimated from the IMU's own signals, started from what the model knows of its IMU.

An error-state Kalman filter of six states, the attitude error and the gyro bias (measured = true + b),
run in front of a library filter (`library_filters.VqfStreamer`, which then integrates ω − b_k; not with a
learned gyro matrix or offset, which the observer would learn into b a second time: refused):

    propagate (sample k ≥ 1, its rate over t_k−1 → t_k):  q ← q ⊗ exp((ω_k − b)·Δt),
                                                          P ← F P Fᵀ + diag(σ_g² Δt, σ_g² Δt, σ_g² Δt, 0, 0, 0)
    update, when |‖a_k‖ − 9.81| < 2 m/s²:                 z = a_k/‖a_k‖ − u(q), u(q) = Rᵀ e_z the world's
                                                          up in the body, H = [⌊u⌋×  0], R = σ_a² I

The bias is a constant state (no random walk), so the observer converges and then holds. The
accelerometer sees a bias only through the tilt it causes: the components perpendicular to the up are
learned within tens of seconds (EuRoC: under 1 mrad/s after 30 s), the component along the up only while
the body tilts, and hardly at all on a vehicle that stays level. The prior says how far each may move:
`prior_cov_rad2_s2` (3 × 3), learned from the IMU's recordings (`prior_from_recordings`: their spread of
whole-recording biases, a floor, and no freedom along the body's mean up, where the accelerometer cannot
tell a bias from a turn). The prior's mean is the bias the streamer is given (a model's learned constant
under `none`).

The attitude the observer carries is its own (the library filter's output is what is emitted); it starts
from the stream's initial state, as the filter does. Pure numpy + numba: the per-sample loop is compiled
(`cache=True`), and a frame of a session and a whole recording run the same loop, so a stream equals its
offline run to the bit in any chunking (tests/test_bias_observer.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from service.core import jit
from service.core.types import finite_numbers
from service.errors import ConfigError

# The gains that configure the observer inside a VQF card's gains (the others go to the library).
OBSERVER_GAINS = ("bias_observer_sigma_accel", "bias_observer_prior_cov_rad2_s2")

GRAVITY_M_S2 = 9.81
GATE_M_S2 = 2.0  # the accelerometer is an up measurement only within this of gravity
GYRO_NOISE_RAD_S = 2e-3  # the attitude error's growth per √s
FROZEN_VAR_RAD2_S2 = 1e-14  # the prior variance along a frozen axis (0.1 µrad/s)


@dataclass(frozen=True)
class ObserverParams:
    """σ_a (the up measurement's standard deviation, a unit vector's) and the bias prior's covariance (3, 3)."""

    sigma_accel: float
    prior_cov_rad2_s2: np.ndarray

    @classmethod
    def split(cls, gains: Mapping[str, object]) -> tuple[ObserverParams | None, dict]:
        """(the observer among `gains` or None when they name none, the other gains). ConfigError on a bad value."""
        rest = {k: v for k, v in gains.items() if k not in OBSERVER_GAINS}
        given = [k for k in OBSERVER_GAINS if gains.get(k) is not None]
        if not given:
            return None, rest
        if len(given) < len(OBSERVER_GAINS):
            missing = [k for k in OBSERVER_GAINS if k not in given]
            raise ConfigError(f"the bias observer needs both {' and '.join(OBSERVER_GAINS)}; missing {missing}")
        sig = finite_numbers(gains["bias_observer_sigma_accel"], 1)
        if sig is None or not sig[0] > 0:
            raise ConfigError(f"gain bias_observer_sigma_accel must be one finite number > 0, got "
                              f"{gains['bias_observer_sigma_accel']!r}")
        cov = finite_numbers(gains["bias_observer_prior_cov_rad2_s2"], 9)
        if cov is None:
            raise ConfigError("gain bias_observer_prior_cov_rad2_s2 must be 9 finite numbers (a 3 × 3 matrix, "
                              f"row by row), got {gains['bias_observer_prior_cov_rad2_s2']!r}")
        cov = cov.reshape(3, 3)
        if not np.allclose(cov, cov.T, rtol=0, atol=1e-18) or np.linalg.eigvalsh(cov).min() < -1e-18:
            raise ConfigError("gain bias_observer_prior_cov_rad2_s2 must be symmetric and positive semi-definite, "
                              f"got {cov.tolist()}")
        return cls(float(sig[0]), cov), rest

    def gains(self) -> dict:
        """The card's gains for these parameters (plain lists and numbers)."""
        return {"bias_observer_sigma_accel": self.sigma_accel,
                "bias_observer_prior_cov_rad2_s2": [float(v) for v in self.prior_cov_rad2_s2.reshape(9)]}


def prior_from_recordings(biases_rad_s: Sequence[np.ndarray], up_body: np.ndarray | None,
                          floor_rad_s: float = 3e-4) -> np.ndarray:
    """The bias prior's covariance (3, 3) learned from recordings of one IMU: the covariance of their
    whole-recording biases (zero for fewer than two) plus floor² on the diagonal, with no freedom along
    `up_body` (the unit mean of the accelerometer in the body frame over those recordings: on a vehicle
    that stays near level the bias along it is not observable, and the observer would turn the heading
    with it), or along no axis when `up_body` is None (a handheld device that turns every way)."""
    b = np.asarray(biases_rad_s, dtype=float).reshape(-1, 3)
    cov = (np.cov(b.T) if len(b) > 1 else np.zeros((3, 3))) + np.eye(3) * floor_rad_s**2
    if up_body is None:
        return cov
    u = np.asarray(up_body, dtype=float).reshape(3)
    u = u / np.linalg.norm(u)
    proj = np.eye(3) - np.outer(u, u)
    out = proj @ cov @ proj + FROZEN_VAR_RAD2_S2 * np.outer(u, u)
    return (out + out.T) / 2


class BiasObserver:
    """The observer's state for one stream: q (4,) its attitude, b (3,) the bias, p (6, 6) the covariance;
    `step` takes a chunk of samples and returns the bias of each (after its own update)."""

    def __init__(self, params: ObserverParams, q0_wxyz: np.ndarray, bias_rad_s: np.ndarray):
        self.params = params
        self._q = np.asarray(q0_wxyz, dtype=float).reshape(4).copy()
        self._b = np.asarray(bias_rad_s, dtype=float).reshape(3).copy()
        self._p = np.zeros((6, 6))
        self._p[:3, :3] = np.eye(3) * 1e-4
        self._p[3:, 3:] = params.prior_cov_rad2_s2
        self._last_t_ns = 0
        self._started = False  # no sample yet (any int64 time is a valid time, so not a sentinel)

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._b.copy()

    def set_bias(self, bias_rad_s: np.ndarray) -> None:
        """A bias measured or given later (a session's calibration): the state's bias, its covariance kept."""
        self._b = np.asarray(bias_rad_s, dtype=float).reshape(3).copy()

    def step(self, t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> np.ndarray:
        """The bias (K, 3) at each of the chunk's samples (validated by the caller: increasing times)."""
        return self.step_with_attitude(t_ns, gyro_rad_s, accel_m_s2)[0]

    def step_with_attitude(self, t_ns: np.ndarray, gyro_rad_s: np.ndarray,
                           accel_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the bias (K, 3), the observer's own attitude (K, 4) wxyz) at each of the chunk's samples."""
        out = np.empty((len(t_ns), 3))
        out_q = np.empty((len(t_ns), 4))
        last = np.array([self._last_t_ns, int(self._started)], dtype=np.int64)
        _steps()(np.ascontiguousarray(t_ns, dtype=np.int64), np.ascontiguousarray(gyro_rad_s, dtype=float),
                 np.ascontiguousarray(accel_m_s2, dtype=float), self._q, self._b, self._p, last,
                 float(self.params.sigma_accel), out, out_q)
        self._last_t_ns, self._started = int(last[0]), bool(last[1])
        return out, out_q


def _steps():
    """The compiled loop (numba imported on first use)."""
    return _LOOP.get()


def _steps_python(t_ns, gyro, acc, q, b, p, last, sigma_accel, out, out_q):  # pragma: no cover - compiled
    """last = [the previous sample's t_ns, 1 once a sample was seen]."""
    r = np.eye(3) * sigma_accel * sigma_accel
    for i in range(t_ns.shape[0]):
        if last[1] == 1:
            dt = (t_ns[i] - last[0]) * 1e-9
            wx, wy, wz = gyro[i, 0] - b[0], gyro[i, 1] - b[1], gyro[i, 2] - b[2]
            _turn_into(q, wx * dt, wy * dt, wz * dt)
            f = np.eye(6)
            f[0, 1], f[0, 2], f[1, 0], f[1, 2], f[2, 0], f[2, 1] = wz * dt, -wy * dt, -wz * dt, wx * dt, wy * dt, -wx * dt
            for k in range(3):
                f[k, 3 + k] = -dt
            p[:, :] = f @ p @ f.T
            for k in range(3):
                p[k, k] += GYRO_NOISE_RAD_S * GYRO_NOISE_RAD_S * dt
            a0, a1, a2 = acc[i, 0], acc[i, 1], acc[i, 2]
            an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if abs(an - GRAVITY_M_S2) < GATE_M_S2:
                u0 = 2 * (q[1] * q[3] - q[0] * q[2])
                u1 = 2 * (q[2] * q[3] + q[0] * q[1])
                u2 = 1 - 2 * (q[1] * q[1] + q[2] * q[2])
                h = np.zeros((3, 6))
                h[0, 1], h[0, 2], h[1, 0], h[1, 2], h[2, 0], h[2, 1] = -u2, u1, u2, -u0, -u1, u0
                s_mat = h @ p @ h.T + r
                k_gain = p @ h.T @ np.linalg.inv(s_mat)
                z = np.array([a0 / an - u0, a1 / an - u1, a2 / an - u2])
                dxs = k_gain @ z
                _turn_into(q, dxs[0], dxs[1], dxs[2])
                for k in range(3):
                    b[k] += dxs[3 + k]
                ikh = np.eye(6) - k_gain @ h
                p[:, :] = ikh @ p @ ikh.T + k_gain @ r @ k_gain.T
        last[0] = t_ns[i]
        last[1] = 1
        out[i, 0], out[i, 1], out[i, 2] = b[0], b[1], b[2]
        out_q[i, 0], out_q[i, 1], out_q[i, 2], out_q[i, 3] = q[0], q[1], q[2], q[3]


def _turn_into(q, vx, vy, vz):  # pragma: no cover - compiled
    """q ← normalize(q ⊗ exp(v)), in place, v the rotation vector (vx, vy, vz) in the body frame."""
    th = math.sqrt(vx * vx + vy * vy + vz * vz)
    if th < 1e-12:
        dw, dx, dy, dz = 1.0, vx / 2, vy / 2, vz / 2
    else:
        s = math.sin(th / 2) / th
        dw, dx, dy, dz = math.cos(th / 2), vx * s, vy * s, vz * s
    w = q[0] * dw - q[1] * dx - q[2] * dy - q[3] * dz
    x = q[0] * dx + q[1] * dw + q[2] * dz - q[3] * dy
    y = q[0] * dy - q[1] * dz + q[2] * dw + q[3] * dx
    z = q[0] * dz + q[1] * dy - q[2] * dx + q[3] * dw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


_LOOP = jit.Lazy(_steps_python, deps=(jit.Lazy(_turn_into),))  # the loop calls `_turn_into`: its dispatcher first
