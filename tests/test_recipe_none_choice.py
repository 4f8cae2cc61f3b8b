"""The rule applied per protocol (`training.filters.recipe.choose_for_none`) and a card that runs another
method when nothing is measured (`classical.none`, `ModelCard.none_classical`): the `none` pieces against
the same runs made by hand, the choice on recordings with a known answer, the card's block carried from the
run to the folder, and every path (`orinet evaluate`'s model runs, the Python API, `orinet estimate`)
running the `none` method with the card's constant exactly when nothing is measured."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.models import read_card
from service.core.segment import Protocol, calibrate
from service.errors import ModelError
from training.filters.recipe import (
    choose_for_none,
    classical_candidate,
    fold_no_rest_biases,
    none_scores,
    piece_scores,
    write_classical,
)


def _rec(i: int, bias, seconds: float = 50.0, noise: float = 0.0):
    return align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=seconds, rate_hz=50.0, seed=80 + i,
                                       gyro_bias_rad_s=tuple(bias), noise_density=noise, accel_noise_density=noise,
                                       name=f"R{i}"))


B_IMU = np.array([-0.004, 0.021, 0.076])
QUIET = lambda _m: None
# a card's `none` methods: VQF from the constant, and the tilt integration on VQF's bias (a recipe's two)
NONE_METHODS = [("vqf-calibrated", {"tauAcc": 3.0, "motionBiasEstEnabled": True}),
                ("sins-tilt-vqf-bias", {"gain_rad_s": 0.08, "gate_sigma_m_s2": 0.8, "vqf_tauAcc": 3.0,
                                        "vqf_biasSigmaInit": 0.05, "vqf_biasSigmaMotion": 0.03})]


def test_none_pieces_run_with_the_folds_constant_from_each_pieces_first_state():
    seqs = [_rec(i, B_IMU, seconds=90.0, noise=sim.ADIS16448_GYRO_NOISE_DENSITY) for i in range(3)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    sins = classical_candidate("sins-tilt", seqs, cals, 2.0, QUIET)
    biases = fold_no_rest_biases(seqs)
    got = piece_scores(sins, seqs, 2.0, protocol=Protocol.NONE, no_rest_biases=biases)
    from training.filters.recipe import pieces

    for a in seqs:
        ps = pieces(a)
        assert len(got[a.name]) == len(ps) == 2  # 90 s: 40 s and 50 s (a last piece under 20 s joins the one before)
        for piece, v in zip(ps, got[a.name], strict=True):
            cal = calibrate(piece, Protocol.NONE, 2.0).with_bias(biases[a.name])
            est = catalogue.run_offline("sins-tilt", piece, 2.0, sins.chosen[a.name], calibration=cal)
            np.testing.assert_allclose(est[0], piece.quat_gt_wxyz[0], atol=1e-12)  # its own first state
            assert v == pytest.approx(float(np.mean(quat.distance_deg(est, piece.quat_gt_wxyz))), abs=1e-12)
    with pytest.raises(Exception, match="no-rest biases"):
        piece_scores(sins, seqs, 2.0, protocol=Protocol.NONE)


def test_under_none_the_best_calibrated_classical_filter_with_the_constant_beats_an_uncalibrated_one():
    """One IMU, the same 76 mrad/s in every recording: with the fold's constant `sins-tilt` is near the
    truth; plain `vqf` (no calibration, its own bias estimation) cannot learn a bias that large in 50 s.
    The rule's reference is `sins-tilt`, it ranks first under `none` too: it runs there, and as it is
    also the overall winner the card needs no `none` block."""
    seqs = [_rec(i, B_IMU, noise=sim.ADIS16448_GYRO_NOISE_DENSITY) for i in range(3)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    sins = classical_candidate("sins-tilt", seqs, cals, 2.0, QUIET)
    vqf = classical_candidate("vqf", seqs, cals, 2.0, QUIET, grid={"tauAcc": [3.0], "motionBiasEstEnabled": [True]})
    biases = fold_no_rest_biases(seqs)
    folds = {r.name: none_scores(r, seqs, 2.0, biases) for r in (sins, vqf)}
    choice = choose_for_none([sins, vqf], folds, seqs, 2.0, biases, {"sins-tilt"}, sins, QUIET)
    assert choice["winner"] == "sins-tilt" and choice["same_as_winner"] and not choice["learned"]
    assert choice["noise"]["reference"] == "sins-tilt"
    assert not choice["noise"]["candidates"]["vqf"]["eligible"]
    assert choice["noise"]["pieces"] == 3  # three recordings of 50 s: one piece each (the last 10 s join the first 40)
    # the winner elsewhere: the `none` choice differs, and the run says so
    other = choose_for_none([sins, vqf], folds, seqs, 2.0, biases, {"sins-tilt"}, vqf, QUIET)
    assert other["winner"] == "sins-tilt" and not other["same_as_winner"]
    assert "runs under none" in other["reason"]


def _run_doc(tmp_path, none_block: bool):
    """A recipe record whose winner is `sins-tilt` and whose `none` choice is `vqf-calibrated` (or the same)."""
    final = {"method": "sins-tilt", "gains": {"gain_rad_s": 0.05}}
    other = {"method": "vqf-calibrated", "gains": {"tauAcc": 3.0, "motionBiasEstEnabled": True}}
    recipe = {"winner": "sins-tilt", "learned": False, "candidates": {"sins-tilt": {"final": final},
                                                                      "vqf-calibrated": {"final": other}},
              "none_choice": {"winner": "vqf-calibrated" if none_block else "sins-tilt", "learned": False,
                              "reason": "under none vqf-calibrated ranked first", "same_as_winner": not none_block}}
    return json.loads(write_classical(tmp_path, recipe, 50.0).read_text())


def test_the_run_carries_the_none_method_only_when_it_differs(tmp_path):
    doc = _run_doc(tmp_path / "a", True)
    assert doc["none"] == {"candidate": "vqf-calibrated", "method": "vqf-calibrated",
                           "gains": {"tauAcc": 3.0, "motionBiasEstEnabled": True},
                           "reason": "under none vqf-calibrated ranked first"}
    assert "none" not in _run_doc(tmp_path / "b", False)


def _card_dir(tmp_path, none_block: dict | None):
    from tests.test_model_card import _card

    card = _card("classical")
    card["classical"] = {"method": "sins-tilt", "gains": {"gain_rad_s": 0.05},
                         **({"none": none_block} if none_block is not None else {})}
    card["imu"] = {"sample_rate_hz": 50.0, "gyro_bias_rad_s": {"mean": list(B_IMU), "min": list(B_IMU - 1e-3),
                                                                "max": list(B_IMU + 1e-3)}}
    d = tmp_path / "m"
    d.mkdir(parents=True)
    (d / "model.json").write_text(json.dumps(card))
    return d


def test_a_card_refuses_a_none_method_it_cannot_run(tmp_path):
    import re

    for k, bad in enumerate(({"method": "no-such"}, {"method": "riann"}, {"gains": {}}, {"method": 3},
                             {"method": "mahony-calibrated"})):  # offline only: not on every path
        d = _card_dir(tmp_path / str(k), bad)
        # the file, the block's rule (`optional none: {method, gains}`) and the value refused
        with pytest.raises(ModelError, match=re.escape("optional none: {method, gains}") + ".*" + re.escape(repr(bad))):
            read_card(d)


@pytest.mark.parametrize(("none_method", "vqf_gains"), NONE_METHODS)
def test_every_path_runs_the_none_method_with_the_constant_exactly_when_nothing_is_measured(tmp_path, monkeypatch, none_method,
                                                                                           vqf_gains):
    from service.workflows.live import Estimator
    from service.workflows.model_runs import run_model

    d = _card_dir(tmp_path, {"method": none_method, "gains": vqf_gains, "reason": "chosen under none"})
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path))
    card = read_card(d)
    assert card.none_classical == (none_method, vqf_gains)
    assert card.protocol_classical(False) == ("sins-tilt", {"gain_rad_s": 0.05})
    a = _rec(1, B_IMU, noise=sim.ADIS16448_GYRO_NOISE_DENSITY)
    nothing = calibrate(a, Protocol.NONE, 2.0).with_bias(B_IMU)
    want_none = catalogue.run_offline(none_method, a, 2.0, vqf_gains, calibration=nothing)
    want_gt = catalogue.run_offline("sins-tilt", a, 2.0, {"gain_rad_s": 0.05}, calibration=calibrate(a, Protocol.GT, 2.0))
    got_none = run_model("orinet:m", [a], 2.0, protocol=Protocol.NONE)[0]
    got_gt = run_model("orinet:m", [a], 2.0, protocol=Protocol.GT)[0]
    np.testing.assert_allclose(got_none, want_none, rtol=0, atol=1e-15)
    np.testing.assert_allclose(got_gt, want_gt, rtol=0, atol=1e-15)
    assert not np.allclose(want_none, want_gt, atol=1e-3)  # two different filters
    # the Python API: nothing measured → the none method with the constant; a bias given → the card's own
    est = Estimator("orinet:m", q0_wxyz=a.quat_gt_wxyz[0])
    np.testing.assert_allclose(est.use_no_rest(), B_IMU, atol=0)
    assert est.running_method == none_method
    np.testing.assert_allclose(est.run(a.t_ns, a.gyro_rad_s, a.accel_m_s2), want_none, rtol=0, atol=1e-12)
    own = Estimator("orinet:m", q0_wxyz=a.quat_gt_wxyz[0], gyro_bias_rad_s=B_IMU)
    assert own.running_method is None
    est.flush()
    with pytest.raises(Exception, match="before the first sample"):
        est.use_no_rest()


@pytest.mark.parametrize(("none_method", "vqf_gains"), NONE_METHODS)
def test_orinet_estimate_with_no_rest_runs_the_none_method_and_says_so(tmp_path, monkeypatch, none_method, vqf_gains):
    from service.core.types import ImuData
    from service.workflows import estimation

    _card_dir(tmp_path, {"method": none_method, "gains": vqf_gains, "reason": "chosen under none"})
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path))
    a = _rec(2, B_IMU, noise=sim.ADIS16448_GYRO_NOISE_DENSITY)
    imu = ImuData(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    q0 = ",".join(repr(float(v)) for v in a.quat_gt_wxyz[0])
    res = estimation.estimate(imu, "orinet:m", init=q0, rest="none")
    nothing = calibrate(a, Protocol.NONE, 2.0).with_bias(B_IMU)
    want = catalogue.run_offline(none_method, a, 2.0, vqf_gains, calibration=nothing)
    np.testing.assert_allclose(res.quat_wxyz, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.gyro_bias_rad_s, B_IMU, atol=0)
    assert any(f"runs {none_method}" in w for w in res.warnings), res.warnings
    # a bias given: the card's own method with it
    given = estimation.estimate(imu, "orinet:m", init=q0, rest="none", bias=",".join(map(str, B_IMU)))
    own = catalogue.run_offline("sins-tilt", a, 2.0, {"gain_rad_s": 0.05},
                                calibration=calibrate(a, Protocol.NONE, 2.0).with_bias(B_IMU))
    # (estimate's sins-tilt and the offline run differ here by up to 2e-5 in a component; the other method differs by > 1e-3)
    np.testing.assert_allclose(given.quat_wxyz, own, rtol=0, atol=1e-4)
    assert np.max(np.abs(given.quat_wxyz - want)) > 1e-3


@pytest.mark.parametrize(("none_method", "vqf_gains"), NONE_METHODS)
def test_a_session_with_nothing_measured_runs_the_none_method_and_one_calibrated_first_its_own(tmp_path, monkeypatch, none_method,
                                                                                               vqf_gains):
    """A session created with nothing measured runs the card's `none` method with the card's constant,
    pushed in uneven chunks equal to that offline run (as `orinet estimate --rest none`); one whose
    calibration comes before its first sample runs the card's own method with that bias."""
    from service.api.runtime.methods import MethodRegistry
    from service.api.runtime.metrics import Metrics
    from service.api.runtime.sessions import SessionStore
    from service.api.settings import Settings
    from service.core.streaming import Emitted, Samples

    _card_dir(tmp_path, {"method": none_method, "gains": vqf_gains, "reason": "chosen under none"})
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path))
    store = SessionStore(Settings(), MethodRegistry(), Metrics())
    a = _rec(3, B_IMU, noise=sim.ADIS16448_GYRO_NOISE_DENSITY)
    chunks = [(0, 1), (1, 11), (11, 700), (700, len(a))]
    nothing = calibrate(a, Protocol.NONE, 2.0).with_bias(B_IMU)
    s = store.build("orinet:m", a.quat_gt_wxyz[0], None, None)
    np.testing.assert_allclose(s.gyro_bias_rad_s, B_IMU, atol=0)
    got = Emitted.concat([s.streamer.push(Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j]))
                          for i, j in chunks]).quat_wxyz
    want = catalogue.run_offline(none_method, a, 2.0, vqf_gains, calibration=nothing)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert s.streamer.running_method == none_method
    first = store.build("orinet:m", a.quat_gt_wxyz[0], None, None)
    first.streamer.set_bias(B_IMU)  # a calibration upload before the first sample
    got = Emitted.concat([first.streamer.push(Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j]))
                          for i, j in chunks]).quat_wxyz
    own = catalogue.run_offline("sins-tilt", a, 2.0, {"gain_rad_s": 0.05}, calibration=nothing)
    np.testing.assert_allclose(got, own, rtol=0, atol=1e-4)
    assert np.max(np.abs(got - want)) > 1e-3


def test_export_none_only_writes_the_block_into_an_existing_card_and_nothing_else(tmp_path, capsys):
    import argparse

    from export.cli import add_arguments, run

    final = {"method": "sins-tilt", "gains": {"gain_rad_s": 0.05}}
    other = {"method": "vqf-calibrated", "gains": {"tauAcc": 3.0, "motionBiasEstEnabled": True}}
    choice = {"winner": "vqf-calibrated", "learned": False, "reason": "under none vqf-calibrated ranked first",
              "same_as_winner": False}
    recipe = {"winner": "sins-tilt", "learned": False, "recordings": ["R0", "R1", "R2"],
              "candidates": {"sins-tilt": {"final": final}, "vqf-calibrated": {"final": other}},
              "none_choice": choice, "record": {"none_choice": choice, "validation_none": {"vqf-calibrated": 1.0}}}
    write_classical(tmp_path / "run", recipe, 50.0)
    d = _card_dir(tmp_path / "models", None)
    before = json.loads((d / "model.json").read_text())
    p = argparse.ArgumentParser()
    add_arguments(p)
    for _ in range(2):  # twice: the same card (the notes are not doubled)
        assert run(p.parse_args([str(tmp_path / "run"), "--out", str(d), "--none-only"])) == 0
    assert "under none it runs vqf-calibrated" in capsys.readouterr().out
    card = read_card(d)
    assert card.none_classical == ("vqf-calibrated", other["gains"])
    assert card.classical == ("sins-tilt", {"gain_rad_s": 0.05})
    after = json.loads((d / "model.json").read_text())
    assert after["notes"].count("When nothing is measured") == 1 and "R0, R1, R2" in after["notes"]
    assert after["training"]["recipe_none"]["choice"]["winner"] == "vqf-calibrated"
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed == {"notes", "training", "classical"}, changed
    # a run whose none winner is the card's own method: the block goes
    recipe["none_choice"] = recipe["record"]["none_choice"] = {**choice, "winner": "sins-tilt"}
    write_classical(tmp_path / "run2", recipe, 50.0)
    run(p.parse_args([str(tmp_path / "run2"), "--out", str(d), "--none-only"]))
    assert read_card(d).none_classical is None
    with pytest.raises(ModelError, match="no choice under none"):
        recipe.pop("none_choice")
        recipe["record"].pop("none_choice")
        write_classical(tmp_path / "run3", recipe, 50.0)
        run(p.parse_args([str(tmp_path / "run3"), "--out", str(d), "--none-only"]))


def test_a_rest_calibrated_after_use_no_rest_measures_the_up_through_the_none_methods_alignment(tmp_path, monkeypatch):
    """`Estimator.use_no_rest()` then `calibrate_rest(...)` before the first sample: the up is measured through
    the `none` method's own R_a (`accel_rotvec_rad`), as the card's own method measures it through its R_a."""
    from service.core.segment import up_at_rest
    from service.workflows.live import Estimator

    rv = [0.05, -0.02, 0.0]
    gains = {**NONE_METHODS[1][1], "accel_rotvec_rad": rv}
    _card_dir(tmp_path, {"method": "sins-tilt-vqf-bias", "gains": gains, "reason": "chosen under none"})
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path))
    q0 = quat.normalize(np.array([0.95, 0.1, -0.2, 0.05]))
    est = Estimator("orinet:m", q0_wxyz=q0)
    est.use_no_rest()
    assert est.running_method == "sins-tilt-vqf-bias"
    n = 100
    accel = np.tile([0.3, -0.2, 9.79], (n, 1))
    est.calibrate_rest(np.arange(n, dtype=np.int64) * 10_000_000, np.tile(B_IMU, (n, 1)), accel)
    want = up_at_rest(accel, q0, np.asarray(rv))
    np.testing.assert_allclose(est.world_up, want, rtol=0, atol=1e-15)
    assert np.linalg.norm(want - up_at_rest(accel, q0, None)) > 0.03  # R_a does move it


def test_under_none_a_learned_first_that_is_no_better_than_one_that_learned_nothing_gives_way_to_it():
    """The rule's last step through `choose_for_none`: `L` (marked learned) runs exactly `sins-tilt`'s folds,
    so both beat the calibrated reference (`madgwick-calibrated` with a gain that trusts the accelerometer
    through the motion) by the same margin, and `L` is given the better whole-recording figure. On the same
    pieces the two differ by 0 ± 0: not below −2 standard errors, so `sins-tilt`, which learned nothing, runs."""
    from dataclasses import replace

    seqs = [_rec(i, B_IMU, noise=sim.ADIS16448_GYRO_NOISE_DENSITY) for i in range(3)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    sins = classical_candidate("sins-tilt", seqs, cals, 2.0, QUIET)
    madg = classical_candidate("madgwick-calibrated", seqs, cals, 2.0, QUIET, grid={"gain": [1.0]})
    biases = fold_no_rest_biases(seqs)
    # the learned filter's form: sins-tilt with gains (here sins-tilt's own, fold by fold)
    learned = replace(sins, name="L", learned=True,
                      chosen={k: {"method": "sins-tilt", "gains": g} for k, g in sins.chosen.items()},
                      final={"method": "sins-tilt", "gains": sins.final})
    folds = {r.name: none_scores(r, seqs, 2.0, biases) for r in (sins, madg)}
    folds["L"] = {k: v - 0.1 for k, v in folds["sins-tilt"].items()}  # ranked first under none
    choice = choose_for_none([madg, sins, learned], folds, seqs, 2.0, biases, {"madgwick-calibrated"}, madg, QUIET)
    nz = choice["noise"]
    assert nz["reference"] == "madgwick-calibrated"
    assert nz["candidates"]["L"]["eligible"] and nz["candidates"]["sins-tilt"]["eligible"], nz
    assert nz["safer"] == {"candidate": "sins-tilt", "diff_deg": 0.0, "diff_se_deg": 0.0, "kept": False}
    assert choice["winner"] == "sins-tilt" and not choice["learned"]
    assert choice["reason"].startswith("under none L (learned) ranked first of the eligible") and \
        "the safer sins-tilt runs under none" in choice["reason"]
