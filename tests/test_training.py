"""OriNet training code: windows, model, schedule, checkpoints, the train loop (tiny configs, synthetic data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from service import paths
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.errors import ConfigError, ModelError
from training.config import ModelConfig, TrainConfig, model_config
from training.networks.model import (
    aggregate,
    build_model,
    fit_gate_weights,
    load_checkpoint,
    save_checkpoint,
)
from training.networks.train import DropoutScheduler, teacher_forced_table_iv, train_run
from training.networks.windows import (
    Segment,
    WindowSet,
    dqnet_pairs,
    fit_scaling,
    sensor_noise_density,
    split_train_validation,
)

pytestmark = pytest.mark.torch
torch.set_num_threads(1)  # the machine's cores are shared (a training may run beside the tests)
N = 11
EUROC = paths.euroc_root()


def synthetic_sequence(k: int = 400, seed: int = 0, name: str = "SYN") -> AlignedSequence:
    """A smooth rotation at ~200 Hz with timestamp jitter; ground truth = exact integration of the gyro."""
    rng = np.random.default_rng(seed)
    t_ns = np.cumsum(np.r_[0, 5_000_000 + rng.integers(-20_000, 20_000, k - 1)]).astype(np.int64) + 10**18
    ts = (t_ns - t_ns[0]) * 1e-9
    gyro = np.stack([0.8 * np.sin(2.1 * ts), 0.5 * np.cos(1.3 * ts), 0.3 + 0.2 * np.sin(0.7 * ts)], axis=1)
    q0 = quat.normalize(np.array([0.3, -0.5, 0.6, 0.55]))
    q = quat.integrate_gyro(q0, gyro[:-1], np.diff(t_ns) * 1e-9)
    return AlignedSequence(name, t_ns, gyro, np.tile([0.0, 0.0, 9.81], (k, 1)), q)


def tiny_cfg(**kw) -> ModelConfig:
    kw.setdefault("dropout", 0.0)
    return model_config("tiny", **kw)


def batch_tensors(ws: WindowSet, idx, flip=None) -> dict:
    return {k: torch.from_numpy(v) for k, v in ws.gather(np.asarray(idx), flip).items()}


# --- windows -------------------------------------------------------------------------------------


def test_window_convention_matches_the_documented_indices():
    seq = synthetic_sequence(60)
    ws = WindowSet([(seq, Segment("SYN", 0, 60))])
    assert len(ws) == 60 - N  # starts s = 1 … K − N
    b = ws.gather(np.array([0, 7]))
    s = 8  # window 7 starts at step s = 8
    assert b["gyro_t"].shape == (2, N, 3) and b["dt_s"].shape == (2, N, 1) and b["q_prev"].shape == (2, 4)
    np.testing.assert_allclose(b["gyro_t"][1], seq.gyro_rad_s[s:s + N], rtol=1e-6)
    np.testing.assert_allclose(b["gyro_prev"][1], seq.gyro_rad_s[s - 1:s + N - 1], rtol=1e-6)
    np.testing.assert_allclose(b["dt_s"][1, :, 0], (seq.t_ns[s:s + N] - seq.t_ns[s - 1:s + N - 1]) * 1e-9, rtol=1e-6)
    np.testing.assert_allclose(b["q_prev"][1], seq.quat_gt_wxyz[s - 1], rtol=1e-6)
    np.testing.assert_allclose(b["target"][1], seq.quat_gt_wxyz[s:s + N] - seq.quat_gt_wxyz[s - 1:s + N - 1], atol=1e-8)


def test_flip_augmentation_negates_state_and_targets_only():
    seq = synthetic_sequence(80)
    ws = WindowSet([(seq, Segment("SYN", 0, 80))])
    idx = np.array([3, 4, 20])
    a = ws.gather(idx)
    b = ws.gather(idx, flip=np.array([True, False, True]))
    np.testing.assert_array_equal(b["q_prev"][[0, 2]], -a["q_prev"][[0, 2]])
    np.testing.assert_array_equal(b["target"][[0, 2]], -a["target"][[0, 2]])
    np.testing.assert_array_equal(b["q_prev"][1], a["q_prev"][1])
    for key in ("gyro_t", "gyro_prev", "dt_s"):
        np.testing.assert_array_equal(a[key], b[key])
    # the flipped window is a valid window of the track −q: Q_{s−1} + Σ ΔQ stays on it
    np.testing.assert_allclose(b["q_prev"][0] + b["target"][0].sum(0), -seq.quat_gt_wxyz[3 + N], atol=1e-6)


def test_train_validation_split_is_the_tail_with_no_shared_sample():
    seqs = [synthetic_sequence(400, 0, "A"), synthetic_sequence(200, 1, "B")]
    tr, va = split_train_validation(seqs, 0.15)
    assert [(s.start, s.stop) for _, s in tr] == [(0, 340), (0, 170)]
    assert [(s.start, s.stop) for _, s in va] == [(340, 400), (170, 200)]
    wt, wv = WindowSet(tr), WindowSet(va)
    assert len(wt) == (340 - N) + (170 - N) and len(wv) == (60 - N) + (30 - N)
    # every window touches samples s−1 … s+N−1 of its own segment only (A: 0..339, then B: 340..509)
    for (lo, hi), (first, last) in zip(wt.segments, [(0, 339), (340, 509)]):
        touched = wt.starts[lo:hi, None] + np.arange(-1, N)[None, :]
        assert touched.min() == first and touched.max() == last
    # the validation windows are those of the tails: their Q_{s−1} is sample cut + s − 1 of the sequence
    np.testing.assert_allclose(wv.gather(np.array([0]))["q_prev"][0], seqs[0].quat_gt_wxyz[340], rtol=1e-6)


def test_dqnet_pairs_take_estimate_k_from_window_m_minus_n_plus_1_plus_k():
    seq = synthetic_sequence(40)
    ws = WindowSet([(seq, Segment("SYN", 0, 40))])
    w = len(ws)
    # encode (window, position) in the fake predictions
    pred = np.zeros((w, N, 4), np.float32)
    pred[..., 0] = np.arange(w)[:, None]
    pred[..., 1] = np.arange(N)[None, :]
    est, tgt = dqnet_pairs(pred, ws)
    assert est.shape == (w - N + 1, N, 4) and tgt.shape == (w - N + 1, 4)
    # first pair: the step that window N−1 starts with; estimate 0 from window 0 at its last position
    np.testing.assert_array_equal(est[0, :, 0], np.arange(N))
    np.testing.assert_array_equal(est[0, :, 1], np.arange(N)[::-1])
    step = ws.starts[N - 1]
    np.testing.assert_allclose(tgt[0], seq.quat_gt_wxyz[step] - seq.quat_gt_wxyz[step - 1], atol=1e-7)


def test_fit_scaling_uses_mean_dt_as_scale_and_rms_of_targets():
    seq = synthetic_sequence(300)
    ws = WindowSet([(seq, Segment("SYN", 0, 300))])
    sc = fit_scaling(ws)
    assert sc["dt_mean_s"] == pytest.approx(0.005, rel=1e-2) and sc["dt_std_s"] == sc["dt_mean_s"]
    dq = np.diff(seq.quat_gt_wxyz, axis=0)[: 300 - 1]
    np.testing.assert_allclose(sc["dq_scale"], np.sqrt(np.mean(dq**2, axis=0)), rtol=0.05)
    assert ws.sample_rate_hz() == pytest.approx(200.0, rel=1e-2)


def test_sensor_yaml_noise_density_is_read(tmp_path):
    (tmp_path / "S1" / "mav0" / "imu0").mkdir(parents=True)
    (tmp_path / "S1" / "mav0" / "imu0" / "sensor.yaml").write_text(
        "sensor_type: imu\ngyroscope_noise_density: 1.6968e-04   # [ rad / s / sqrt(Hz) ]\n")
    assert sensor_noise_density(tmp_path, ["S1"]) == pytest.approx(1.6968e-4)
    assert sensor_noise_density(tmp_path, ["S2"]) is None


# --- model ---------------------------------------------------------------------------------------


def test_shapes_and_accel_switch():
    seq = synthetic_sequence(60)
    for use_accel in (False, True):
        cfg = tiny_cfg(use_accel=use_accel)
        model, dqnet = build_model(cfg)
        model.eval()
        b = batch_tensors(WindowSet([(seq, Segment("SYN", 0, 60))], with_accel=use_accel), [0, 1, 2])
        dq = model(b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"], b.get("accel"))
        assert dq.shape == (3, N, 4)
        assert dqnet(dq).shape == (3, 4)
        assert len(model.channel_lstms()) == (5 if use_accel else 4)
    with pytest.raises(ModelError, match="accel"):
        model(b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"])


def test_gradients_reach_all_four_channels():
    seq = synthetic_sequence(60)
    cfg = tiny_cfg().with_scaling(fit_scaling(WindowSet([(seq, Segment("SYN", 0, 60))])))
    model, _ = build_model(cfg)
    b = batch_tensors(WindowSet([(seq, Segment("SYN", 0, 60))]), np.arange(16))
    loss = ((model(b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"]) - b["target"]) ** 2).mean()
    loss.backward()
    for name, lstm in model.channel_lstms().items():
        g = sum(float(p.grad.abs().sum()) for p in lstm.parameters())
        assert g > 0, f"no gradient in channel {name}"


def test_noise_and_dropout_only_in_train_mode():
    seq = synthetic_sequence(60)
    model, _ = build_model(tiny_cfg(noise_std_rad_s=0.1, dropout=0.2))
    b = batch_tensors(WindowSet([(seq, Segment("SYN", 0, 60))]), [0, 1])
    args = (b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"])
    model.eval()
    assert torch.equal(model(*args), model(*args))
    model.train()
    assert not torch.equal(model(*args), model(*args))
    model.set_dropout(0.05)
    assert model.dropout == pytest.approx(0.05)


@pytest.mark.slow
def test_tiny_model_overfits_a_few_windows():
    seq = synthetic_sequence(60)
    ws = WindowSet([(seq, Segment("SYN", 0, 60))])
    cfg = tiny_cfg().with_scaling(fit_scaling(ws))
    torch.manual_seed(0)
    model, _ = build_model(cfg)
    b = batch_tensors(ws, np.arange(0, 40, 5))
    scale = torch.tensor(cfg.dq_scale)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)

    def loss_fn():
        return torch.mean(((model(b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"]) - b["target"]) / scale) ** 2)

    first = loss_fn().detach().item()
    for _ in range(100):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    assert loss_fn().detach().item() < first / 10


def test_checkpoint_reloads_to_identical_outputs(tmp_path):
    seq = synthetic_sequence(60)
    ws = WindowSet([(seq, Segment("SYN", 0, 60))])
    cfg = tiny_cfg(variant="residual").with_scaling(fit_scaling(ws))
    model, dqnet = build_model(cfg)
    with torch.no_grad():  # move the zero-initialised layers off zero so the test can tell weights apart
        for p in list(model.parameters()) + list(dqnet.parameters()):
            p.add_(0.01 * torch.randn_like(p))
    model.eval()
    dqnet.eval()
    tc = TrainConfig(preset="tiny", sequences=("SYN",))
    state = {"gate_weights": {"w1": 0.3, "w2": 0.7}, "gate_default": "weighting",
             "training": {"sequences": ["SYN"], "epochs": 3, "minutes": 0.1, "seed": 0, "noise_density": 1e-4}}
    path = tmp_path / "ck.pt"
    save_checkpoint(path, model, dqnet, cfg, tc.to_dict(), state)
    m2, d2, cfg2, tc2, st2 = load_checkpoint(path)
    assert cfg2 == cfg and TrainConfig.from_dict(tc2) == tc and st2["gate_weights"] == {"w1": 0.3, "w2": 0.7}
    b = batch_tensors(ws, [0, 5, 9])
    args = (b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"])
    with torch.no_grad():
        assert torch.equal(model(*args), m2(*args))
        assert torch.equal(dqnet(model(*args)), d2(m2(*args)))
    # a run written before `stop_when_schedule_done` was retired still loads (and so resumes)
    assert TrainConfig.from_dict({**tc.to_dict(), "stop_when_schedule_done": True}) == tc
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="cannot be read"):
        load_checkpoint(tmp_path / "bad.pt")


def test_residual_variant_at_init_is_exact_integration():
    seq = synthetic_sequence(80)
    ws = WindowSet([(seq, Segment("SYN", 0, 80))])
    model, dqnet = build_model(tiny_cfg(variant="residual").with_scaling(fit_scaling(ws)))
    model.eval()
    idx = np.array([0, 13, 50])
    b = batch_tensors(ws, idx)
    with torch.no_grad():
        dq = model(b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"]).numpy().astype(float)
    for row, i in enumerate(idx):
        s = ws.starts[i]
        q0 = seq.quat_gt_wxyz[s - 1].astype(np.float32).astype(float)  # what the window carries
        ref = quat.integrate_gyro(q0, seq.gyro_rad_s[s - 1:s + N - 1], np.diff(seq.t_ns[s - 1:s + N]) * 1e-9)
        np.testing.assert_allclose(dq[row], np.diff(ref, axis=0), atol=1e-6)
        # and, the ground truth being exact integration, equal to the targets
        np.testing.assert_allclose(dq[row], b["target"][row].numpy(), atol=1e-6)
    # residual ΔQ_Net starts as the average gate
    est = torch.randn(4, N, 4) * 1e-3
    np.testing.assert_allclose(dqnet(est).detach().numpy(), est.mean(1).numpy(), atol=1e-9)


def test_gate_weights_closed_form_and_aggregate():
    rng = np.random.default_rng(1)
    est = rng.normal(size=(50, N, 4))
    avg = est.mean(1)
    net = rng.normal(size=(50, 4))
    target = 0.7 * avg + 0.3 * net
    w1, w2 = fit_gate_weights(avg, net, target)
    assert (w1, w2) == (pytest.approx(0.7), pytest.approx(0.3))
    np.testing.assert_allclose(aggregate(est, net, "weighting", w1, w2), target)
    np.testing.assert_allclose(aggregate(est, net, "average"), avg)
    assert fit_gate_weights(avg, net, net + (net - avg)) == (pytest.approx(0.0), pytest.approx(1.0))  # clipped
    with pytest.raises(ConfigError):
        aggregate(est, net, "median")


def test_teacher_forced_table_iv_is_zero_for_exact_integration_and_grows_with_scale():
    seq = synthetic_sequence(200)
    cfg = tiny_cfg(variant="residual")
    model, _ = build_model(cfg)
    mae, rmse = teacher_forced_table_iv(model, [seq])
    assert mae < 1e-6 and rmse < 1e-6
    # a model that outputs zero increments: each window's error is minus its ground-truth |ΔQ|
    # (windows start at s = 1, so the N-step sums of ‖ΔQ‖ over steps 1 … K−1 are all the windows)
    gt = np.linalg.norm(np.diff(seq.quat_gt_wxyz, axis=0), axis=1)
    lengths = np.convolve(gt, np.ones(N), "valid")[: 200 - N]
    model2, _ = build_model(tiny_cfg())
    with torch.no_grad():
        model2.fc2.weight.zero_()
        model2.fc2.bias.zero_()
    mae2, rmse2 = teacher_forced_table_iv(model2, [seq])
    assert mae2 == pytest.approx(lengths.mean(), rel=1e-4)
    assert rmse2 == pytest.approx(np.sqrt(np.mean(lengths**2)), rel=1e-4)


# --- schedule ------------------------------------------------------------------------------------


def test_dropout_schedule_steps_down_to_zero_and_never_below():
    s = DropoutScheduler(start=0.25, step=0.05, patience=3)
    assert s.p == 0.25
    s.update(1.0, 1)  # improvement (from inf)
    for e in range(2, 4):
        assert not s.update(1.0, e) and s.p == 0.25
    assert s.update(1.0, 4) and s.p == pytest.approx(0.20)
    s.update(0.5, 5)  # an improvement resets the count
    assert not s.update(0.6, 6) and not s.update(0.6, 7) and s.p == pytest.approx(0.20)
    seen = [s.p]
    e = 8
    while not s.done:
        s.update(0.6, e)
        e += 1
        seen.append(s.p)
        assert e < 100
    assert [round(x, 2) for x in dict.fromkeys(seen)] == [0.20, 0.15, 0.10, 0.05, 0.0]
    assert min(seen) == 0.0 and s.steps[-1][1] == 0.0 and len(s.steps) == 5
    s.update(0.6, e)
    assert s.p == 0.0
    s2 = DropoutScheduler(start=0.25, step=0.05, patience=3)
    s2.load_state_dict(s.state_dict())
    assert s2.state_dict() == s.state_dict()


# --- the run -------------------------------------------------------------------------------------


def write_euroc(root: Path, seq: AlignedSequence) -> None:
    imu = root / seq.name / "mav0" / "imu0"
    gt = root / seq.name / "mav0" / "state_groundtruth_estimate0"
    imu.mkdir(parents=True)
    gt.mkdir(parents=True)
    rows = [f"{t},{g[0]:.17g},{g[1]:.17g},{g[2]:.17g},0.0,0.0,9.81" for t, g in zip(seq.t_ns, seq.gyro_rad_s)]
    (imu / "data.csv").write_text("#timestamp [ns],wx,wy,wz,ax,ay,az\n" + "\n".join(rows) + "\n")
    rows = [f"{t},0,0,0,{q[0]:.17g},{q[1]:.17g},{q[2]:.17g},{q[3]:.17g}" for t, q in zip(seq.t_ns, seq.quat_gt_wxyz)]
    (gt / "data.csv").write_text("#timestamp,px,py,pz,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")


@pytest.mark.slow
def test_train_run_writes_checkpoints_report_and_resumes(tmp_path):
    data = tmp_path / "euroc"
    for i, name in enumerate(["TR_A", "TR_B", "TE_C"]):
        write_euroc(data, synthetic_sequence(300, i, name))
    (data / "split.json").write_text(json.dumps({"train": ["TR_A", "TR_B"], "test": ["TE_C"]}))
    tc = TrainConfig(preset="tiny", epochs=3, batch_size=32, batches_per_epoch=2, dqnet_epochs=2, patience=2)
    out = tmp_path / "run"
    rep = train_run(out, data, tc, progress=False)
    assert rep["epochs"] == 3 and len(rep["history"]) == 3
    assert (out / "report.png").stat().st_size > 0
    saved = json.loads((out / "report.json").read_text())
    assert saved["training"]["sequences"] == ["TR_A", "TR_B"]
    assert saved["training"]["sample_rate_hz"] == pytest.approx(200.0, rel=1e-2)
    assert saved["model_config"]["noise_std_rad_s"] == pytest.approx(1.6968e-4 * np.sqrt(saved["training"]["sample_rate_hz"]))
    assert set(saved["test_table_iv"]["teacher_forced_windows"]["per_sequence"]) == {"TE_C"}
    *_, st = load_checkpoint(out / "best.pt")
    assert st["gate_default"] == "weighting" and set(st["gate_weights"]) == {"w1", "w2"}
    assert st["training"]["seed"] == 0 and st["stage"] == "done"
    # resume with a larger epoch limit continues the count from last.pt
    rep2 = train_run(out, data, TrainConfig(preset="tiny", epochs=5), resume=True, progress=False, eval_test=False)
    assert rep2["epochs"] == 5 and [h["epoch"] for h in rep2["history"]] == [1, 2, 3, 4, 5]
    assert rep2["history"][:3] == rep["history"]
    assert rep2["train_config"]["batch_size"] == 32  # the stored run's settings, not the new defaults
    with pytest.raises(ConfigError, match="test list"):
        train_run(tmp_path / "r2", data, TrainConfig(preset="tiny", sequences=("TE_C",)), progress=False)


@pytest.mark.slow
@pytest.mark.skipif(not (EUROC / "MH_01_easy").is_dir(), reason="EuRoC data not present")
def test_real_euroc_windows_scale_and_rate():
    from service.core.alignment import align_sequence
    from service.formats.euroc import load_sequence

    seq = align_sequence(load_sequence(EUROC / "MH_01_easy"))
    ws = WindowSet([(seq, Segment(seq.name, 0, 4000))])
    assert ws.sample_rate_hz() == pytest.approx(200.0, rel=1e-3)
    sc = fit_scaling(ws)
    # increments at 200 Hz: |ΔQ| ≈ |ω|·T/2, a few 1e-4 per component for a slowly moving MAV
    assert 1e-5 < max(sc["dq_scale"]) < 1e-2
    # the targets sum back to the ground truth: Q_{s−1} + Σ ΔQ = Q at the window's last step
    b = ws.gather(np.array([100]))
    np.testing.assert_allclose(b["q_prev"][0] + b["target"][0].sum(0), seq.quat_gt_wxyz[101 + N - 1], atol=1e-5)


@pytest.mark.slow
def test_a_resumed_run_has_the_weights_of_an_uninterrupted_one(tmp_path):
    """Stopped after 2 epochs (its stage 2 run, as when the time budget ends it), resumed to 4: the LSTM's
    weights, the losses of every epoch and the optimizer's step count are those of a run of 4 epochs."""
    data = tmp_path / "euroc"
    for i, name in enumerate(["TR_A", "TR_B"]):
        write_euroc(data, synthetic_sequence(300, i, name))
    (data / "split.json").write_text(json.dumps({"train": ["TR_A", "TR_B"], "test": []}))
    tc = {"preset": "tiny", "batch_size": 32, "batches_per_epoch": 3, "dqnet_epochs": 2, "patience": 50}
    whole = train_run(tmp_path / "whole", data, TrainConfig(epochs=4, **tc), progress=False, eval_test=False)
    train_run(tmp_path / "parts", data, TrainConfig(epochs=2, **tc), progress=False, eval_test=False)
    parts = train_run(tmp_path / "parts", data, TrainConfig(epochs=4, **tc), resume=True, progress=False,
                      eval_test=False)
    assert [h["train_loss"] for h in parts["history"]] == pytest.approx(
        [h["train_loss"] for h in whole["history"]], abs=1e-6)
    a, *_ = load_checkpoint(tmp_path / "whole" / "last.pt")
    b, *_ = load_checkpoint(tmp_path / "parts" / "last.pt")
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_allclose(sb[k].numpy(), sa[k].numpy(), atol=1e-6, err_msg=k)
    assert whole["training"]["completed"] is False and whole["training"]["epochs"] == 4


@pytest.mark.slow
def test_checkpoints_carried_to_another_folder_resume_the_run(tmp_path):
    """`training.carry save` then `restore` into an empty run folder: `--resume` goes on from there, with
    last.pt kept in parts and joined back byte for byte, best.pt's weights intact and its optimizer state
    dropped."""
    from training import carry

    data = tmp_path / "euroc"
    for i, name in enumerate(["TR_A", "TR_B"]):
        write_euroc(data, synthetic_sequence(300, i, name))
    (data / "split.json").write_text(json.dumps({"train": ["TR_A", "TR_B"], "test": []}))
    tc = {"preset": "tiny", "batch_size": 32, "batches_per_epoch": 2, "dqnet_epochs": 1, "patience": 50}
    train_run(tmp_path / "run", data, TrainConfig(epochs=2, **tc), progress=False, eval_test=False)
    last = (tmp_path / "run" / "last.pt").read_bytes()
    part_bytes = len(last) // 3 + 1  # three parts, as the paper-size run's 35 MB last.pt is kept in 16 MiB parts
    carry.save(tmp_path / "run", tmp_path / "keep", part_bytes=part_bytes)
    kept = sorted(p.name for p in (tmp_path / "keep").iterdir())
    assert kept == ["best.pt", "last.pt.0", "last.pt.1", "last.pt.2"], kept
    assert all((tmp_path / "keep" / f"last.pt.{k}").stat().st_size <= part_bytes for k in range(3))
    carry.restore(tmp_path / "keep", tmp_path / "moved")
    assert (tmp_path / "moved" / "last.pt").read_bytes() == last
    a, *_, sa = load_checkpoint(tmp_path / "run" / "best.pt")
    b, *_, sb = load_checkpoint(tmp_path / "moved" / "best.pt")
    assert "optimizer" in sa and "optimizer" not in sb
    for k, v in a.state_dict().items():
        np.testing.assert_array_equal(b.state_dict()[k].numpy(), v.numpy())
    rep = train_run(tmp_path / "moved", data, TrainConfig(epochs=3, **tc), resume=True, progress=False,
                    eval_test=False)
    assert [h["epoch"] for h in rep["history"]] == [1, 2, 3]
