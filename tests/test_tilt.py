"""The `tilt` variant: tilt feedback in the graph, the fitted accelerometer alignment, the fitting run,
the frame turn of the model runner, and the engine against the numpy surrogate.

Run: .venv/bin/python -m pytest tests/test_tilt.py -q
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.onnx_export import export_random_model
from service import paths
from service.cli import main as cli_main
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import AlignedSequence, align_sequence
from service.core.geometry import WORLD_UP, rotation_between
from service.core.metrics import table_v
from service.errors import ConfigError
from service.workflows.model_runs import run_model_detailed
from training.config import model_config
from training.filters import tilt
from training.networks.model import load_checkpoint
from training.networks.variants import integration_increments, rotation_matrix, tilt_increments

pytestmark = [pytest.mark.torch]

G = 9.81


def _t(x):
    return torch.tensor(np.asarray(x, dtype=float), dtype=torch.float64)


def _rot_x(theta: float) -> np.ndarray:
    return np.array([math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0])


# --- the physics of the graph ----------------------------------------------------------------


def test_tilt_feedback_turns_a_tilted_state_towards_the_accelerometer_by_hand():
    # state rolled by θ about x, body at rest and level (accelerometer reads +g on body z):
    # v̂ = R(q)ᵀ z = [0, sin θ, cos θ], â = [0, 0, 1], â × v̂ = [−sin θ, 0, 0], so one step of T turns
    # the roll to θ' = θ − k·sin θ·T = 0.01 − 0.1·sin(0.01)·0.005 = 0.009995000083 rad
    theta, k, dt = 0.01, 0.1, 0.005
    dq = tilt_increments(_t(np.zeros((1, 1, 3))), _t([[[dt]]]), _t([_rot_x(theta)]), _t([[[0.0, 0.0, G]]]),
                         _t(np.eye(3)), k, 1e9, G)
    q_new = _rot_x(theta) + dq.numpy()[0, 0]
    theta_new = 2 * math.atan2(q_new[1], q_new[0])
    assert theta_new == pytest.approx(0.01 - 0.1 * math.sin(0.01) * 0.005, abs=1e-15)
    assert theta_new == pytest.approx(0.009995000083, abs=1e-12)
    assert q_new[2] == 0.0 and q_new[3] == 0.0


def test_gate_scales_the_feedback_by_exp_minus_one_at_one_sigma():
    theta, k, dt, sigma = 0.02, 0.5, 0.01, 0.5
    args = (_t(np.zeros((1, 1, 3))), _t([[[dt]]]), _t([_rot_x(theta)]))

    def turn(a_norm: float) -> float:
        dq = tilt_increments(*args, _t([[[0.0, 0.0, a_norm]]]), _t(np.eye(3)), k, sigma, G).numpy()[0, 0]
        q = _rot_x(theta) + dq
        return theta - 2 * math.atan2(q[1], q[0])

    full = turn(G)
    assert full == pytest.approx(k * math.sin(theta) * dt, rel=1e-9)  # 9.99933e-5 rad
    assert turn(G + sigma) / full == pytest.approx(math.exp(-1.0), rel=1e-9)
    assert turn(G - 2 * sigma) / full == pytest.approx(math.exp(-4.0), rel=1e-9)


def test_zero_gain_is_exact_integration():
    rng = np.random.default_rng(3)
    g = _t(rng.normal(scale=0.5, size=(4, 11, 3)))
    dt = _t(np.full((4, 11, 1), 0.005))
    q = _t(quat.normalize(rng.normal(size=(4, 4))))
    a = _t(rng.normal(scale=3.0, size=(4, 11, 3)) + [0, 0, G])
    got = tilt_increments(g, dt, q, a, _t(rotation_matrix([0.01, -0.02, 0.0])), 0.0, 0.5, G)
    torch.testing.assert_close(got, integration_increments(g, dt, q), rtol=0, atol=1e-15)


def test_rotation_matrix_is_rodrigues():
    r = rotation_matrix([0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-7)
    np.testing.assert_array_equal(rotation_matrix([0.0, 0.0, 0.0]), np.eye(3, dtype=np.float32))


def test_tilt_variant_needs_the_accelerometer():
    with pytest.raises(ConfigError, match="needs the accelerometer"):
        model_config("tiny", variant="tilt", use_accel=False)


# --- the fitted alignment --------------------------------------------------------------------


def level_flight(offset_rotvec, seconds: float = 30.0, rate_hz: float = 200.0, name: str = "flight") -> AlignedSequence:
    """Yawing, gently rocking flight; the accelerometer reads gravity only, turned by a fixed body-frame
    rotation R_off (the sensor's misalignment against the frame of the ground truth)."""
    t_ns = np.arange(int(seconds * rate_hz)) * round(1e9 / rate_hz) + 10**18
    ts = (t_ns - t_ns[0]) * 1e-9
    rv = np.stack([0.05 * np.sin(0.9 * ts), 0.04 * np.cos(0.6 * ts), 0.3 * ts], axis=1)
    q = quat.make_continuous(quat.exp_rotvec(rv))
    up_body = quat.rotate(quat.conjugate(q), np.broadcast_to([0.0, 0.0, G], (len(ts), 3)))
    accel = quat.rotate(np.broadcast_to(quat.exp_rotvec(np.asarray(offset_rotvec)), (len(ts), 4)), up_body)
    gyro = quat.rate_from_quaternions(q, np.diff(ts))
    gyro = np.vstack([gyro, gyro[-1:]])
    return AlignedSequence(name, t_ns, gyro, accel, q)


def test_accel_alignment_recovers_a_known_misalignment():
    off = np.radians([0.6, -0.3, 0.0])  # about body x and y: perpendicular to the body's up (≈ z)
    got = tilt.accel_alignment([level_flight(off)])
    # R_a undoes R_off: the fitted rotation vector is −R_off's, to 2e-3° (the rocking is ±3°)
    np.testing.assert_allclose(np.degrees(got), np.degrees(-off), atol=2e-3)
    assert tilt.accel_up_offsets([level_flight(off, name="a")])["a"] == pytest.approx(got, abs=1e-9)


def test_surrogate_with_the_alignment_removes_the_tilt_offset_error():
    off = np.radians([0.8, 0.0, 0.0])
    a = level_flight(off)
    g = tilt.TiltGains(0.5, 1e9)
    err = {name: np.mean(quat.distance_deg(tilt.tilt_filter(a, rv, g, 2.0), a.quat_gt_wxyz))
           for name, rv in (("raw", np.zeros(3)), ("aligned", tilt.accel_alignment([a])))}
    # uncorrected, the feedback holds the state ~0.8° off as the heading turns; aligned it stays on truth
    assert err["raw"] > 0.3
    assert err["aligned"] < 0.02


# --- fitting run, export, model runner --------------------------------------------------------


def orinet(argv: list[str]) -> int:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["orinet"])
        return cli_main(argv)


@pytest.fixture(scope="module")
def user_root(tmp_path_factory) -> Path:
    """Another IMU at 100 Hz (ASL layout): three 12 s flights, an accelerometer bias along body y."""
    root = tmp_path_factory.mktemp("tilt") / "data"
    for i, name in enumerate(("A", "B", "C")):
        rng = np.random.default_rng(i)
        traj = sim.SmoothMotion(q0_wxyz=(1.0, 0.0, 0.0, 0.0), rest_s=2.0,
                                phase_rad=tuple(tuple(float(v) for v in r) for r in rng.uniform(0, 6.28, (2, 3))))
        seq = sim.simulate(traj, 12.0, 100.0, gyro_bias_rad_s=(0.01, -0.02, 0.005), noise_density=2e-4,
                           seed=i, accel_bias_m_s2=(0.0, 0.1, 0.0), name=name)
        sim.write_asl(seq, root / name, gyro_bias_rad_s=(0.01, -0.02, 0.005), noise_density=2e-4)
    (root / "split.json").write_text(json.dumps({"train": ["A", "B"], "test": ["C"]}), encoding="utf-8")
    return root


def test_orinet_train_variant_tilt_fits_and_refuses_the_test_list(user_root, tmp_path):
    run = tmp_path / "run"
    assert orinet(["train", "--variant", "tilt", "--data", str(user_root), "--out", str(run), "--no-progress"]) == 0
    rep = json.loads((run / "report.json").read_text(encoding="utf-8"))
    assert rep["training"]["sample_rate_hz"] == pytest.approx(100.0, rel=1e-9)  # from the timestamps
    assert rep["training"]["sequences"] == ["A", "B"]
    loo = rep["training"]["validation"]
    assert set(loo["loo_per_sequence_deg"]) == {"A", "B"} and loo["calibration_seconds"] in (2.0, 5.0)
    assert loo["loo_mean_deg"] == pytest.approx(min(v["loo_mean_deg"] for v in loo["per_calibration"].values()))
    model, _, cfg, _, state = load_checkpoint(run / "best.pt")
    assert cfg.variant == "tilt" and cfg.use_accel and state["gate_default"] == "average"
    assert cfg.tilt_gain_rad_s in tilt.GAIN_GRID_RAD_S and cfg.tilt_sigma_m_s2 in tilt.SIGMA_GRID_M_S2
    assert float(model.fc2.weight.detach().abs().max()) == 0.0  # the LSTM correction is zero
    # the accelerometer bias of 0.1 m/s² across gravity reads as a tilt of atan(0.1/9.81) = 0.584°
    assert rep["training"]["learned"]["accel_align_deg"] == pytest.approx(0.584, abs=0.15)
    with pytest.raises(ConfigError, match="test list"):
        tilt.fit_run(tmp_path / "bad", user_root, ["A", "C"], progress=False)


@pytest.fixture(scope="module")
def tilt_model(tmp_path_factory):
    models = tmp_path_factory.mktemp("tilt_models")
    export_random_model(models / "tilt-test", preset="tiny", variant="tilt", use_accel=True,
                        tilt_gain_rad_s=0.2, tilt_sigma_m_s2=1e9, accel_align_rotvec_rad=(0.01, 0.0, 0.0),
                        gate_default="average")
    return models


EUROC = paths.euroc_root()


@pytest.mark.skipif(not (EUROC / "MH_01_easy").is_dir(), reason=f"EuRoC data not found at {EUROC}")
def test_shipped_tilt_model_in_the_engine_is_the_surrogate_filter_on_euroc():
    """models/tilt-accel through onnxruntime and the engine (N overlapping windows per step, fused) against
    the per-sample numpy surrogate used to choose its gains, on the first 30 s of MH_01_easy: same
    closed-form 2 s bias, same up, same alignment and gains (measured: 0.017° apart at most, 0.003° on average)."""
    from service.core.models import load_model
    from service.formats.euroc import load_sequence

    lm = load_model("tilt-accel")
    mc = lm.card.extra["model_config"]
    a = align_sequence(load_sequence(EUROC / "MH_01_easy")).head(30.0)
    run = run_model_detailed("orinet:tilt-accel", [a], calib_seconds=2.0, model=lm)
    assert run.extra["bias_method"] == "closed-form"
    np.testing.assert_allclose(run.gyro_biases_rad_s[0], tilt.closed_form_bias(a, 2.0), rtol=0, atol=1e-12)
    sur = tilt.tilt_filter(a, np.array(mc["accel_align_rotvec_rad"]),
                           tilt.TiltGains(mc["tilt_gain_rad_s"], mc["tilt_sigma_m_s2"]), calib_seconds=2.0)
    gap = quat.distance_deg(run.estimates[0], sur)
    assert np.max(gap) < 0.05 and np.mean(gap) < 0.01, (np.max(gap), np.mean(gap))
    # and the feedback does something here: plain calibrated integration is farther from the filter
    plain = quat.integrate_gyro(a.quat_gt_wxyz[0], (a.gyro_rad_s - run.gyro_biases_rad_s[0])[:-1], a.dt_s)
    assert np.max(quat.distance_deg(plain, sur)) > 10 * np.max(gap)


def test_model_runner_turns_the_frame_to_the_measured_up(tilt_model, user_root, monkeypatch):
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tilt_model))
    a = align_sequence(sim_load(user_root / "C"))
    # the same flight with its ground truth in a world frame turned by 20° about x (up is no longer +z)
    w = quat.exp_rotvec(np.radians([20.0, 0.0, 35.0]))
    a_turned = AlignedSequence(a.name, a.t_ns, a.gyro_rad_s, a.accel_m_s2, quat.multiply(w[None], a.quat_gt_wxyz))
    r = rotation_between(quat.rotate(w, [0.0, 0.0, 1.0]), WORLD_UP)
    np.testing.assert_allclose(quat.rotate(r, quat.rotate(w, [0.0, 0.0, 1.0])), [0, 0, 1], atol=1e-12)
    runs = [run_model_detailed("orinet:tilt-test", [s], calib_seconds=2.0, seed=0) for s in (a, a_turned)]
    errs = [table_v(r_.estimates[0], s.quat_gt_wxyz).theta_d_mean_deg for r_, s in zip(runs, (a, a_turned))]
    # est[0] is the given initial state, and the error does not depend on how the world frame is turned
    np.testing.assert_allclose(runs[1].estimates[0][0], a_turned.quat_gt_wxyz[0], atol=1e-12)
    assert errs[1] == pytest.approx(errs[0], abs=2e-3)
    assert errs[0] < 1.0


def sim_load(path: Path):
    from service.formats.euroc import load_sequence

    return load_sequence(path)


@pytest.mark.skipif(not (EUROC / "MH_01_easy").is_dir(), reason=f"EuRoC data not found at {EUROC}")
def test_shipped_tilt_model_needs_the_world_up_of_a_turned_frame():
    """The shipped model on 20 s of MH_01_easy in the ground truth's frame (up = +z), and in a frame turned
    by 25° about x: told the up (`open(..., world_up=)`), it gives the same orientations turned; not told,
    the feedback pulls the state towards the wrong up."""
    from service.core.engine import Engine
    from service.core.models import load_model
    from service.core.streaming import Samples
    from service.formats.euroc import load_sequence

    lm = load_model("tilt-accel")
    a = align_sequence(load_sequence(EUROC / "MH_01_easy")).head(20.0)
    b = tilt.closed_form_bias(a, 2.0)
    stream = Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    w = quat.exp_rotvec(np.radians([25.0, 0.0, 0.0]))
    eng = Engine(lm)
    q0 = a.quat_gt_wxyz[0]
    base, told, untold = eng.run([q0, quat.multiply(w, q0), quat.multiply(w, q0)], [stream] * 3, [b] * 3,
                                 [None, quat.rotate(w, [0.0, 0.0, 1.0]), None])
    assert np.max(quat.distance_deg(told.quat_wxyz, quat.multiply(w[None], base.quat_wxyz))) < 1e-3
    drift = quat.distance_deg(untold.quat_wxyz, quat.multiply(w[None], base.quat_wxyz))
    assert drift[-1] > 5.0  # k = 0.1 rad/s for 20 s towards an up 25° off
