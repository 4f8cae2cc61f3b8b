"""Calibrating from a rest, off the server:

- `orinet calibrate SEGMENT --q0 …` with a classical model folder (no ONNX graphs: the default
  `learned-recipe`) calibrates with the closed form (the mean gyro plus the card's learned offset), as a
  classical session does, instead of failing on the GA's missing graphs; `--method ga` is refused for it;
- `Estimator.calibrate_rest` over motion warns (a `UserWarning` and a line in `warnings`), as
  `orinet estimate --rest SECONDS` over motion does, and stays quiet over a rest.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from cli_files import run_cli

from service.core import simulate as sim
from service.core.models import default_model_name, read_card, resolve_model_path
from service.core.segment import rest_bias
from service.formats.euroc import IMU_REL, read_imu_csv
from service.workflows import estimation
from service.workflows.live import Estimator

CLASSICAL_MODEL = "learned-recipe"


@pytest.fixture(scope="module")
def rest_csv(tmp_path_factory) -> Path:
    """A simulated recording with a 3 s rest at its start (level: q0 = 1,0,0,0), its imu0/data.csv."""
    seq = sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=6.0, rate_hz=200.0, seed=5)
    folder = tmp_path_factory.mktemp("rest") / "SIM_REST"
    sim.write_asl(seq, folder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    return folder / IMU_REL


def _card(name: str | None):
    return read_card(resolve_model_path(name))


@pytest.mark.parametrize("model", [CLASSICAL_MODEL, None])
def test_calibrate_with_a_classical_card_uses_the_closed_form(rest_csv, tmp_path, model):
    card = _card(model)
    if card.classical is None:
        pytest.skip(f"the default model {default_model_name()!r} has graphs; the classical case is tested by name")
    out = tmp_path / "bias.json"
    argv = ["calibrate", str(rest_csv), "--q0", "1,0,0,0", "--seconds", "2", "--json", str(out)]
    rc, stdout, err = run_cli(*argv, *(["--model", model] if model else []))
    assert rc == 0, err
    got = json.loads(out.read_text())
    imu = read_imu_csv(rest_csv.read_bytes())[0]
    k = int(np.searchsorted(imu.t_ns, imu.t_ns[0] + 2 * 10**9, side="right"))  # the first 2 s
    at_rest = rest_bias(imu.gyro_rad_s[:k])
    offset = np.asarray(card.rest_bias_offset_rad_s if card.rest_bias_offset_rad_s is not None else np.zeros(3))
    assert got["method"] == "closed-form" and got["model"] == card.name and got["samples"] == k
    np.testing.assert_allclose(got["bias"], at_rest + offset, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.array(got["bias"]), sim.DEFAULT_GYRO_BIAS_RAD_S + offset, atol=2e-3)
    assert "closed-form (at rest)" in stdout
    rc, _, err = run_cli(*argv, "--method", "ga", *(["--model", model] if model else []))
    assert rc == 2 and "no ONNX graphs" in err and "--method closed-form" in err


def test_estimator_calibrate_rest_over_motion_warns_and_over_a_rest_does_not(rest_csv):
    imu = read_imu_csv(rest_csv.read_bytes())[0]
    rng = np.random.default_rng(0)
    t = imu.t_ns[:400]
    moving = 0.08 * rng.standard_normal((400, 3))  # gyro std ≈ 0.14 rad/s (norm over the axes)
    accel = np.tile([0.0, 0.0, 9.81], (400, 1))
    est = Estimator("sins-tilt")
    with pytest.warns(UserWarning, match="does not look like one: gyro std 0.1[0-9]{2} rad/s") as rec:
        est.calibrate_rest(t, moving, accel)
    assert len(rec) == 1
    assert len(est.warnings) == 1 and est.warnings[0] == str(rec[0].message)
    assert "a rest has < 0.04 rad/s and < 0.5 m/s²" in est.warnings[0]
    np.testing.assert_allclose(est.bias_rad_s, moving.mean(axis=0))  # still used, as documented
    # a real rest: no warning (pytest turns any warning into an error here)
    quiet = Estimator("sins-tilt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet.calibrate_rest(imu.t_ns[:400], imu.gyro_rad_s[:400], imu.accel_m_s2[:400])
    assert quiet.warnings == []


def test_estimate_with_a_declared_rest_over_motion_warns_once(rest_csv):
    """`--rest SECONDS` over motion: one warning naming --rest, not a second one from the estimator."""
    imu = read_imu_csv(rest_csv.read_bytes())[0]
    k = int(np.searchsorted(imu.t_ns, imu.t_ns[0] + 35 * 10**8))  # from 3.5 s: in the motion
    res = estimation.estimate(imu.slice(k, len(imu)), "sins-tilt", rest="1.5")
    said = [w for w in res.warnings if "look like one" in w]
    assert len(said) == 1 and said[0].startswith("the first 1.5 s given as the rest do not look like one"), res.warnings
