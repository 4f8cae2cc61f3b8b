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

How: the loss is the mean angle between the rolled-out orientation and the ground truth over every
sample of rollouts `horizon_s` long (10 s: long enough for a scale error to show in heading), all the
windows of all recordings advancing together, each started at its ground-truth state turned by a random
tilt so that the filter is trained on the states its errors lead to and learns how fast to correct them
(not on teacher-forced one-step increments). Exact gradients through each window, Adam on the
parameters in units of their expected size.

Why a recursion with a dozen parameters and not a network (measured, README "Learned filter"): the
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
from dataclasses import dataclass

import numpy as np
import torch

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
    gate_sigma_m_s2: σ (inf: no gate); tau_s: the low-pass (fixed, not learned)."""

    gyro_matrix: np.ndarray
    accel_rotvec_rad: np.ndarray
    gain_rad_s: float
    gate_sigma_m_s2: float
    tau_s: float = TAU_S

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
                f"E (1e-3) diag {np.round(np.diag(e), 3).tolist()} |E| {np.linalg.norm(e):.3f}")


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
                   a.quat_gt_wxyz, np.asarray(seg_acc, dtype=float), np.asarray(seg_q, dtype=float))


# ----------------------------------------------------------------------------------------------
# The differentiable rollout (torch, float64)
# ----------------------------------------------------------------------------------------------


def _qmul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack((pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                        pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw), -1)


def _rotmat(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = q.unbind(-1)
    return torch.stack((
        torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
        torch.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
        torch.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1)), -2)


def _rodrigues(rv: torch.Tensor) -> torch.Tensor:
    """3×3 rotation matrix of a rotation vector (differentiable at 0)."""
    th2 = (rv * rv).sum() + 1e-24
    th = torch.sqrt(th2)
    kx = torch.zeros(3, 3, dtype=rv.dtype)
    kx = torch.stack((torch.stack((kx[0, 0], -rv[2], rv[1])), torch.stack((rv[2], kx[1, 1], -rv[0])),
                      torch.stack((-rv[1], rv[0], kx[2, 2]))))
    return torch.eye(3, dtype=rv.dtype) + torch.sin(th) / th * kx + (1 - torch.cos(th)) / th2 * (kx @ kx)


class _Model(torch.nn.Module):
    def __init__(self, init: LearnedParams, learn: frozenset[str]):
        super().__init__()
        f64 = torch.float64
        self.learn = learn
        self.e = torch.nn.Parameter(torch.tensor((np.asarray(init.gyro_matrix) - np.eye(3)) / E_SCALE, dtype=f64),
                                    requires_grad="gyro_matrix" in learn)
        self.rv = torch.nn.Parameter(torch.tensor(np.asarray(init.accel_rotvec_rad) / RV_SCALE, dtype=f64),
                                     requires_grad="accel_rotvec_rad" in learn)
        self.log_k = torch.nn.Parameter(torch.tensor(math.log(init.gain_rad_s), dtype=f64),
                                        requires_grad="gain_rad_s" in learn)
        sig = init.gate_sigma_m_s2
        self.log_sigma = torch.nn.Parameter(torch.tensor(math.log(sig if math.isfinite(sig) else 1e6), dtype=f64),
                                            requires_grad="gate_sigma_m_s2" in learn)
        self.tau_s = init.tau_s

    def params(self) -> LearnedParams:
        with torch.no_grad():
            return LearnedParams(np.eye(3) + self.e.numpy() * E_SCALE, self.rv.numpy() * RV_SCALE,
                                 float(torch.exp(self.log_k)), float(torch.exp(self.log_sigma)), self.tau_s)


def _world_up(m: _Model, ra: torch.Tensor, r: Rollout) -> torch.Tensor:
    acc = torch.from_numpy(r.seg_accel) @ ra.T
    world = torch.einsum("kij,kj->ki", _rotmat(torch.from_numpy(r.seg_quat_wxyz)), acc).mean(0)
    return world / world.norm()


def _roll(m: _Model, batch: dict, q: torch.Tensor, ra: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """Every rollout of the batch from its start state `q` (B, 4) over its T steps; the mean angle (rad) to
    the ground truth over every step after the start."""
    mmat = torch.eye(3, dtype=torch.float64) + m.e * E_SCALE
    k = torch.exp(m.log_k)
    sigma = torch.exp(m.log_sigma)
    g = batch["gyro"] @ mmat.T + batch["w_mean"][:, None, :]  # M·(gyro − b_M), (B, T, 3)
    acc = batch["acc"] @ ra.T
    an = acc.norm(dim=-1, keepdim=True)
    gate = k * torch.exp(-(((an - GRAVITY_M_S2) / sigma) ** 2))
    ahat = acc / an
    dt = batch["dt"]
    qgt = batch["qgt"]
    ux, uy, uz = up.unbind(-1)
    total = torch.zeros(q.shape[0], dtype=torch.float64)
    for j in range(g.shape[1]):
        w, x, y, z = q.unbind(-1)
        v = torch.stack((
            (1 - 2 * (y * y + z * z)) * ux + 2 * (x * y + w * z) * uy + 2 * (x * z - w * y) * uz,
            2 * (x * y - w * z) * ux + (1 - 2 * (x * x + z * z)) * uy + 2 * (y * z + w * x) * uz,
            2 * (x * z + w * y) * ux + 2 * (y * z - w * x) * uy + (1 - 2 * (x * x + y * y)) * uz), -1)
        om = g[:, j] + gate[:, j] * torch.cross(ahat[:, j], v, dim=-1)
        rot = om * dt[:, j : j + 1]
        ang = rot.norm(dim=-1, keepdim=True)
        half = 0.5 * ang
        s = torch.where(ang < 1e-8, 0.5 - ang * ang / 48.0, torch.sin(half) / (ang + 1e-30))
        q = _qmul(q, torch.cat((torch.cos(half), rot * s), -1))
        q = q / q.norm(dim=-1, keepdim=True)
        # the angle to the ground truth, 2·asin|vec(q_gt* ⊗ q)| ≈ 2·√(1 − ⟨q, q_gt⟩²) (smooth at 0 by the eps)
        d = (q * qgt[:, j + 1]).sum(-1)
        total = total + 2.0 * torch.sqrt(torch.clamp(1.0 - d * d, min=0.0) + 1e-14)
    return total.mean() / g.shape[1]


def _windows(rollouts: list[Rollout], horizon: int, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """(recording index, start) of the non-overlapping rollouts of `horizon` steps, at a random offset."""
    idx, starts = [], []
    for i, r in enumerate(rollouts):
        k = len(r.quat_gt_wxyz)
        off = int(rng.integers(0, horizon)) if k > 2 * horizon + 1 else 0
        for s0 in range(off, k - horizon - 1, horizon):
            idx.append(i)
            starts.append(s0)
    return idx, starts


def _perturbed_starts(rollouts: list[Rollout], idx: list[int], starts: list[int], ups: np.ndarray,
                      tilt_sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """The ground-truth state at each start, turned by a random tilt (a rotation about a horizontal world
    axis, normal with σ = tilt_sigma_rad): the filter is trained on states it must correct."""
    q = np.stack([rollouts[i].quat_gt_wxyz[s0] for i, s0 in zip(idx, starts, strict=True)])
    if tilt_sigma_rad <= 0:
        return q
    u = ups[idx]
    axis = np.cross(u, rng.standard_normal((len(q), 3)))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    delta = quat.exp_rotvec(axis * (tilt_sigma_rad * rng.standard_normal((len(q), 1))))
    return quat.normalize(quat.multiply(delta, q))


ALL_PARTS = frozenset({"gyro_matrix", "accel_rotvec_rad", "gain_rad_s", "gate_sigma_m_s2"})


def fit(rollouts: list[Rollout], init: LearnedParams | None = None, learn: frozenset[str] = ALL_PARTS,
        steps: int = 40, horizon_s: float = 10.0, lr: float = 0.05, tilt_sigma_deg: float = 0.5,
        log: Callable[[str], None] | None = None, seed: int = 0) -> LearnedParams:
    """Learn the parts named in `learn` on `rollouts`.

    Each of the `steps` Adam steps rolls the filter out over every `horizon_s` window of every recording
    at once (non-overlapping, at a random offset), each from its ground-truth state turned by a random
    tilt (`tilt_sigma_deg`), and descends the mean angle to the ground truth over the windows (exact
    gradients through the whole window: the error a window's states lead to is seen in that window)."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)  # tiny tensors, one step after another: more threads only contend
    rng = np.random.default_rng(seed)
    init = init or LearnedParams.initial()
    m = _Model(init, learn)
    if not learn:
        return m.params()
    opt = torch.optim.Adam([p for p in m.parameters() if p.requires_grad], lr=lr)
    dt_med = float(np.median(np.concatenate([r.dt_s for r in rollouts])))
    horizon = max(10, min(round(horizon_s / dt_med), min(len(r.quat_gt_wxyz) for r in rollouts) - 2))
    t0 = time.perf_counter()
    for step in range(steps):
        idx, starts = _windows(rollouts, horizon, rng)
        sel = [np.arange(s0, s0 + horizon) for s0 in starts]
        batch = {
            "gyro": torch.from_numpy(np.stack([rollouts[i].gyro_centered[w] for i, w in zip(idx, sel, strict=True)])),
            "w_mean": torch.from_numpy(np.stack([rollouts[i].seg_true_rate for i in idx])),
            "acc": torch.from_numpy(np.stack([rollouts[i].acc_lp[w] for i, w in zip(idx, sel, strict=True)])),
            "dt": torch.from_numpy(np.stack([rollouts[i].dt_s[w] for i, w in zip(idx, sel, strict=True)])),
            "qgt": torch.from_numpy(np.stack([rollouts[i].quat_gt_wxyz[np.append(w, w[-1] + 1)]
                                              for i, w in zip(idx, sel, strict=True)])),
        }
        ra = _rodrigues(m.rv * RV_SCALE)
        ups_t = torch.stack([_world_up(m, ra, r) for r in rollouts])
        q0 = _perturbed_starts(rollouts, idx, starts, ups_t.detach().numpy(), math.radians(tilt_sigma_deg), rng)
        loss = _roll(m, batch, torch.from_numpy(q0), ra, ups_t[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if log and (step % 10 == 9 or step == steps - 1):
            log(f"    step {step + 1}/{steps}: loss {math.degrees(float(loss.detach())):.4f}° over {len(idx)} windows "
                f"of {horizon_s:g} s ({m.params().describe()}; {time.perf_counter() - t0:.0f} s)")
    return m.params()


def run(a: AlignedSequence, params: LearnedParams, cal: Calibration, calib_seconds: float) -> np.ndarray:
    """The learned filter on `a` as the service runs it: `sins-tilt` with the learned gains, bias and up from
    `cal` (which must have been measured with R_a: `calibrate(..., accel_align_rotvec_rad=R_a)`)."""
    return catalogue.run_offline("sins-tilt", a, calib_seconds, params.gains(), calibration=cal)


def calibration(a: AlignedSequence, protocol: Protocol | str, calib_seconds: float, params: LearnedParams) -> Calibration:
    """The protocol's calibration for the learned filter: the up measured with R_a, a `gt` bias with M."""
    return calibrate(a, protocol, calib_seconds, np.asarray(params.accel_rotvec_rad), np.asarray(params.gyro_matrix))


def theta_mean_deg(est: np.ndarray, a: AlignedSequence) -> float:
    return float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz)))
