"""The paper's metrics, pure numpy. Quaternions `[w, x, y, z]`, shape (K, 4).

Table V (full-quaternion accuracy, Sec. IV-C):
- s_k = sign(<q_est_k, q_gt_k>) per sample, e_k = q_est_k − s_k·q_gt_k (the sign-corrected error);
- `mae_qw … mae_qz` = mean |e_k| per component; `q_error_len_mean` (|Q|) = mean ‖e_k‖;
- θ_D,k = 2·arccos|<q_est_k, q_gt_k>| in degrees (eqs. 10–11), reported as mean, median, RMSE, max.

Table IV (quaternion-displacement accuracy, Sec. IV-B, eq. 9): over a sign-continuous sequence,
d_k = ‖q[k] − q[k−1]‖; for each window j of N consecutive increments (stride 1)
|ΔQ|_j = Σ_{k=j}^{j+N−1} d_k, for the estimate and for ground truth; `dq_mae` and `dq_rmse` are the
MAE and RMSE of |ΔQ|_est − |ΔQ|_gt over all windows.

Beyond the paper, θ_D split into what an accelerometer can observe and what it cannot
(`tilt_heading_deg`): the world-frame error rotation q_est ⊗ q_gt* = swing ⊗ twist, twist about the
world up (+z: the ground truth's world is gravity-aligned, as EuRoC's is). `theta_tilt_mean_deg` is the
mean swing angle, which is the angle between the world up seen from the estimate and from ground
truth; `theta_heading_mean_deg` the mean twist angle (yaw error). Neither adds up to θ_D; both are ≤ it.
At a tilt error near 180° the split is singular (the twist axis is undefined there); heading then
jumps between 0° and 180°.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from service.core import quaternion as quat

WINDOW_N = 11


@dataclass(frozen=True)
class TableV:
    theta_d_mean_deg: float
    theta_d_median_deg: float
    theta_d_rmse_deg: float
    theta_d_max_deg: float
    mae_qw: float
    mae_qx: float
    mae_qy: float
    mae_qz: float
    q_error_len_mean: float
    samples: int


@dataclass(frozen=True)
class TableIV:
    dq_mae: float
    dq_rmse: float
    windows: int


def table_v(quat_est_wxyz: np.ndarray, quat_gt_wxyz: np.ndarray) -> TableV:
    """Table V metrics of an estimate against ground truth at the same instants."""
    est = quat.normalize(quat_est_wxyz)
    gt = quat.normalize(quat_gt_wxyz)
    if est.shape != gt.shape or est.ndim != 2 or len(est) == 0:
        raise ValueError(f"estimate {est.shape} and ground truth {gt.shape} must both be (K>0, 4)")
    dot = np.sum(est * gt, axis=1)
    s = np.where(dot < 0, -1.0, 1.0)
    err = est - s[:, None] * gt
    theta = quat.distance_deg(est, gt)
    mae = np.mean(np.abs(err), axis=0)
    return TableV(
        theta_d_mean_deg=float(np.mean(theta)),
        theta_d_median_deg=float(np.median(theta)),
        theta_d_rmse_deg=float(np.sqrt(np.mean(theta**2))),
        theta_d_max_deg=float(np.max(theta)),
        mae_qw=float(mae[0]),
        mae_qx=float(mae[1]),
        mae_qy=float(mae[2]),
        mae_qz=float(mae[3]),
        q_error_len_mean=float(np.mean(np.linalg.norm(err, axis=1))),
        samples=len(est),
    )


def window_dq_length(increment_norms: np.ndarray, n: int = WINDOW_N) -> np.ndarray:
    """|ΔQ|_j = sum of n consecutive increment norms, stride 1: (M,) → (M − n + 1,)."""
    d = np.asarray(increment_norms, dtype=float)
    if len(d) < n:
        return np.zeros(0)
    c = np.concatenate([[0.0], np.cumsum(d)])
    return c[n:] - c[:-n]


def increment_norms(quat_wxyz: np.ndarray) -> np.ndarray:
    """d_k = ‖q[k] − q[k−1]‖ of a sequence made sign-continuous first: (K, 4) → (K−1,)."""
    q = quat.make_continuous(quat_wxyz)
    return np.linalg.norm(np.diff(q, axis=0), axis=1)


def table_iv_from_increments(dq_est: np.ndarray, dq_gt: np.ndarray, n: int = WINDOW_N) -> TableIV:
    """Table IV from increments directly: dq_* (M, 4) additive increments ΔQ (or (M,) norms)."""
    de = np.asarray(dq_est, dtype=float)
    dg = np.asarray(dq_gt, dtype=float)
    if de.ndim == 2:
        de = np.linalg.norm(de, axis=1)
    if dg.ndim == 2:
        dg = np.linalg.norm(dg, axis=1)
    diff = window_dq_length(de, n) - window_dq_length(dg, n)
    if diff.size == 0:
        return TableIV(float("nan"), float("nan"), 0)
    return TableIV(float(np.mean(np.abs(diff))), float(np.sqrt(np.mean(diff**2))), int(diff.size))


def table_iv(quat_est_wxyz: np.ndarray, quat_gt_wxyz: np.ndarray, n: int = WINDOW_N) -> TableIV:
    """Table IV metrics of two quaternion sequences at the same instants."""
    return table_iv_from_increments(increment_norms(quat_est_wxyz), increment_norms(quat_gt_wxyz), n)


def tilt_heading_deg(quat_est_wxyz: np.ndarray, quat_gt_wxyz: np.ndarray,
                     up: np.ndarray = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Per sample (tilt, heading) error in degrees, each (K,): the swing and twist angles about the
    world `up` of the world-frame error rotation q_est ⊗ q_gt*."""
    u = np.asarray(up, dtype=float)
    u = u / np.linalg.norm(u)
    e = quat.multiply(quat.normalize(quat_est_wxyz), quat.conjugate(quat.normalize(quat_gt_wxyz)))
    w = np.abs(e[:, 0])
    along = np.abs(e[:, 1:] @ u)  # |v·u|, the vector part along the up axis (twist)
    across = np.sqrt(np.maximum(np.sum(e[:, 1:] ** 2, axis=1) - along**2, 0.0))
    heading = 2.0 * np.arctan2(along, w)
    tilt = 2.0 * np.arctan2(across, np.sqrt(w**2 + along**2))
    return np.degrees(tilt), np.degrees(heading)


def score(quat_est_wxyz: np.ndarray, quat_gt_wxyz: np.ndarray, n: int = WINDOW_N) -> dict:
    """Both tables as one flat dict (the `rows` entries of `orinet evaluate --json`)."""
    out = asdict(table_v(quat_est_wxyz, quat_gt_wxyz))
    t4 = table_iv(quat_est_wxyz, quat_gt_wxyz, n)
    out["dq_mae"] = t4.dq_mae
    out["dq_rmse"] = t4.dq_rmse
    tilt, heading = tilt_heading_deg(quat_est_wxyz, quat_gt_wxyz)
    out["theta_tilt_mean_deg"] = float(np.mean(tilt))
    out["theta_heading_mean_deg"] = float(np.mean(heading))
    return out
