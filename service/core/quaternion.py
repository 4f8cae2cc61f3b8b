"""Quaternion maths, vectorised over leading axes. Pure numpy, no I/O.

Convention (stated once, used everywhere in the project):
- A quaternion is an array `[..., 4]` ordered `[w, x, y, z]` (scalar first), named `quat_wxyz`.
- The product is Hamilton's: `i*j = k`.
- A quaternion `q` maps body (sensor) coordinates to world coordinates, `v_world = q ⊗ v_body ⊗ q*`,
  like EuRoC's `q_RS` (sensor S to reference R).
- The gyroscope measures the body rate in the body frame, so the kinematics are
  `q(t+Δt) = q(t) ⊗ exp(ω·Δt)` (the paper's eq. 3), with `exp` of a rotation vector below.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q, shapes broadcast `[..., 4]`."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate `[w, -x, -y, -z]` (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def norm(q: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis, shape `[...]`."""
    return np.linalg.norm(np.asarray(q, dtype=float), axis=-1)


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s). Raises ValueError on a (near) zero norm: there is no direction to keep."""
    q = np.asarray(q, dtype=float)
    n = norm(q)
    if np.any(~np.isfinite(n)) or np.any(n < _EPS):
        raise ValueError("cannot normalise a quaternion with zero or non-finite norm")
    return q / n[..., None]


def exp_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternion of a rotation vector (axis·angle, rad), shape `[..., 3]` → `[..., 4]`.

    exp(φ) = [cos(|φ|/2), sin(|φ|/2)·φ/|φ|]; for small |φ| the Taylor series keeps full precision.
    """
    v = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    half = 0.5 * angle
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    # sin(h)/angle = 0.5*sinc; Taylor: 0.5 - angle^2/48 (+ angle^4/3840)
    k = np.where(small, 0.5 - angle**2 / 48.0 + angle**4 / 3840.0, np.sin(half) / safe)
    w = np.cos(half)
    return np.concatenate([w[..., None], v * k[..., None]], axis=-1)


def log_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, `[..., 4]` → `[..., 3]`, angle in [0, π].

    q and −q give the same rotation vector (the shorter way round is taken).
    """
    q = np.asarray(q, dtype=float)
    q = np.where((q[..., :1] < 0), -q, q)
    w = np.clip(q[..., 0], -1.0, 1.0)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    k = np.where(small, 2.0 / np.where(w == 0, 1.0, w), angle / np.where(small, 1.0, s))
    return xyz * k[..., None]


def make_continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 so that consecutive quaternions never jump between q and −q.

    The first quaternion keeps its sign; each next one is negated when <q[k], q[k−1]> < 0.
    """
    q = np.array(q, dtype=float, copy=True)
    if len(q) < 2:
        return q
    dots = np.einsum("...i,...i->...", q[1:], q[:-1])
    flips = np.cumsum(dots < 0, axis=0) % 2  # parity of flips so far
    sign = np.concatenate([np.ones((1,) + flips.shape[1:]), 1.0 - 2.0 * flips], axis=0)
    return q * sign[..., None]


def slerp(q0: np.ndarray, q1: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, element-wise, tau in [0, 1].

    Takes the short arc (q1 is negated where <q0, q1> < 0). Near-identical pairs fall back to
    normalised linear interpolation.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    tau = np.asarray(tau, dtype=float)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    close = dot > 1.0 - 1e-10
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.where(close, 1.0, np.sin(theta))
    a = np.where(close, 1.0 - tau, np.sin((1.0 - tau) * theta) / sin_t)
    b = np.where(close, tau, np.sin(tau * theta) / sin_t)
    return normalize(a * q0 + b * q1)


def interpolate(t_src: np.ndarray, q_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Slerp a quaternion track `q_src` at increasing times `t_src` onto `t_query`.

    Times in any consistent unit (int ns are fine). Queries must lie within [t_src[0], t_src[-1]];
    the caller crops first (see `service.core.alignment`).
    """
    t_src = np.asarray(t_src)
    t_query = np.asarray(t_query)
    if t_query.size and (t_query[0] < t_src[0] or t_query[-1] > t_src[-1]):
        raise ValueError("interpolation queries outside the source time span")
    idx = np.searchsorted(t_src, t_query, side="right") - 1
    idx = np.clip(idx, 0, len(t_src) - 2)
    t0 = t_src[idx]
    t1 = t_src[idx + 1]
    # exact int64 arithmetic before the float division keeps ns resolution
    tau = (t_query - t0).astype(float) / (t1 - t0).astype(float)
    return slerp(q_src[idx], q_src[idx + 1], np.clip(tau, 0.0, 1.0))


def distance_deg(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """θ_D = 2·arccos(|<p, q>|) in degrees (the paper's eqs. 10–11), for unit quaternions.

    Sign-blind: p and −p are the same rotation. Inputs are normalised first so that rounding
    (|<p,q>| slightly above 1) cannot produce NaN.
    """
    p = normalize(p)
    q = normalize(q)
    d = np.abs(np.sum(p * q, axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors `v` `[..., 3]` by unit quaternions `q` (body → world): q ⊗ [0, v] ⊗ q*."""
    v = np.asarray(v, dtype=float)
    vq = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)
    return multiply(multiply(q, vq), conjugate(q))[..., 1:]


def integrate_gyro(q0_wxyz: np.ndarray, gyro_rad_s: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Exact strapdown integration (eq. 3): q_{k+1} = q_k ⊗ exp(ω_k·Δt_k).

    q0_wxyz: (4,) orientation at sample 0. gyro_rad_s: (K, 3) body rate used over each step.
    dt_s: (K,) step lengths in seconds. Returns (K+1, 4), row 0 = q0 (normalised).
    The rate held over the step k → k+1 is the caller's choice (see `service.core.integrators`).
    """
    dq = exp_rotvec(np.asarray(gyro_rad_s, dtype=float) * np.asarray(dt_s, dtype=float)[:, None])
    out = np.empty((len(dq) + 1, 4))
    q = normalize(np.asarray(q0_wxyz, dtype=float))
    out[0] = q
    # sequential by nature; a plain loop over 30k samples is ~50 ms with scalar maths
    w, x, y, z = q
    for k in range(len(dq)):
        a, b, c, d = dq[k]
        w, x, y, z = (
            w * a - x * b - y * c - z * d,
            w * b + x * a + y * d - z * c,
            w * c - x * d + y * a + z * b,
            w * d + x * c - y * b + z * a,
        )
        n = (w * w + x * x + y * y + z * z) ** 0.5
        w, x, y, z = w / n, x / n, y / n, z / n
        out[k + 1] = (w, x, y, z)
    return out


def rate_from_quaternions(q_wxyz: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Body rate (rad/s) that carries q[k] to q[k+1] over dt[k]: log(q_k* ⊗ q_{k+1}) / Δt_k. (K, 3)."""
    rel = multiply(conjugate(q_wxyz[:-1]), q_wxyz[1:])
    return log_rotvec(rel) / np.asarray(dt_s, dtype=float)[:, None]
