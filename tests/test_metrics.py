"""The paper's metrics (`service.core.metrics`) pinned on tiny cases computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.core import metrics
from service.core import quaternion as quat

R2 = math.sqrt(2.0) / 2.0  # cos 45° = sin 45°
R3 = math.sqrt(3.0) / 2.0  # cos 30° = sin 60°


def about(axis: str, angle_deg: float) -> np.ndarray:
    q = np.zeros(4)
    a = math.radians(angle_deg)
    q[0] = math.cos(a / 2)
    q["xyz".index(axis) + 1] = math.sin(a / 2)
    return q


# Four samples, errors by hand (e_k = est_k − s_k·gt_k, s_k = sign<est_k, gt_k>):
# k0: est = gt = identity                         → e = 0, θ = 0°
# k1: gt = identity, est = 90° about z = [R2,0,0,R2] → s = +1, e = [R2−1, 0, 0, R2],
#     ‖e‖ = √((1−R2)² + R2²) = √(2 − √2), θ = 90°
# k2: gt = [0,1,0,0] (180° about x), est = −gt      → s = −1, e = 0, θ = 0° (the sign does not count)
# k3: gt = 60° about y = [R3, 0, 1/2, 0], est = −(120° about y) = [−1/2, 0, −R3, 0]
#     <est, gt> = −R3/2 − R3/2 = −R3 → s = −1, e = est + gt = [R3 − 1/2, 0, 1/2 − R3, 0],
#     ‖e‖ = (R3 − 1/2)·√2, θ = 2·arccos(R3) = 60°
GT = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 1, 0, 0], [R3, 0, 0.5, 0]])
EST = np.array([[1.0, 0, 0, 0], [R2, 0, 0, R2], [0.0, -1, 0, 0], [-0.5, 0, -R3, 0]])


def test_table_v_hand_computed():
    t = metrics.table_v(EST, GT)
    # θ = [0, 90, 0, 60]
    assert t.theta_d_mean_deg == pytest.approx(37.5, abs=1e-9)  # 150 / 4
    assert t.theta_d_median_deg == pytest.approx(30.0, abs=1e-9)  # (0 + 60) / 2
    assert t.theta_d_rmse_deg == pytest.approx(math.sqrt((90**2 + 60**2) / 4), abs=1e-9)  # √2925 = 54.083
    assert t.theta_d_max_deg == pytest.approx(90.0, abs=1e-9)
    e3 = R3 - 0.5
    assert t.mae_qw == pytest.approx(((1 - R2) + e3) / 4, abs=1e-15)
    assert t.mae_qx == pytest.approx(0.0, abs=1e-15)
    assert t.mae_qy == pytest.approx(e3 / 4, abs=1e-15)
    assert t.mae_qz == pytest.approx(R2 / 4, abs=1e-15)
    assert t.q_error_len_mean == pytest.approx(
        (math.sqrt(2 - math.sqrt(2)) + e3 * math.sqrt(2)) / 4, abs=1e-15
    )
    assert t.samples == 4


def test_table_v_normalises_inputs_and_checks_shapes():
    # scaled inputs describe the same rotations
    scaled, plain = metrics.table_v(3.0 * EST, 0.5 * GT), metrics.table_v(EST, GT)
    for name, value in vars(plain).items():
        assert getattr(scaled, name) == pytest.approx(value, abs=1e-12), name
    with pytest.raises(ValueError, match=r"estimate \(3, 4\) and ground truth \(4, 4\)"):
        metrics.table_v(EST[:3], GT)
    with pytest.raises(ValueError, match="must both be"):
        metrics.table_v(EST[0], GT[0])


def test_theta_d_of_a_constant_offset():
    # an estimate off by exactly 10° about z everywhere: every statistic is 10°
    gt = quat.exp_rotvec(np.random.default_rng(0).uniform(-2, 2, (50, 3)))
    est = quat.multiply(gt, about("z", 10.0))
    t = metrics.table_v(est, gt)
    for v in (t.theta_d_mean_deg, t.theta_d_median_deg, t.theta_d_rmse_deg, t.theta_d_max_deg):
        assert v == pytest.approx(10.0, abs=1e-9)
    # ‖e‖ = ‖q ⊗ (r − 1)‖ = ‖r − 1‖ = 2·sin(10°/4) for every sample
    assert t.q_error_len_mean == pytest.approx(2 * math.sin(math.radians(2.5)), abs=1e-12)


def test_window_dq_length_by_hand():
    np.testing.assert_allclose(metrics.window_dq_length([1.0, 2.0, 3.0, 4.0], n=2), [3.0, 5.0, 7.0])
    np.testing.assert_allclose(metrics.window_dq_length([1.0, 2.0, 3.0, 4.0], n=4), [10.0])
    assert metrics.window_dq_length([1.0, 2.0], n=3).size == 0


def test_increment_norms_are_sign_blind():
    # 0°, 10°, 20° about z: consecutive unit quaternions 5° apart on the sphere,
    # so ‖q_k − q_{k−1}‖ = 2·sin(5°/2) = 2·sin(2.5°), whatever the stored signs
    q = np.stack([about("z", 0), -about("z", 10), about("z", 20)])
    np.testing.assert_allclose(metrics.increment_norms(q), [2 * math.sin(math.radians(2.5))] * 2, atol=1e-15)


def test_table_iv_hand_computed():
    # ground truth: 0°, 10°, 20°, 30° about z → increments 2·sin 2.5° (×3)
    # estimate:     0°, 10°, 30°, 60° about z → increments 2·sin 2.5°, 2·sin 5°, 2·sin 7.5°
    # (a rotation step of Δ degrees is a chord of Δ/2 on the unit sphere: 2·sin(Δ/4))
    # n = 2 → windows j = 0, 1:
    #   |ΔQ|_gt  = 4·sin 2.5°, 4·sin 2.5°
    #   |ΔQ|_est = 2·sin 2.5° + 2·sin 5°, 2·sin 5° + 2·sin 7.5°
    gt = np.stack([about("z", a) for a in (0, 10, 20, 30)])
    est = np.stack([about("z", a) for a in (0, 10, 30, 60)])
    est[2] *= -1.0  # a stored sign flip must not count as motion
    s = [math.sin(math.radians(a)) for a in (2.5, 5.0, 7.5)]
    d0 = 2 * s[0] + 2 * s[1] - 4 * s[0]
    d1 = 2 * s[1] + 2 * s[2] - 4 * s[0]
    t = metrics.table_iv(est, gt, n=2)
    assert t.windows == 2
    assert t.dq_mae == pytest.approx((abs(d0) + abs(d1)) / 2, abs=1e-15)
    assert t.dq_rmse == pytest.approx(math.sqrt((d0**2 + d1**2) / 2), abs=1e-15)
    # with n = 3 there is one window: Σ est − Σ gt
    t3 = metrics.table_iv(est, gt, n=3)
    assert t3.windows == 1
    assert t3.dq_mae == pytest.approx(2 * (s[1] + s[2]) - 4 * s[0], abs=1e-15)


def test_table_iv_from_increments_vectors_or_norms():
    dq_est = np.array([[0.0, 3.0, 4.0, 0.0], [0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]])  # norms 5, 1, 1
    dq_gt = np.array([1.0, 1.0, 1.0])
    t = metrics.table_iv_from_increments(dq_est, dq_gt, n=2)
    # windows est: 6, 2; gt: 2, 2 → diffs 4, 0
    assert (t.dq_mae, t.dq_rmse, t.windows) == (2.0, pytest.approx(math.sqrt(8.0)), 2)
    short = metrics.table_iv_from_increments(dq_est, dq_gt, n=4)
    assert short.windows == 0 and math.isnan(short.dq_mae) and math.isnan(short.dq_rmse)


def test_default_window_is_the_papers_n_11():
    assert metrics.WINDOW_N == 11
    gt = np.stack([about("z", 10 * k) for k in range(12)])  # 11 increments → exactly one window
    assert metrics.table_iv(gt, gt).windows == 1
    assert metrics.table_iv(gt[:11], gt[:11]).windows == 0


def test_score_merges_both_tables():
    out = metrics.score(EST, GT, n=2)
    assert out["theta_d_mean_deg"] == pytest.approx(37.5, abs=1e-9)
    assert out["samples"] == 4
    t4 = metrics.table_iv(EST, GT, n=2)
    assert (out["dq_mae"], out["dq_rmse"]) == (t4.dq_mae, t4.dq_rmse)
    assert set(out) == {
        "theta_d_mean_deg",
        "theta_d_median_deg",
        "theta_d_rmse_deg",
        "theta_d_max_deg",
        "mae_qw",
        "mae_qx",
        "mae_qy",
        "mae_qz",
        "q_error_len_mean",
        "samples",
        "dq_mae",
        "dq_rmse",
        "theta_tilt_mean_deg",
        "theta_heading_mean_deg",
    }


# θ_D split into tilt and heading. The error rotation is taken in the world frame, E = est ⊗ gt*,
# and split about world z. Cases by hand, each on a ground truth that is itself far from identity
# (gt = 50° about x then 30° about y), so that a body-frame error would not pass:
# - est = (2° about z) ⊗ gt: a pure heading error  → tilt 0°, heading 2°;
# - est = (3° about x) ⊗ gt: a pure tilt error     → tilt 3°, heading 0°;
# - est = (4° about z) ⊗ (3° about x) ⊗ gt: E = yaw ⊗ roll = (yaw·roll·yaw*) ⊗ yaw, a swing of 3° about a
#   horizontal axis after a twist of 4° → tilt 3°, heading 4° (θ_D itself is about 5°, not 7°);
# - est = −gt: no error (the sign does not count).
def test_tilt_heading_split_pinned_by_hand():
    gt = quat.multiply(about("y", 30.0), about("x", 50.0))
    est = np.stack([
        quat.multiply(about("z", 2.0), gt),
        quat.multiply(about("x", 3.0), gt),
        quat.multiply(quat.multiply(about("z", 4.0), about("x", 3.0)), gt),
        -gt,
    ])
    tilt, heading = metrics.tilt_heading_deg(est, np.broadcast_to(gt, est.shape))
    np.testing.assert_allclose(tilt, [0.0, 3.0, 3.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(heading, [2.0, 0.0, 4.0, 0.0], atol=1e-9)
    # the up seen from the body, the definition a user checks against: angle(R_estᵀ z, R_gtᵀ z) = tilt
    z = np.broadcast_to([0.0, 0.0, 1.0], (4, 3))
    ue = quat.rotate(quat.conjugate(est), z)
    ug = quat.rotate(quat.conjugate(np.broadcast_to(gt, est.shape)), z)
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(np.sum(ue * ug, axis=1), -1, 1))), tilt, atol=1e-5)  # arccos: ~1e-6° near 0
    out = metrics.score(est, np.broadcast_to(gt, est.shape), n=2)
    assert out["theta_tilt_mean_deg"] == pytest.approx(1.5, abs=1e-9)
    assert out["theta_heading_mean_deg"] == pytest.approx(1.5, abs=1e-9)


def test_tilt_heading_about_another_up():
    """With up = x the roles swap: an error about x is heading, one about z is tilt."""
    gt = np.broadcast_to(about("y", 20.0), (2, 4))
    est = np.stack([quat.multiply(about("x", 5.0), gt[0]), quat.multiply(about("z", 5.0), gt[0])])
    tilt, heading = metrics.tilt_heading_deg(est, gt, up=(2.0, 0.0, 0.0))
    np.testing.assert_allclose(tilt, [0.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(heading, [5.0, 0.0], atol=1e-9)


def test_error_plot_draws_the_split_it_computes(tmp_path):
    """`plot_errors` returns the curves it drew: a pure heading error of 2° then a pure tilt error of 3°."""
    from service.formats.plotting import plot_errors

    gt = np.broadcast_to(quat.multiply(about("y", 30.0), about("x", 50.0)), (4, 4))
    est = np.stack([quat.multiply(about("z", 2.0), gt[0])] * 2 + [quat.multiply(about("x", 3.0), gt[0])] * 2)
    png = tmp_path / "errors.png"
    curves = plot_errors(np.arange(4, dtype=np.int64) * 5_000_000, gt, {"m": est}, png, title="hand case")
    np.testing.assert_allclose(curves["m"], [[2, 0, 2], [2, 0, 2], [3, 3, 0], [3, 3, 0]], atol=1e-9)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="estimate 'bad' must be"):
        plot_errors(np.arange(4, dtype=np.int64), gt, {"bad": est[:3]}, tmp_path / "x.png")
