"""The recipe's `bias-prior` candidate (`training.filters.recipe.bias_prior_candidate`): the best calibrated
classical filter with its `gt` bias shrunk toward the IMU's learned constant, the weight chosen on held-out
recordings. Where the calibration window measures the bias badly and the IMU's bias is the same in every
recording, it trusts the constant and wins; where every recording has its own bias and the window measures
it well, it keeps the window (weight 1: the base itself). The exported card runs the blend under `gt` only."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.segment import BiasPrior, Protocol, calibrate
from training.filters.recipe import (
    BIAS_PRIOR_INNER,
    BIAS_PRIOR_WEIGHTS,
    bias_prior_candidate,
    classical_candidate,
)

QUIET = lambda _m: None


def _raw(biases, noise_density):
    return [sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=40.0, rate_hz=50.0, seed=80 + i,
                         gyro_bias_rad_s=tuple(b), noise_density=noise_density, name=f"R{i}")
            for i, b in enumerate(biases)]


def _recs(biases, noise_density):
    return [align_sequence(s) for s in _raw(biases, noise_density)]


def _on_disk(raw, root):
    """The recordings written as an ASL root (for `orinet export`'s check) and aligned."""
    for r in raw:
        sim.write_asl(r, root / r.name)
    return root, [align_sequence(r) for r in raw]


def _base_and_prior(seqs):
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    base = classical_candidate("sins-tilt", seqs, cals, 2.0, QUIET, grid={"gain_rad_s": [0.05]})
    return base, bias_prior_candidate([base], seqs, cals, 2.0, QUIET)


def test_the_blend_by_hand():
    p = BiasPrior(0.25, np.array([0.0, 0.0, 0.08]))
    np.testing.assert_allclose(p.blend(np.array([0.004, -0.004, 0.04])), [0.001, -0.001, 0.07], atol=1e-15)
    cal = calibrate(_recs([(0.0, 0.0, 0.04)], 0.0)[0], Protocol.GT, 2.0)
    assert cal.with_bias_prior(p).gyro_bias_rad_s == pytest.approx(p.blend(cal.gyro_bias_rad_s), abs=1e-15)
    none = calibrate(_recs([(0.0, 0.0, 0.04)], 0.0)[0], Protocol.NONE, 2.0)
    assert none.with_bias_prior(p) is none  # only `gt` is blended


def test_a_noisy_window_and_one_bias_for_the_imu_trusts_the_constant():
    # 30× the ADIS16448's gyro noise: a 2 s window's mean is off by ~3.6 mrad/s, the 40 s constant by ~0.8
    seqs = _recs([(-0.002, 0.02, 0.076)] * 4, 30 * sim.ADIS16448_GYRO_NOISE_DENSITY)
    base, prior = _base_and_prior(seqs)
    weights = [c["bias_prior"]["weight"] for c in prior.chosen.values()]
    assert max(weights) <= 0.25 and prior.final["bias_prior"]["weight"] <= 0.25, weights
    np.testing.assert_allclose(prior.final["bias_prior"]["bias_rad_s"], [-0.002, 0.02, 0.076], atol=1.5e-3)
    assert prior.mean_deg < 0.8 * base.mean_deg, (prior.mean_deg, base.mean_deg)  # measured 2.01° against 2.92°
    assert prior.learned and set(prior.folds) == {a.name for a in seqs}


def test_a_bias_of_its_own_in_each_recording_and_a_good_window_keeps_the_window():
    spread = [(-0.002 + 0.004 * i, 0.02 - 0.003 * i, 0.07 + 0.005 * i) for i in range(4)]
    seqs = _recs(spread, sim.ADIS16448_GYRO_NOISE_DENSITY)
    base, prior = _base_and_prior(seqs)
    assert all(c["bias_prior"]["weight"] == 1.0 for c in prior.chosen.values())
    assert prior.folds == base.folds  # weight 1: the base's own held-out runs


def test_three_recordings_at_least():
    seqs = _recs([(0.0, 0.0, 0.07)] * 2, sim.ADIS16448_GYRO_NOISE_DENSITY)
    assert _base_and_prior(seqs)[1] is None
    assert BIAS_PRIOR_WEIGHTS[-1] == 1.0  # the base itself is always a choice


def test_a_bias_prior_winner_exports_a_card_that_blends_under_gt_only(tmp_path, monkeypatch):
    from export.classical import export_classical
    from service.workflows import model_runs
    from training.filters.recipe import write_classical

    raw = _raw([(-0.002, 0.02, 0.076)] * 3, 30 * sim.ADIS16448_GYRO_NOISE_DENSITY)
    root, seqs = _on_disk(raw, tmp_path / "data")
    _base, prior = _base_and_prior(seqs)
    recipe = {"winner": "bias-prior", "learned": True, "candidates": {"bias-prior": prior.to_dict()},
              "recordings": [a.name for a in seqs], "calib_seconds": 2.0, "seconds": 1.0,
              "rest_bias_offset": {}}
    run = tmp_path / "RUN"
    write_classical(run, {**recipe, "record": {"winner": "bias-prior", "learned": True}}, 50.0)
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path / "models"))
    # the export's own check runs the folder on R0 against the method with the blended bias: equal
    res = export_classical(run, tmp_path / "models" / "bp", euroc_root=root, parity_sequence="R0")
    assert res.parity["classical_vs_folder"] == 0.0
    card = res.card
    assert card.learned and card.bias_prior is not None
    assert card.bias_prior.weight == prior.final["bias_prior"]["weight"]
    x = seqs[0]
    gains = prior.final["gains"]
    want_cal = calibrate(x, Protocol.GT, 2.0).with_bias_prior(card.bias_prior)
    want = catalogue.run_offline("sins-tilt", x, 2.0, gains, calibration=want_cal)
    got = model_runs.run_model("orinet:bp", [x], 2.0)[0]
    np.testing.assert_array_equal(got, want)
    plain = catalogue.run_offline("sins-tilt", x, 2.0, gains)  # the window's bias alone
    err = lambda e: float(np.mean(quat.distance_deg(e, x.quat_gt_wxyz)))
    assert err(got) < err(plain)


def test_orinet_train_writes_a_bias_prior_winner_as_a_classical_folder(tmp_path, monkeypatch):
    """`recipe_run` with `bias-prior` as the winner writes classical.json with the prior (not a tilt
    checkpoint), and `orinet export` turns it into a card that carries it."""
    from export.classical import export_classical
    from training.filters import recipe as rc

    raw = _raw([(-0.002, 0.02, 0.076)] * 3, 30 * sim.ADIS16448_GYRO_NOISE_DENSITY)
    root, seqs = _on_disk(raw, tmp_path / "data")
    base, prior = _base_and_prior(seqs)

    def fake_run_recipe(seqs_, calib_seconds, **_kw):
        return {"winner": "bias-prior", "learned": True, "validation": {"bias-prior": prior.mean_deg},
                "validation_rest": {}, "validation_none": {}, "rank": "gt", "rule": "test", "noise": {},
                "not_run": [], "rest_bias_offset": {"learned": False}, "recordings": [a.name for a in seqs_],
                "calib_seconds": calib_seconds, "seconds": 1.0,
                "candidates": {"bias-prior": prior.to_dict(), "sins-tilt": base.to_dict()}}

    monkeypatch.setattr(rc, "run_recipe", fake_run_recipe)
    report = rc.recipe_run(tmp_path / "RUN", root, [r.name for r in raw], progress=False)
    assert report["checkpoints"]["best"].endswith("classical.json")
    res = export_classical(tmp_path / "RUN", tmp_path / "models" / "bp", euroc_root=root, parity_sequence="R1")
    assert res.card.bias_prior is not None and res.card.learned
    assert res.card.bias_prior.to_dict() == prior.final["bias_prior"]


def test_the_weights_inner_choice_is_capped_so_the_cost_stays_flat(monkeypatch):
    """13 recordings: six folds, each choosing w on at most three other recordings (4 weights each; w = 1
    reuses the base's own run), then the held-out ones, then the final choice: at most 6·4·3 + 13 + 4·3 runs."""
    from training.filters import recipe as rc

    seqs = [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=6.0, rate_hz=50.0, seed=90 + i,
                                        name=f"R{i}")) for i in range(13)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    base = classical_candidate("sins-tilt", seqs, cals, 2.0, QUIET, grid={"gain_rad_s": [0.05]})
    calls = []
    real = catalogue.run_offline
    monkeypatch.setattr(rc.catalogue, "run_offline", lambda *a, **k: calls.append(1) or real(*a, **k))
    prior = bias_prior_candidate([base], seqs, cals, 2.0, QUIET)
    assert BIAS_PRIOR_INNER == 3
    assert prior is not None and len(calls) <= 6 * 4 * 3 + 13 + 4 * 3, len(calls)
    assert len(calls) >= 6 * 4 * 3  # every fold did choose


def test_no_fold_sees_its_own_bias():
    """Distinct biases: each held-out recording runs with the mean bias of the recordings outside its fold."""
    biases = [np.array([0.001 * i, -0.002 * i, 0.07 + 0.003 * i]) for i in range(4)]
    seqs = _recs(biases, sim.ADIS16448_GYRO_NOISE_DENSITY)
    _base, prior = _base_and_prior(seqs)
    for i, a in enumerate(seqs):
        want = np.mean([b for k, b in enumerate(biases) if k != i], axis=0)
        np.testing.assert_allclose(prior.chosen[a.name]["bias_prior"]["bias_rad_s"], want, atol=2e-4)


def test_the_card_blends_under_gt_and_leaves_rest_and_none_alone(tmp_path, monkeypatch):
    """The exported card's bias, per protocol: `gt` the blend, `rest` the rest's own, `none` the card's
    constant (its imu block), on a recording with a rest."""
    from export.classical import export_classical
    from service.workflows import model_runs
    from training.filters.recipe import write_classical

    raw = [sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=40.0, rate_hz=50.0, seed=95 + i,
                        gyro_bias_rad_s=(-0.002, 0.02, 0.076), noise_density=15 * sim.ADIS16448_GYRO_NOISE_DENSITY,
                        name=f"R{i}") for i in range(3)]  # 15×: still a rest by the rest finder's thresholds
    root, seqs = _on_disk(raw, tmp_path / "data")
    _base, prior = _base_and_prior(seqs)
    prior.final["bias_prior"]["weight"] = 0.25  # whatever was chosen: a blend that differs from both ends
    recipe = {"winner": "bias-prior", "learned": True, "candidates": {"bias-prior": prior.to_dict()},
              "recordings": [a.name for a in seqs], "calib_seconds": 2.0, "seconds": 1.0, "rest_bias_offset": {}}
    write_classical(tmp_path / "RUN", {**recipe, "record": {"winner": "bias-prior", "learned": True}}, 50.0, root)
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path / "models"))
    card = export_classical(tmp_path / "RUN", tmp_path / "models" / "bp", euroc_root=root, parity_sequence="R0").card
    x = seqs[1]
    got = {p: model_runs.run_model_detailed("orinet:bp", [x], 2.0, protocol=p).gyro_biases_rad_s[0]
           for p in ("gt", "rest", "none")}
    np.testing.assert_allclose(got["gt"], card.bias_prior.blend(calibrate(x, Protocol.GT, 2.0).gyro_bias_rad_s), atol=1e-15)
    np.testing.assert_allclose(got["rest"], calibrate(x, Protocol.REST, 2.0).gyro_bias_rad_s, atol=1e-15)
    np.testing.assert_allclose(got["none"], card.no_rest_bias_rad_s, atol=1e-15)
    assert not np.allclose(got["gt"], calibrate(x, Protocol.GT, 2.0).gyro_bias_rad_s)
