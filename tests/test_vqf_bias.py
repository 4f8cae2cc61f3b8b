"""`sins-tilt-vqf-bias` (`service.core.vqf_bias`): the tilt integration on the gyro less VQF's running bias,
against the two filters run by hand; stream = offline in any chunking and across a snapshot; its gains
checked; and the recipe's `learned-filter-vqf-bias` candidate built from the learned filter's and the tuned
VQF's folds, offered under `none` only."""

from __future__ import annotations

import numpy as np
import pytest

from service.api.runtime import snapshot
from service.core import catalogue
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.integrators import TiltCorrectedIntegrator, TiltParams
from service.core.library_filters import VqfStreamer
from service.core.segment import Protocol, calibrate
from service.core.streaming import Emitted, Samples
from service.core.types import median_dt_s
from service.core.vqf_bias import VqfBiasedTilt
from service.errors import ConfigError
from training.filters import recipe

TILT = {"gain_rad_s": 0.09, "tau_s": 0.05, "gate_sigma_m_s2": 0.8}
VQF = {"tauAcc": 10.0, "biasSigmaInit": 0.05, "biasSigmaMotion": 0.03, "biasForgettingTime": 30.0}
GAINS = {**TILT, **{"vqf_" + k: v for k, v in VQF.items()}}
B_TRUE = np.array([0.004, -0.003, 0.006])


@pytest.fixture(scope="module")
def rec():
    return align_sequence(sim.simulate(sim.SmoothMotion(rest_s=2.0), duration_s=40.0, rate_hz=100.0, seed=11,
                                       gyro_bias_rad_s=tuple(B_TRUE)))


def _samples(a, i=0, j=None):
    return Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j])


def test_the_integrator_takes_the_gyro_less_what_vqf_held_before_each_sample(rec):
    """By hand: VQF on ω − b gives its estimate after each sample; sample k of the integrator is ω_k − b − b̂_{k−1}
    (b̂ zero before VQF's first update), its own bias zero; the composed streamer equals that to the bit."""
    a, b, up = rec, np.array([0.001, 0.002, -0.001]), np.array([0.0, 0.0, 1.0])
    period = median_dt_s(a.t_ns)
    _, held = VqfStreamer(a.quat_gt_wxyz[0], b, sample_period_s=period, **VQF).push_with_bias(_samples(a))
    est = held - b
    assert np.array_equal(est[0], np.zeros(3)) and np.abs(est[-1]).max() > 1e-3  # VQF moved the bias
    before = np.vstack([np.zeros(3), est[:-1]])
    want = TiltCorrectedIntegrator(a.quat_gt_wxyz[0], None, up, TiltParams(**TILT)).push(
        Samples(a.t_ns, a.gyro_rad_s - b - before, a.accel_m_s2)).quat_wxyz
    got = VqfBiasedTilt(a.quat_gt_wxyz[0], b, up, vqf_sample_period_s=period, **GAINS).push(_samples(a)).quat_wxyz
    assert np.array_equal(got, want)


def test_with_vqf_estimating_nothing_it_is_sins_tilt_with_the_bias(rec):
    a, b, up = rec, B_TRUE + 0.002, np.array([0.0, 0.0, 1.0])
    frozen = {**GAINS, "vqf_motionBiasEstEnabled": False, "vqf_restBiasEstEnabled": False}
    got = VqfBiasedTilt(a.quat_gt_wxyz[0], b, up, **frozen).push(_samples(a)).quat_wxyz
    want = TiltCorrectedIntegrator(a.quat_gt_wxyz[0], b, up, TiltParams(**TILT)).push(_samples(a)).quat_wxyz
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_vqfs_bias_brings_a_wrong_constant_toward_the_recordings_own(rec):
    """Started 8 mrad/s off on z, VQF's estimate moves toward the true bias, and the composed filter beats
    sins-tilt with the same constant by a wide margin."""
    a = rec
    wrong = B_TRUE + np.array([0.0, 0.0, 0.008])
    cal = calibrate(a, Protocol.NONE, 2.0).with_bias(wrong)
    gains = {**GAINS, "vqf_biasSigmaInit": 0.5, "vqf_biasSigmaMotion": 0.1}
    theta = recipe._theta_mean_deg(catalogue.run_offline("sins-tilt-vqf-bias", a, 2.0, gains, calibration=cal), a)
    plain = recipe._theta_mean_deg(catalogue.run_offline("sins-tilt", a, 2.0, TILT, calibration=cal), a)
    _, held = VqfStreamer(a.quat_gt_wxyz[0], wrong, biasSigmaInit=0.5, biasSigmaMotion=0.1,
                          **{k: v for k, v in VQF.items() if not k.startswith("biasSigma")}).push_with_bias(_samples(a))
    assert np.linalg.norm(held[-1] - B_TRUE) < 0.5 * np.linalg.norm(wrong - B_TRUE)
    assert theta < 0.6 * plain


@pytest.mark.parametrize("first", [1, 2, 777])
def test_stream_equals_offline_in_any_chunking_and_across_a_snapshot(rec, first):
    a, b = rec, B_TRUE + 0.001
    up = calibrate(a, Protocol.GT, 2.0).world_up
    inputs = catalogue.OfflineInputs(a.t_ns, a.gyro_rad_s, a.accel_m_s2, a.quat_gt_wxyz[0], b, up)
    whole = catalogue.get("sins-tilt-vqf-bias").run(inputs, GAINS)
    period = median_dt_s(a.t_ns)

    def make():
        return catalogue.get("sins-tilt-vqf-bias").stream(a.quat_gt_wxyz[0], b, up, vqf_sample_period_s=period, **GAINS)

    st, parts, i = make(), [], 0
    rng = np.random.default_rng(first)
    while i < first:
        j = min(first, i + int(rng.integers(1, 40)))
        parts.append(st.push(_samples(a, i, j)))
        i = j
    state, replay = snapshot.encode_state(st)
    assert not replay
    back = snapshot.overlay(make(), snapshot.loads(snapshot.dumps({"version": snapshot.VERSION, "s": state}))["s"])
    while i < len(a.t_ns):
        j = min(len(a.t_ns), i + int(rng.integers(1, 40)))
        parts.append(back.push(_samples(a, i, j)))
        i = j
    assert np.array_equal(Emitted.concat(parts).quat_wxyz, whole)


def test_its_gains_are_checked():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match=r"unknown sins-tilt-vqf-bias parameter\(s\) \['tauAcc'\].*vqf_tauAcc"):
        VqfBiasedTilt(q0, None, None, tauAcc=3.0)
    with pytest.raises(ConfigError, match=r"takes no \['gyro_matrix'\]"):
        VqfBiasedTilt(q0, None, None, vqf_gyro_matrix=[1, 0, 0, 0, 1, 0, 0, 0, 1])
    with pytest.raises(ConfigError, match="vqf: the library rejected the gains"):
        VqfBiasedTilt(q0, None, None, vqf_notAGain=1.0)
    with pytest.raises(ConfigError, match="the bias series is VQF's own"):
        VqfStreamer(q0, None, gyro_offset_rad_s=[0.0, 0.0, 0.001]).push_with_bias(
            Samples(np.array([0, 10_000_000]), np.zeros((2, 3)), np.tile([0.0, 0.0, 9.81], (2, 1))))


def test_the_recipe_candidate_takes_each_fold_from_the_learned_filter_and_the_tuned_vqf(rec):
    seqs = [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=20.0, rate_hz=50.0, seed=30 + i,
                                        gyro_bias_rad_s=tuple(B_TRUE + 0.002 * i), name=f"R{i}")) for i in range(3)]
    names = [a.name for a in seqs]
    filt = recipe.CandidateResult(recipe.LEARNED_FILTER, True, dict.fromkeys(names, 1.0),
                                  {n: {"method": "sins-tilt", "gains": {**TILT, "gain_rad_s": 0.05 + 0.01 * k}}
                                   for k, n in enumerate(names)}, {"method": "sins-tilt", "gains": TILT})
    tuned = recipe.CandidateResult(recipe.NONE_TUNED, False, dict.fromkeys(names, 1.0),
                                   {n: {"method": "vqf-calibrated", "gains": {**VQF, "tauAcc": 3.0 * (k + 1)}}
                                    for k, n in enumerate(names)}, {"method": "vqf-calibrated", "gains": VQF})
    biases = recipe.fold_no_rest_biases(seqs)
    res = recipe.vqf_bias_candidate(filt, tuned, seqs, 2.0, biases, lambda _m: None)
    assert res.name == recipe.VQF_BIAS_FILTER and res.learned and res.extra == {"only_under": "none"}
    assert res.final == {"method": "sins-tilt-vqf-bias", "gains": GAINS}
    for k, a in enumerate(seqs):
        gains = {**TILT, "gain_rad_s": 0.05 + 0.01 * k, **{"vqf_" + g: v for g, v in VQF.items()}, "vqf_tauAcc": 3.0 * (k + 1)}
        assert res.chosen[a.name] == {"method": "sins-tilt-vqf-bias", "gains": gains}
        cal = calibrate(a, Protocol.NONE, 2.0).with_bias(biases[a.name])
        want = recipe._theta_mean_deg(catalogue.run_offline("sins-tilt-vqf-bias", a, 2.0, gains, calibration=cal), a)
        assert res.folds[a.name] == pytest.approx(want, abs=1e-12)


@pytest.mark.slow
def test_the_recipe_offers_it_under_none_only(monkeypatch):
    monkeypatch.setattr(recipe, "NONE_TUNED_GRID", {"tauAcc": [10.0], "biasSigmaInit": [0.05], "biasSigmaMotion": [0.03],
                                                    "biasForgettingTime": [30.0], "motionBiasEstEnabled": [True]})
    seqs = [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=12.0, rate_hz=50.0, seed=50 + i,
                                        gyro_bias_rad_s=tuple(B_TRUE + 0.002 * i), name=f"R{i}")) for i in range(3)]
    names: list[str] = []
    seen_classical: list[set] = []
    choose = recipe.choose_for_none

    def spy(results, folds, seqs_, calib, biases, calibrated_classical, winner, log):
        seen_classical.append(set(calibrated_classical))
        return choose(results, folds, seqs_, calib, biases, calibrated_classical, winner, log)

    monkeypatch.setattr(recipe, "choose_for_none", spy)
    rec = recipe.run_recipe(seqs, classical=("vqf-calibrated",), uncalibrated={}, learned_iterations=1,
                            log=lambda _m: None, done=names.append)
    # the tuned VQF is a calibrated classical candidate of the none choice; the learned filter on its bias is not
    assert seen_classical == [{"vqf-calibrated", recipe.NONE_TUNED}]
    c = rec["candidates"][recipe.VQF_BIAS_FILTER]
    assert c["only_under"] == "none" and c["final"]["method"] == "sins-tilt-vqf-bias"
    assert recipe.VQF_BIAS_FILTER not in rec["validation"] and recipe.VQF_BIAS_FILTER in rec["validation_none"]
    # a learned candidate of that choice: the rule's reference is a calibrated classical one, and it is
    # eligible only below −2 paired standard errors against it
    noise = rec["none_choice"]["noise"]
    assert noise["reference"] in ("vqf-calibrated", recipe.NONE_TUNED)
    mine = noise["candidates"][recipe.VQF_BIAS_FILTER]
    assert mine["eligible"] == (mine["diff_deg"] < -noise["z"] * mine["diff_se_deg"])
    assert len(names) == recipe.candidate_count(classical=("vqf-calibrated",), uncalibrated={}, learned_iterations=1)
    assert recipe.VQF_BIAS_FILTER in names


def test_samples_refused_change_nothing(rec):
    """Samples out of order or without the accelerometer are refused (SessionError) and the stream goes on as if
    they had never come, equal to the offline run."""
    from service.errors import SessionError

    a, b, up = rec, B_TRUE, np.array([0.0, 0.0, 1.0])
    period = median_dt_s(a.t_ns)
    whole = VqfBiasedTilt(a.quat_gt_wxyz[0], b, up, vqf_sample_period_s=period, **GAINS).push(_samples(a)).quat_wxyz
    st = VqfBiasedTilt(a.quat_gt_wxyz[0], b, up, vqf_sample_period_s=period, **GAINS)
    head = st.push(_samples(a, 0, 500))
    with pytest.raises(SessionError):
        st.push(_samples(a, 400, 600))  # before the last sample
    with pytest.raises(SessionError):
        st.push(Samples(a.t_ns[500:600], a.gyro_rad_s[500:600], None))
    tail = st.push(_samples(a, 500))
    assert np.array_equal(Emitted.concat([head, tail]).quat_wxyz, whole)
