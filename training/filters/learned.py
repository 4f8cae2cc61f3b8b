"""The learned filter: `sins-tilt`'s recursion with parameters learned for one IMU through whole rollouts.

    ω_k = M·(gyro_k − b) + k·g(|a_lp,k|)·(â_k × v̂_k),   q_{k+1} = q_k ⊗ exp(ω_k·Δt_k)
    â_k = unit(R_a·a_lp,k),   v̂_k = R(q_k)ᵀ·u,   g(|a|) = exp(−((|a| − 9.81)/σ)²)

`a_lp` the first-order low-pass of the accelerometer (τ, as `TiltCorrectedIntegrator`), u the world up
measured over the calibration segment with R_a applied (`segment.world_up_from_segment`). Learned, on
the user's recordings only:

- M = I + E, a 3×3 gyro matrix: this IMU's scale factors and axis misalignment (E ~ 1e-3: a 0.1 %
  scale error is 0.36° per turn, which no filter without a magnetometer can see in heading);
- R_a, the accelerometer's alignment against the gyro frame (a rotation vector, ~1e-2 rad);
- k (rad/s) and σ (m/s²), the accelerometer trust and its gate on the specific force's magnitude.

How: every recording is rolled out whole, from its first ground-truth state with the protocol's
bias, through the same recursion the service runs (so the filter is trained on the states its own
errors lead to, over minutes, not on teacher-forced one-step increments), and the parameters descend
the mean angle to the ground truth over every 10th sample: Levenberg–Marquardt, reweighted so that
the sum of squares follows the mean angle, with forward-difference Jacobians whose columns are
rolled out together with every recording at once (`rollout_errors`: numpy, P parameter sets × B
recordings per step).

Why a recursion with a dozen parameters and not a network (measured, docs/methods.md "The learned estimator"): the
LSTM variants were 3–5× worse than calibrated integration on EuRoC, and the tilt variant's network
correction came out zero; what the data hold that a fixed filter lacks is this IMU's gyro matrix and
accelerometer alignment, and those a network must otherwise learn implicitly from windows that never
see a wrong state. The result runs as `sins-tilt` with `gyro_matrix` and `accel_rotvec_rad` gains
(`service.core.integrators.TiltParams`): the same streamer online and offline, a few µs per sample.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from service.core import catalogue
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.core.segment import Calibration, Protocol, calibrate, calibration_segment
from service.core.types import NS_TO_S

GRAVITY_M_S2 = 9.81
TAU_S = 0.05  # accelerometer low-pass (the tilt variant's 11-sample window mean at 200 Hz is ~ the same)
E_SCALE = 1e-3  # the optimiser's units: E in 1e-3, R_a in 1e-2 rad, k and σ through their logs
RV_SCALE = 1e-2


@dataclass(frozen=True)
class LearnedParams:
    """What the learned filter learned. gyro_matrix: M (3, 3); accel_rotvec_rad: R_a (3,); gain_rad_s: k;
    gate_sigma_m_s2: σ (inf: no gate); tau_s: the low-pass (fixed, not learned); rest_bias_offset_rad_s:
    Δb, added to a bias measured at rest (the card's `training.rest_bias_offset_rad_s`, not a gain)."""

    gyro_matrix: np.ndarray
    accel_rotvec_rad: np.ndarray
    gain_rad_s: float
    gate_sigma_m_s2: float
    tau_s: float = TAU_S
    rest_bias_offset_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def initial(gain_rad_s: float = 0.1, gate_sigma_m_s2: float = 1.0) -> LearnedParams:
        return LearnedParams(np.eye(3), np.zeros(3), gain_rad_s, gate_sigma_m_s2)

    def gains(self) -> dict:
        """The `sins-tilt` gains (`TiltParams` fields) that run this filter."""
        return {"gain_rad_s": float(self.gain_rad_s), "tau_s": float(self.tau_s),
                "gate_sigma_m_s2": float(self.gate_sigma_m_s2),
                "gyro_matrix": [float(v) for v in np.asarray(self.gyro_matrix).reshape(9)],
                "accel_rotvec_rad": [float(v) for v in self.accel_rotvec_rad]}

    def describe(self) -> str:
        e = (np.asarray(self.gyro_matrix) - np.eye(3)) * 1e3
        return (f"k {self.gain_rad_s:.4f} rad/s, σ {self.gate_sigma_m_s2:.3f} m/s², "
                f"R_a {math.degrees(float(np.linalg.norm(self.accel_rotvec_rad))):.3f}°, "
                f"E (1e-3) diag {np.round(np.diag(e), 3).tolist()} |E| {np.linalg.norm(e):.3f}, "
                f"Δb {np.round(np.asarray(self.rest_bias_offset_rad_s) * 1e3, 3).tolist()} mrad/s")


# ----------------------------------------------------------------------------------------------
# What a recording gives the rollout (numpy, once)
# ----------------------------------------------------------------------------------------------


@dataclass
class Rollout:
    """One recording prepared: the rates about the calibration segment's mean gyro, that segment's mean
    true rate, Δt, the low-passed accelerometer (as the streamer computes it: a_lp,k through sample k), the
    ground truth, the segment's samples for the up.

    Why the rates are kept centred: the filter integrates M·(gyro − b), and the bias a ground-truth segment
    gives a filter with matrix M is b_M = ḡ − M⁻¹·ω̄ (ḡ, ω̄ the segment's mean measured and true rate;
    `segment.closed_form_bias` with `gyro_matrix`), so M·(gyro − b_M) = M·(gyro − ḡ) + ω̄ for any M. At a rest
    ω̄ = 0 and ḡ is the rest's bias."""

    name: str
    gyro_centered: np.ndarray  # (K, 3) rad/s, gyro − ḡ
    seg_true_rate: np.ndarray  # (3,) rad/s, ω̄
    dt_s: np.ndarray  # (K − 1,)
    acc_lp: np.ndarray  # (K, 3) m/s²
    quat_gt_wxyz: np.ndarray  # (K, 4)
    seg_accel: np.ndarray  # (S, 3) the calibration segment's raw accelerometer
    seg_quat_wxyz: np.ndarray  # (S, 4) its orientation (ground truth, or the rest's)
    rest: bool = False  # calibrated at a rest: the learned offset Δb applies


def lowpass(t_ns: np.ndarray, accel_m_s2: np.ndarray, tau_s: float) -> np.ndarray:
    """The first-order low-pass of `TiltCorrectedIntegrator`: a_lp,0 = a_0, a_lp ← a_lp + (1 − e^{−Δt/τ})(a − a_lp)."""
    dt_s = np.diff(t_ns).astype(float) * NS_TO_S  # ns → s
    alpha = 1.0 - np.exp(-dt_s / tau_s) if tau_s > 0 else np.ones_like(dt_s)
    out = np.empty_like(accel_m_s2, dtype=float)
    lx, ly, lz = (float(v) for v in accel_m_s2[0])
    out[0] = (lx, ly, lz)
    for i, (al, (ax, ay, az)) in enumerate(zip(alpha.tolist(), accel_m_s2[1:].tolist(), strict=True), 1):
        lx += al * (ax - lx)
        ly += al * (ay - ly)
        lz += al * (az - lz)
        out[i] = (lx, ly, lz)
    return out


def prepare(a: AlignedSequence, cal: Calibration, calib_seconds: float, tau_s: float = TAU_S) -> Rollout:
    """The rollout of `a` under calibration `cal` (its segment: the bias and the up)."""
    if cal.protocol is Protocol.GT:
        seg = calibration_segment(a, calib_seconds)
        seg_acc, seg_q = seg.accel_m_s2, seg.quat_gt_wxyz
        g_mean = np.mean(seg.gyro_rad_s[:-1], axis=0)
        w_mean = np.mean(quat.rate_from_quaternions(seg.quat_gt_wxyz, seg.dt_s), axis=0)
    else:
        imu = a.imu
        sel = (imu.t_ns >= cal.start_ns) & (imu.t_ns <= cal.stop_ns)
        seg_acc = imu.accel_m_s2[sel]
        seg_q = np.broadcast_to(cal.quat_rest_wxyz, (len(seg_acc), 4))
        g_mean, w_mean = np.asarray(cal.gyro_bias_rad_s, dtype=float), np.zeros(3)
    return Rollout(a.name, a.gyro_rad_s - g_mean, w_mean, a.dt_s, lowpass(a.t_ns, a.accel_m_s2, tau_s),
                   a.quat_gt_wxyz, np.asarray(seg_acc, dtype=float), np.asarray(seg_q, dtype=float),
                   cal.protocol is Protocol.REST)


# ----------------------------------------------------------------------------------------------
# The rollouts, many parameter sets × many recordings at once (numpy), and the fit
# ----------------------------------------------------------------------------------------------

OFFSET_SCALE = 1e-3  # Δb in mrad/s
PART_SLICES = {"gyro_matrix": slice(0, 9), "accel_rotvec_rad": slice(9, 12), "gain_rad_s": slice(12, 13),
               "gate_sigma_m_s2": slice(13, 14), "rest_bias_offset_rad_s": slice(14, 17)}
ALL_PARTS = frozenset(PART_SLICES)
# What the recipe learns: M stays I. Decided on validation (EuRoC training flights, leave one out, the first
# three folds): with M (and its prior) the held-out flights scored 0.804 / 0.958 / 0.347°, without it
# 0.738 / 0.691 / 0.356°.
RECIPE_PARTS = frozenset({"accel_rotvec_rad", "gain_rad_s", "gate_sigma_m_s2", "rest_bias_offset_rad_s"})


def to_vector(p: LearnedParams) -> np.ndarray:
    """The optimiser's 17 numbers: E in 1e-3, R_a in 1e-2 rad, log k, log σ, Δb in mrad/s."""
    sig = p.gate_sigma_m_s2 if math.isfinite(p.gate_sigma_m_s2) else 1e6
    return np.concatenate([((np.asarray(p.gyro_matrix) - np.eye(3)) / E_SCALE).reshape(9),
                           np.asarray(p.accel_rotvec_rad) / RV_SCALE, [math.log(p.gain_rad_s), math.log(sig)],
                           np.asarray(p.rest_bias_offset_rad_s) / OFFSET_SCALE])


def from_vector(x: np.ndarray, tau_s: float = TAU_S) -> LearnedParams:
    return LearnedParams(np.eye(3) + x[:9].reshape(3, 3) * E_SCALE, x[9:12] * RV_SCALE, float(math.exp(x[12])),
                         float(math.exp(x[13])), tau_s, x[14:17] * OFFSET_SCALE)


@dataclass
class _Batch:
    """Recordings padded to one length K (zero Δt past a recording's end: the state stays), for P × B rollouts."""

    gyro: np.ndarray  # (B, K, 3) centred rates
    w_mean: np.ndarray  # (B, 3)
    dt: np.ndarray  # (B, K)
    acc: np.ndarray  # (B, K, 3) low-passed accelerometer
    acc_norm: np.ndarray  # (B, K)
    q0: np.ndarray  # (B, 4)
    qgt: np.ndarray  # (B, K, 4)
    mask: np.ndarray  # (B, K) True on a recording's own samples
    seg_up: np.ndarray  # (B, 3, 3, 3): T[i, j, l] = mean_k R(q_k)[i, j]·a_k[l] over each calibration segment
    rest: np.ndarray  # (B,) 1.0 where the rollout was calibrated at a rest (Δb applies)


def _batch(rollouts: list[Rollout]) -> _Batch:
    k = max(len(r.quat_gt_wxyz) for r in rollouts)
    b = len(rollouts)
    gyro, acc, dt = np.zeros((b, k, 3)), np.tile([0.0, 0.0, GRAVITY_M_S2], (b, k, 1)), np.zeros((b, k))
    qgt, mask = np.tile([1.0, 0.0, 0.0, 0.0], (b, k, 1)), np.zeros((b, k), dtype=bool)
    for i, r in enumerate(rollouts):
        n = len(r.quat_gt_wxyz)
        gyro[i, :n], acc[i, :n], dt[i, : n - 1], qgt[i, :n], mask[i, :n] = (
            r.gyro_centered, r.acc_lp, r.dt_s, r.quat_gt_wxyz, True)
    return _Batch(gyro, np.stack([r.seg_true_rate for r in rollouts]), dt, acc, np.linalg.norm(acc, axis=-1),
                  qgt[:, 0].copy(), qgt, mask, np.stack([_segment_up_tensor(r) for r in rollouts]),
                  np.array([1.0 if r.rest else 0.0 for r in rollouts]))


def _segment_up_tensor(r: Rollout) -> np.ndarray:
    """T with mean_k R(q_k)·R_a·a_k = Σ_jl T[:, j, l]·R_a[j, l]: the segment's world up for any R_a, once."""
    mats = Rotation.from_quat(r.seg_quat_wxyz, scalar_first=True).as_matrix()  # (S, 3, 3)
    return np.einsum("kij,kl->ijl", mats, r.seg_accel) / len(r.seg_accel)


def rollout_errors(xs: np.ndarray, b: _Batch, stride: int) -> np.ndarray:
    """The rotation-vector error (rad, body frame: log(q_gtᵀ ⊗ q)) of P parameter sets `xs` (P, 17) on every
    recording of `b`, every `stride`-th sample: (P, B, K // stride, 3), all P × B filters advancing together.

    A mirror of the reference sins-tilt recursion (`service.core.integrators.TiltCorrectedIntegrator`, its
    loop `service.core.tilt_kernel.steps_python`), vectorised over parameter sets and recordings: pinned to
    it to rounding, every learned part away from its identity and under both calibration protocols, by
    tests/test_tilt_reference.py (`test_the_learned_filters_rollout_is_the_reference_recursion`)."""
    p_n = len(xs)
    mats = np.eye(3) + xs[:, :9].reshape(p_n, 3, 3) * E_SCALE
    ras = Rotation.from_rotvec(xs[:, 9:12] * RV_SCALE).as_matrix()  # (P, 3, 3)
    k_gain, sigma = np.exp(xs[:, 12]), np.exp(xs[:, 13])
    world = np.einsum("bijl,pjl->pbi", b.seg_up, ras)  # the world up each R_a gives (segment_up_tensor)
    ups = world / np.linalg.norm(world, axis=-1, keepdims=True)
    om_g = np.einsum("pij,bkj->pbki", mats, b.gyro) + b.w_mean[None, :, None, :]  # M·(g − b_M), (P, B, K, 3)
    if b.rest.any():  # at a rest the bias is b + Δb: M·(g − ḡ − Δb)
        mdb = np.einsum("pij,pj->pi", mats, xs[:, 14:17] * OFFSET_SCALE)  # (P, 3)
        om_g -= (b.rest[None, :, None] * mdb[:, None, :])[:, :, None, :]
    ahat = np.einsum("pij,bkj->pbki", ras, b.acc / b.acc_norm[..., None])
    gate = k_gain[:, None, None] * np.exp(-(((b.acc_norm[None] - GRAVITY_M_S2) / sigma[:, None, None]) ** 2))
    cgain = ahat * gate[..., None]
    q = np.broadcast_to(b.q0, (p_n, len(b.q0), 4)).copy()
    ux, uy, uz = np.moveaxis(ups, -1, 0)
    n_out = (b.gyro.shape[1] + stride - 1) // stride
    out = np.empty((p_n, len(b.q0), n_out, 4))
    for j in range(b.gyro.shape[1]):
        if j % stride == 0:
            out[:, :, j // stride] = q
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        vx = (1 - 2 * (y * y + z * z)) * ux + 2 * (x * y + w * z) * uy + 2 * (x * z - w * y) * uz
        vy = 2 * (x * y - w * z) * ux + (1 - 2 * (x * x + z * z)) * uy + 2 * (y * z + w * x) * uz
        vz = 2 * (x * z + w * y) * ux + 2 * (y * z - w * x) * uy + (1 - 2 * (x * x + y * y)) * uz
        c = cgain[:, :, j]
        om = om_g[:, :, j] + np.stack([c[..., 1] * vz - c[..., 2] * vy, c[..., 2] * vx - c[..., 0] * vz,
                                       c[..., 0] * vy - c[..., 1] * vx], -1)
        q = quat.normalize(quat.multiply(q, quat.exp_rotvec(om * b.dt[None, :, j, None])))
    gt = b.qgt[:, ::stride]
    return quat.log_rotvec(quat.multiply(quat.conjugate(gt)[None], out))


E_PRIOR = 5e-5  # per (1e-3)² of each E entry, against the mean angle in rad: 5e-3 costs 0.07° of error


def fit(rollouts: list[Rollout], init: LearnedParams | None = None, learn: frozenset[str] = ALL_PARTS,
        iterations: int = 8, stride: int = 10, e_prior: float = E_PRIOR,
        log: Callable[[str], None] | None = None) -> LearnedParams:
    """Learn the parts named in `learn` on whole-recording rollouts: Levenberg–Marquardt on the rotation
    error of every `stride`-th sample, reweighted each iteration by 1/√(|e| + 0.2°) so that the mean
    of the squares follows the mean angle (θ_D, rad), the metric; the Jacobian by forward differences,
    all its columns rolled out together (`rollout_errors`).

    `e_prior`: a Gaussian prior on the gyro matrix, e_prior·Σ E_ij² (E in 1e-3). Why: unpenalised, the
    fit on EuRoC's training flights drove one scale entry to −3.4 % (in-sample mean θ 0.85° → 0.56°) and
    the held-out flight to 1.32° (MH_03_medium; 0.62° without it): on a few flights heading errors can
    be traded against a scale factor the motion barely excites. A real IMU's E is ~1e-3."""
    init = init or LearnedParams.initial()
    x = to_vector(init)
    free = np.concatenate([np.arange(17)[PART_SLICES[p]] for p in sorted(learn)]) if learn else np.array([], int)
    if len(free) == 0:
        return init
    b = _batch(rollouts)
    valid = b.mask[:, ::stride]
    eps_rad = math.radians(0.2)
    h = 1e-2  # forward-difference step in the optimiser's units

    n_valid = float(valid.sum())
    e_free = np.isin(free, np.arange(9))
    prior_w = math.sqrt(e_prior)

    def residual(err: np.ndarray, w: np.ndarray, xv: np.ndarray) -> np.ndarray:
        data = (err * w[..., None])[valid].reshape(-1) / math.sqrt(n_valid)
        return np.concatenate([data, prior_w * xv[free][e_free]])

    def mean_deg(err: np.ndarray) -> float:
        return float(np.degrees(np.linalg.norm(err, axis=-1)[valid].mean()))

    lam = 1e-2
    t0 = time.perf_counter()
    err0 = rollout_errors(x[None], b, stride)[0]
    for it in range(iterations):
        w = 1.0 / np.sqrt(np.linalg.norm(err0, axis=-1) + eps_rad)
        r0 = residual(err0, w, x)
        xs = np.repeat(x[None], len(free), axis=0)
        xs[np.arange(len(free)), free] += h
        errs = rollout_errors(xs, b, stride)
        jac = np.stack([(residual(e, w, xi) - r0) / h for e, xi in zip(errs, xs, strict=True)], axis=1)
        jtj, jtr = jac.T @ jac, jac.T @ r0
        cost0 = float(r0 @ r0)
        for _ in range(6):  # raise λ until the step lowers the weighted cost
            step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-9), -jtr)
            xn = x.copy()
            xn[free] += step
            errn = rollout_errors(xn[None], b, stride)[0]
            rn = residual(errn, w, xn)
            if float(rn @ rn) < cost0:
                x, err0, lam = xn, errn, max(lam / 3.0, 1e-6)
                break
            lam *= 4.0
        else:
            break  # no step lowers the cost: converged
        if log:
            log(f"    iteration {it + 1}/{iterations}: mean θ {mean_deg(err0):.4f}° ({from_vector(x, init.tau_s).describe()}; "
                f"{time.perf_counter() - t0:.0f} s)")
    return from_vector(x, init.tau_s)


def run(a: AlignedSequence, params: LearnedParams, cal: Calibration, calib_seconds: float) -> np.ndarray:
    """The learned filter on `a` as the service runs it: `sins-tilt` with the learned gains, bias and up from
    `cal` (which must have been measured with R_a: `calibrate(..., accel_align_rotvec_rad=R_a)`)."""
    return catalogue.run_offline("sins-tilt", a, calib_seconds, params.gains(), calibration=cal)


def calibration(a: AlignedSequence, protocol: Protocol | str, calib_seconds: float, params: LearnedParams) -> Calibration:
    """The protocol's calibration for the learned filter: the up measured with R_a, a `gt` bias with M, a
    `rest` bias plus the learned offset Δb."""
    cal = calibrate(a, protocol, calib_seconds, np.asarray(params.accel_rotvec_rad), np.asarray(params.gyro_matrix))
    return cal.with_bias_offset(params.rest_bias_offset_rad_s) if cal.protocol is Protocol.REST else cal


def theta_mean_deg(est: np.ndarray, a: AlignedSequence) -> float:
    """Mean θ_D (°) of `est` against `a`'s ground truth, every sample: the recipe's validation figure."""
    return float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz)))
