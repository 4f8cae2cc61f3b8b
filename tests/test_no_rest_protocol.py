"""The IMU alone from its first sample: the `none` protocol of `orinet evaluate`, the card's `imu` block
that tells a model its IMU's typical bias, and `orinet estimate` on a recording with no rest.

Simulated recordings with a known constant bias: with the bias known to the model (its card's
`imu.gyro_bias_rad_s.mean`), `none` must run the model with exactly that bias, and the calibrated
classical filters with exactly zero."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.core import catalogue
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.imu_profile import ImuProfile, profile
from service.core.models import read_card
from service.core.segment import WORLD_UP_NONE, Calibration, Protocol, calibrate
from service.errors import ConfigError, ModelError
from service.workflows import estimation, evaluation

REPO = Path(__file__).resolve().parents[1]
BIAS = (0.004, -0.012, 0.031)  # rad/s: not EuRoC's, so nothing can come from a default


def _recording(seed: int, rest_s: float = 1.0, bias=BIAS, duration_s: float = 20.0):
    return sim.simulate(sim.SmoothMotion(rest_s=rest_s), duration_s=duration_s, rate_hz=200.0,
                        gyro_bias_rad_s=bias, seed=seed, name=f"SIM_{seed}")


def test_profile_measures_the_bias_rate_and_noise_of_known_recordings():
    biases = [(0.004, -0.012, 0.031), (0.006, -0.010, 0.029)]
    seqs = [align_sequence(_recording(seed, rest_s=3.0, bias=b)) for seed, b in zip((1, 2), biases)]
    block = profile(seqs, sensor="simulated")
    # the closed form over a whole recording recovers its constant bias to the noise's mean: σ·√(f_s)/√K
    np.testing.assert_allclose(block["gyro_bias_rad_s"]["mean"], np.mean(biases, axis=0), atol=2e-4)
    np.testing.assert_allclose(block["gyro_bias_rad_s"]["min"], np.min(biases, axis=0), atol=2e-4)
    np.testing.assert_allclose(block["gyro_bias_rad_s"]["max"], np.max(biases, axis=0), atol=2e-4)
    assert block["sample_rate_hz"] == pytest.approx(200.0, rel=1e-6)
    # per-axis white noise: density·√f_s (ADIS16448's density, the simulator's default)
    assert block["gyro_noise_rad_s"] == pytest.approx(sim.ADIS16448_GYRO_NOISE_DENSITY * np.sqrt(200.0), rel=0.15)
    assert block["recordings"] == ["SIM_1", "SIM_2"]
    p = ImuProfile.from_card_block(block)
    np.testing.assert_array_equal(p.gyro_bias_mean_rad_s, block["gyro_bias_rad_s"]["mean"])


@pytest.mark.parametrize(("change", "message"), [
    ({"sample_rate_hz": 0}, "imu.sample_rate_hz must be a positive number"),
    ({"gyro_bias_rad_s": {"mean": [0, 0], "min": [0, 0, 0], "max": [0, 0, 0]}},
     "imu.gyro_bias_rad_s.mean must be 3 finite numbers"),
    ({"gyro_bias_rad_s": {"mean": [0, 0, 0], "min": [1, 0, 0], "max": [0, 0, 0]}},
     "imu.gyro_bias_rad_s.min must not exceed max"),
    ({"gyro_noise_rad_s": -1}, "imu.gyro_noise_rad_s must be a number ≥ 0 or null"),
])
def test_a_malformed_imu_block_is_refused_naming_the_field(tmp_path, change, message):
    folder = tmp_path / "m"
    shutil.copytree(REPO / "models" / "learned-recipe", folder)
    doc = json.loads((folder / "model.json").read_text(encoding="utf-8"))
    doc["imu"] = {"sample_rate_hz": 200.0, "gyro_bias_rad_s": {"mean": [0, 0, 0], "min": [0, 0, 0], "max": [0, 0, 0]},
                  **change}
    (folder / "model.json").write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(ModelError, match=message.replace("(", r"\(")):
        read_card(folder)


def test_the_none_calibration_measures_nothing():
    a = align_sequence(_recording(3))
    cal = calibrate(a, Protocol.NONE, 2.0)
    np.testing.assert_array_equal(cal.gyro_bias_rad_s, np.zeros(3))
    np.testing.assert_array_equal(cal.world_up, WORLD_UP_NONE)
    assert cal.samples == 0 and cal.describe() == "none: no bias measured"


@pytest.fixture
def models_with_imu(tmp_path, monkeypatch) -> Path:
    """A models folder holding a copy of the shipped classical card, with an `imu` block whose mean bias
    is this module's BIAS."""
    models = tmp_path / "models"
    folder = models / "knows-its-imu"
    shutil.copytree(REPO / "models" / "learned-recipe", folder)
    doc = json.loads((folder / "model.json").read_text(encoding="utf-8"))
    doc["name"] = "knows-its-imu"
    doc["imu"] = {"sensor": "simulated", "sample_rate_hz": 200.0,
                  "gyro_bias_rad_s": {"mean": list(BIAS), "min": list(BIAS), "max": list(BIAS)}}
    doc.pop("metrics", None)
    (folder / "model.json").write_text(json.dumps(doc), encoding="utf-8")
    (models / "DEFAULT").write_text("knows-its-imu\n", encoding="utf-8")
    monkeypatch.setenv("ORINET_MODELS_DIR", str(models))
    return models


def test_evaluate_none_runs_the_model_with_its_imu_bias_and_the_filters_with_zero(models_with_imu):
    seq = _recording(4, rest_s=0.0)
    a = align_sequence(seq)
    res = evaluation.evaluate([seq], ["orinet:knows-its-imu", "sins-tilt"], 2.0, calibration="none",
                              models_dir=models_with_imu)
    card = read_card(models_with_imu / "knows-its-imu")
    method, gains = card.protocol_classical(True)  # what it runs when nothing is measured (its `none` method)
    assert method == "sins-tilt-vqf-bias"  # the shipped card's (the learned filter on VQF's bias)
    expected_model = catalogue.run_offline(method, a, 2.0, gains, calibration=Calibration(
        Protocol.NONE, np.asarray(BIAS), WORLD_UP_NONE, int(a.t_ns[0]), int(a.t_ns[0])))
    expected_zero = catalogue.run_offline("sins-tilt", a, 2.0, catalogue.gains_for(catalogue.get("sins-tilt"),
                                                                               catalogue.load_tuned_gains()),
                                          calibration=calibrate(a, Protocol.NONE, 2.0))
    np.testing.assert_allclose(res.estimates[seq.name]["orinet:knows-its-imu"], expected_model, atol=1e-12)
    np.testing.assert_allclose(res.estimates[seq.name]["sins-tilt"], expected_zero, atol=1e-12)
    rows = {r["method"]: r for r in res.rows if r["sequence"] == seq.name}
    assert rows["orinet:knows-its-imu"]["calibration"] == "none"
    assert rows["sins-tilt"]["calibration"] == "none"
    # knowing the bias is what keeps the heading: 20 s at 31 mrad/s of z bias is ~35° for the filter
    assert rows["orinet:knows-its-imu"]["theta_d_mean_deg"] < 1.0
    assert rows["sins-tilt"]["theta_d_mean_deg"] > 5.0


def test_estimate_without_a_rest_is_not_an_error_and_uses_the_cards_bias(models_with_imu):
    seq = _recording(5, rest_s=0.0)
    res = estimation.estimate(seq.imu, method="orinet", rest="auto")
    np.testing.assert_array_equal(res.gyro_bias_rad_s, np.asarray(BIAS))
    assert any("no rest found" in w and "imu.gyro_bias_rad_s.mean" in w for w in res.warnings)
    none = estimation.estimate(seq.imu, method="orinet", rest="none")
    np.testing.assert_array_equal(none.gyro_bias_rad_s, np.asarray(BIAS))
    np.testing.assert_array_equal(none.quat_wxyz, res.quat_wxyz)  # auto without a rest is none
    assert not any("found no rest" in w for w in none.warnings)
    assert "rest: none (no bias measured: the model's typical bias of its IMU)" in none.header_lines()
    # a catalogue filter knows no IMU: bias 0, said in the warning
    vqf = estimation.estimate(seq.imu, method="vqf", rest="auto")
    np.testing.assert_array_equal(vqf.gyro_bias_rad_s, np.zeros(3))
    assert any("this method knows no IMU bias" in w for w in vqf.warnings)


def test_the_shipped_default_knows_its_imus_bias():
    card = read_card(REPO / "models" / (REPO / "models" / "DEFAULT").read_text(encoding="utf-8").strip())
    imu = card.imu
    assert imu is not None and imu.sample_rate_hz == pytest.approx(200.0, rel=1e-3)
    # EuRoC's ADIS16448 on the training flights: z bias 76–82 mrad/s, y 21–25
    assert 0.075 < imu.gyro_bias_mean_rad_s[2] < 0.082 and 0.020 < imu.gyro_bias_mean_rad_s[1] < 0.025
    assert np.all(imu.gyro_bias_min_rad_s <= imu.gyro_bias_mean_rad_s)
    assert np.all(imu.gyro_bias_mean_rad_s <= imu.gyro_bias_max_rad_s)


def test_a_given_bias_is_used_as_it_is_and_a_bad_one_is_refused(models_with_imu):
    seq = _recording(6, rest_s=3.0)
    raw = estimation.estimate(seq.imu, method="orinet", bias="0,0,0")
    np.testing.assert_array_equal(raw.gyro_bias_rad_s, np.zeros(3))
    given = estimation.estimate(seq.imu, method="orinet", rest="none", bias="0.001,-0.002,0.003")
    np.testing.assert_array_equal(given.gyro_bias_rad_s, [0.001, -0.002, 0.003])
    for bad in ("1,2", "a,b,c", "0,0,nan"):
        with pytest.raises(ConfigError, match="expected three finite numbers"):
            estimation.estimate(seq.imu, method="orinet", bias=bad)
