"""Another IMU at another rate: training, export and the engine assume neither 200 Hz nor the ADIS16448.

A user records ASL-format sequences with their own IMU (here simulated at 100 Hz and at 400 Hz, gyro
noise density 5e-4 rad/s/√Hz written into each `sensor.yaml`, a constant bias) and runs
`orinet train`, then `orinet export`, then the engine. What must follow from the data alone:
- the sampling rate comes from the timestamps (f_s = 100 / 400 Hz, not EuRoC's 200 Hz);
- the training noise σ = density · √f_s with the density of `sensor.yaml` (not ADIS16448's
  1.6968e-4), and `--noise-density` overrides the file;
- the dt scaling constant is the mean step T = 1/f_s (0.01 s / 0.0025 s, not the 0.005 s default);
- the exported model runs in the engine at that rate: one unit quaternion per sample on the
  sample's own t_ns, a lag of N−1 samples (so (N−1)/f_s seconds) whatever the rate;
- a residual model whose learned correction is zero (freshly built) reproduces exact gyro
  integration at 400 Hz through the engine, so dt comes from the timestamps end to end.

Run: .venv/bin/python -m pytest tests/test_other_imu.py -q
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.onnx_export import export_run
from service.cli import main as cli_main
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import AlignedSequence, align_sequence
from service.core.engine import Engine
from service.core.models import load_model
from service.core.streaming import Samples
from service.formats.euroc import load_sequence
from service.workflows.model_runs import run_model_detailed
from training.config import ADIS16448_GYRO_NOISE_DENSITY, model_config
from training.networks.model import build_model, load_checkpoint, save_checkpoint
from training.networks.windows import Segment, WindowSet, fit_scaling, sensor_noise_density

pytestmark = [pytest.mark.torch, pytest.mark.slow]

DENSITY = 5e-4  # rad/s/√Hz: the user's gyro, ~3× the ADIS16448's 1.6968e-4
FLAG_DENSITY = 2.5e-4  # rad/s/√Hz: what `--noise-density` says instead of the file
BIAS_RAD_S = (0.012, -0.018, 0.007)  # measured = true + b
TRAIN = ("IMU_A", "IMU_B")
EXTRA = "IMU_C"  # validation-sized extra: the split's test list, the export parity and engine data
N = 11  # window length of every preset


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the machine's cores are shared
    yield
    torch.set_num_threads(before)


def motion(seed: int, rest_s: float = 1.0) -> sim.SmoothMotion:
    """Multi-axis motion after a rest; phases and start attitude vary with the seed."""
    rng = np.random.default_rng(seed)
    q0 = tuple(float(v) for v in quat.normalize(rng.normal(size=4)))
    phase = tuple(tuple(float(v) for v in row) for row in rng.uniform(0.0, 2 * np.pi, size=(2, 3)))
    return sim.SmoothMotion(q0_wxyz=q0, rest_s=rest_s, phase_rad=phase)


def write_imu_root(root: Path, rate_hz: float) -> Path:
    """An EuRoC-like root: two 20 s training sequences, one 6 s extra, split.json, at `rate_hz`."""
    for i, (name, seconds) in enumerate(((TRAIN[0], 20.0), (TRAIN[1], 20.0), (EXTRA, 6.0))):
        seq = sim.simulate(motion(i), seconds, rate_hz, gyro_bias_rad_s=BIAS_RAD_S, noise_density=DENSITY,
                           seed=10 + i, name=name)
        sim.write_asl(seq, root / name, gyro_bias_rad_s=BIAS_RAD_S, noise_density=DENSITY)
    (root / "split.json").write_text(json.dumps({"train": list(TRAIN), "test": [EXTRA]}), encoding="utf-8")
    return root


def orinet(argv: list[str]) -> int:
    """`orinet …` through the real CLI entry point (it rewrites sys.argv: restored afterwards)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["orinet"])
        return cli_main(argv)


def train_argv(root: Path, out: Path, epochs: int, *extra: str) -> list[str]:
    return ["train", "--variant", "paper", "--preset", "tiny", "--data", str(root), "--out", str(out),
            "--epochs", str(epochs),
            "--batch-size", "32", "--batches-per-epoch", "2", "--dqnet-epochs", "1", "--patience", "2",
            "--no-progress", *extra]


@pytest.fixture(scope="module", params=[100.0, 400.0], ids=["100Hz", "400Hz"])
def trained(request, tmp_path_factory) -> dict:
    """The user's root at one rate and an `orinet train` run on it (tiny preset, 2 short epochs)."""
    rate = request.param
    base = tmp_path_factory.mktemp(f"imu{rate:.0f}")
    root = write_imu_root(base / "data", rate)
    run = base / "run"
    assert orinet(train_argv(root, run, 2)) == 0
    return {"rate_hz": rate, "root": root, "run": run, "base": base,
            "report": json.loads((run / "report.json").read_text(encoding="utf-8"))}


# --- training ------------------------------------------------------------------------------------


def test_training_takes_rate_from_timestamps_and_density_from_sensor_yaml(trained):
    rate, rep = trained["rate_hz"], trained["report"]
    assert sensor_noise_density(trained["root"], list(TRAIN)) == DENSITY  # what write_asl put in the file
    tr = rep["training"]
    # t_k = t0 + round(k·1e9/f_s) ns is exact at 100 and 400 Hz, so the median step is exactly 1/f_s
    assert tr["sample_rate_hz"] == pytest.approx(rate, rel=1e-9)
    assert tr["noise_density"] == DENSITY and tr["noise_density_source"] == "sensor.yaml gyroscope_noise_density"
    sigma = DENSITY * np.sqrt(rate)  # 5.000e-3 rad/s at 100 Hz, 1.000e-2 at 400 Hz
    assert rep["model_config"]["noise_std_rad_s"] == pytest.approx(sigma, rel=1e-12)
    assert rep["model_config"]["noise_std_rad_s"] != pytest.approx(ADIS16448_GYRO_NOISE_DENSITY * np.sqrt(200.0))
    # dt scaling: mean and scale are the mean step, 1/f_s
    assert rep["model_config"]["dt_mean_s"] == pytest.approx(1.0 / rate, rel=1e-9)
    assert rep["model_config"]["dt_std_s"] == pytest.approx(1.0 / rate, rel=1e-9)
    assert rep["training"]["sequences"] == list(TRAIN) and rep["epochs"] == 2
    # the test list (the extra) was scored after training, on the user's own data
    assert set(rep["test_table_iv"]["teacher_forced_windows"]["per_sequence"]) == {EXTRA}
    # the checkpoint carries the same numbers (export rebuilds the network from it alone)
    model, _, cfg, tcfg, state = load_checkpoint(trained["run"] / "best.pt")
    assert model.noise_std_rad_s == pytest.approx(sigma, rel=1e-6)
    assert float(model.dt_mean) == pytest.approx(1.0 / rate, rel=1e-6)  # the float32 buffer in the graph
    assert cfg.dt_mean_s == pytest.approx(1.0 / rate, rel=1e-9)
    assert tcfg["sample_rate_hz"] == pytest.approx(rate, rel=1e-9) and tcfg["noise_density"] == DENSITY
    assert state["training"]["noise_std_rad_s"] == pytest.approx(sigma, rel=1e-12)
    assert state["stage"] == "done"


def test_noise_density_flag_overrides_sensor_yaml(tmp_path):
    rate = 100.0
    root = write_imu_root(tmp_path / "data", rate)
    assert sensor_noise_density(root, list(TRAIN)) == DENSITY
    run = tmp_path / "run"
    assert orinet(train_argv(root, run, 1, "--noise-density", str(FLAG_DENSITY), "--no-eval-test")) == 0
    rep = json.loads((run / "report.json").read_text(encoding="utf-8"))
    assert rep["training"]["noise_density"] == FLAG_DENSITY
    assert rep["training"]["noise_density_source"] == "--noise-density"
    assert rep["model_config"]["noise_std_rad_s"] == pytest.approx(FLAG_DENSITY * np.sqrt(rate), rel=1e-12)  # 2.5e-3
    assert rep["training"]["sample_rate_hz"] == pytest.approx(rate, rel=1e-9)
    assert "test_table_iv" not in rep


# --- export and engine ---------------------------------------------------------------------------


def test_export_and_engine_run_at_the_training_rate(trained, monkeypatch):
    rate, root = trained["rate_hz"], trained["root"]
    models = trained["base"] / "models"
    name = f"user-imu-{rate:.0f}hz"
    # parity on the user's own recording at the user's rate (no EuRoC sequence needed)
    res = export_run(trained["run"], models / name, euroc_root=root, parity_sequence=EXTRA)
    assert max(res.parity.values()) <= 1e-5
    card = res.card
    assert card.training["sample_rate_hz"] == pytest.approx(rate, rel=1e-9)
    assert card.training["noise_density"] == DENSITY
    assert card.scaling["dt_mean_s"] == pytest.approx(1.0 / rate, rel=1e-9)
    assert f"{rate:g} Hz" in card.notes and "200 Hz" not in card.notes

    lm = load_model(name, models)
    assert lm.card.training["sample_rate_hz"] == pytest.approx(rate, rel=1e-9) and lm.window_n == N
    seq = align_sequence(load_sequence(root / EXTRA))
    assert len(seq) == int(6.0 * rate) + 1
    # through the service's model runner, the model found by name in ORINET_MODELS_DIR
    monkeypatch.setenv("ORINET_MODELS_DIR", str(models))
    out = run_model_detailed(f"orinet:{name}", [seq], calib_seconds=0.0)
    est = out.estimates[0]
    assert est.shape == (len(seq), 4)
    np.testing.assert_allclose(np.linalg.norm(est, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(est[0], seq.quat_gt_wxyz[0])  # Q_0 = the initial state
    assert out.gate == card.gate_default and np.all(np.isfinite(est))

    # streamed sample by sample: the emitted t_ns are the samples' own, N−1 = 10 samples behind
    engine = Engine(lm)
    s = engine.open(seq.quat_gt_wxyz[0])
    assert s.lag_samples == N - 1
    t_out, q_out = [], []
    for j in range(3 * N):
        em = s.push(Samples(seq.t_ns[j:j + 1], seq.gyro_rad_s[j:j + 1], None))
        t_out.extend(em.t_ns.tolist())
        q_out.extend(em.quat_wxyz)
        latest = max(0, j - (N - 1))
        assert len(t_out) == latest + 1, f"after sample {j}"
        assert t_out[-1] == seq.t_ns[latest]
        if j >= N - 1:  # the lag in time is (N−1)/f_s: 100 ms at 100 Hz, 25 ms at 400 Hz
            assert (seq.t_ns[j] - t_out[-1]) * 1e-9 == pytest.approx((N - 1) / rate, rel=1e-9)
    np.testing.assert_array_equal(t_out, seq.t_ns[: len(t_out)])
    # a state once emitted is final: the same as the offline run's
    np.testing.assert_array_equal(np.array(q_out), est[: len(q_out)])


# --- residual variant at init = exact integration at 400 Hz --------------------------------------


class _TorchFloat64Model:
    """The freshly built torch networks as the engine's WindowModel, in float64 (no float32 cast)."""

    def __init__(self, model, dqnet):
        self.model, self.dqnet = model.double().eval(), dqnet.double().eval()
        self.window_n, self.needs_accel = model.window_n, False
        self.gate_default, self.gate_weights = "weighting", (0.3, 0.7)

    def run_windows(self, gyro_t, gyro_prev, dt_s, q_prev, accel):
        with torch.no_grad():
            return self.model(*(torch.from_numpy(np.asarray(x, dtype=float)) for x in (gyro_t, gyro_prev, dt_s, q_prev))).numpy()

    def run_dqnet(self, dq_estimates):
        with torch.no_grad():
            return self.dqnet(torch.from_numpy(np.asarray(dq_estimates, dtype=float))).numpy()


def _head(seq: AlignedSequence, k: int) -> AlignedSequence:
    return AlignedSequence(seq.name, seq.t_ns[:k], seq.gyro_rad_s[:k], seq.accel_m_s2[:k], seq.quat_gt_wxyz[:k])


def test_residual_at_init_through_the_engine_is_exact_integration_at_400_hz(tmp_path):
    rate = 400.0
    full = align_sequence(sim.simulate(motion(5, rest_s=0.1), 4.0, rate, gyro_bias_rad_s=BIAS_RAD_S, noise_density=DENSITY, seed=5))
    torch.manual_seed(0)
    # scaling as a 400 Hz training would fit it (dt_mean 0.0025 s); the correction's last layers are zero
    cfg = model_config("tiny", variant="residual").with_scaling(fit_scaling(WindowSet([(full, Segment("x", 0, len(full)))])))
    assert cfg.dt_mean_s == pytest.approx(1.0 / rate, rel=1e-9)
    model, dqnet = build_model(cfg)
    assert all(float(p.detach().abs().max()) == 0.0 for p in (model.fc2.weight, model.fc2.bias, dqnet.fc2.weight, dqnet.fc2.bias))
    seq = _head(full, 401)  # 1 s at 400 Hz: 400 steps of T = 2.5 ms
    assert np.all(np.diff(seq.t_ns) == 2_500_000)
    ref = quat.integrate_gyro(seq.quat_gt_wxyz[0], seq.gyro_rad_s[:-1], seq.dt_s)
    # the rate held over a step is ŵ_{t−1}; a 200 Hz dt (5 ms) would turn twice as far
    wrong = quat.integrate_gyro(seq.quat_gt_wxyz[0], seq.gyro_rad_s[:-1], np.full(len(seq) - 1, 0.005))
    assert np.max(np.abs(wrong - ref)) > 1e-2

    # 1) the torch networks themselves, float64, driven by the engine (its dt from t_ns)
    out64 = Engine(_TorchFloat64Model(*build_model(cfg))).run([seq.quat_gt_wxyz[0]], [Samples(seq.t_ns, seq.gyro_rad_s, None)])[0]
    np.testing.assert_array_equal(out64.t_ns, seq.t_ns)
    assert np.max(np.abs(out64.quat_wxyz - ref)) < 1e-6

    # 2) exported to ONNX (float32 inside), loaded torch-free, through the engine and every gate
    torch.manual_seed(0)
    model, dqnet = build_model(cfg)
    state = {"gate_default": "weighting", "gate_weights": {"w1": 0.3, "w2": 0.7}, "stage": "done",
             "training": {"sequences": [], "epochs": 0, "sample_rate_hz": rate, "noise_density": DENSITY}}
    save_checkpoint(tmp_path / "run" / "best.pt", model, dqnet, cfg, {"preset": "tiny"}, state)
    export_run(tmp_path / "run", tmp_path / "models" / "residual-400", real_parity=False)
    lm = load_model("residual-400", tmp_path / "models")
    for gate in ("weighting", "average", "dq_net"):
        out = run_model_detailed("orinet:residual-400", [seq], 0.0, gate=gate, model=lm).estimates[0]
        assert np.max(np.abs(out - ref)) < 1e-6, gate
