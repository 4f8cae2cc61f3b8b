"""`vqf-calibrated` with its bias estimation tuned under `none` (`training.filters.recipe.none_tuned_candidate`):
its folds against the same runs made by hand (each inner recording with the constant of the recordings
outside the fold and itself, the held-out one with the fold's constant), and the recipe carrying it into the
`none` choice only, and from there into the run's `none` block."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core import catalogue, imu_profile
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.segment import Protocol, calibrate
from training.filters import recipe
from training.filters.recipe import NONE_TUNED, none_tuned_candidate, run_recipe, write_classical

QUIET = lambda _m: None
B_IMU = np.array([-0.004, 0.021, 0.076])
# the recordings differ in their bias by a few mrad/s, as a real IMU's flights do
OFFSETS = [(0.003, -0.002, 0.0), (-0.002, 0.003, 0.001), (0.0, -0.001, -0.003), (0.001, 0.0, 0.002)]
GRID = {"tauAcc": [10.0], "biasSigmaInit": [0.05, 0.5], "biasSigmaMotion": [0.1], "biasForgettingTime": [30.0, 100.0],
        "motionBiasEstEnabled": [True]}


def _recs(n: int, seconds: float = 30.0):
    return [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=seconds, rate_hz=50.0, seed=90 + i,
                                        gyro_bias_rad_s=tuple(B_IMU + np.array(OFFSETS[i])), name=f"R{i}"))
            for i in range(n)]


def _score(a, gains, bias) -> float:
    cal = calibrate(a, Protocol.NONE, 2.0).with_bias(bias)
    return recipe._theta_mean_deg(catalogue.run_offline("vqf-calibrated", a, 2.0, gains, calibration=cal), a)


def test_each_fold_chooses_on_the_others_with_constants_that_never_saw_the_held_out_recording():
    seqs = _recs(4)
    whole = [imu_profile.whole_recording_bias(a) for a in seqs]
    points = [{"tauAcc": 10.0, "biasSigmaInit": s, "biasSigmaMotion": 0.1, "biasForgettingTime": f,
               "motionBiasEstEnabled": True} for s in (0.05, 0.5) for f in (30.0, 100.0)]
    res = none_tuned_candidate(seqs, 2.0, QUIET, grid=GRID)
    assert res.name == NONE_TUNED and not res.learned and res.extra["only_under"] == "none"
    assert res.extra["grid"] == points
    for i, a in enumerate(seqs):
        others = [j for j in range(4) if j != i]
        # by hand: recording j's constant is the mean whole-recording bias of the two recordings that are
        # neither the held-out one nor j
        inner = [np.mean([_score(seqs[j], p, np.mean([whole[k] for k in range(4) if k not in (i, j)], axis=0))
                          for j in others]) for p in points]
        np.testing.assert_allclose(res.extra["inner_mean_deg"][a.name], inner, rtol=0, atol=1e-12)
        want = points[int(np.argmin(inner))]
        assert res.chosen[a.name] == {"method": "vqf-calibrated", "gains": want}
        fold_bias = np.mean([whole[k] for k in others], axis=0)
        assert res.folds[a.name] == pytest.approx(_score(a, want, fold_bias), abs=1e-12)
    # the final gains: the point best on all recordings, each with its own fold's constant (a card's)
    biases = recipe.fold_no_rest_biases(seqs)
    all_rec = [np.mean([_score(a, p, biases[a.name]) for a in seqs]) for p in points]
    assert res.final == {"method": "vqf-calibrated", "gains": points[int(np.argmin(all_rec))]}


def test_two_recordings_leave_no_recording_to_choose_on():
    assert none_tuned_candidate(_recs(2), 2.0, QUIET, grid=GRID) is None


def test_the_recipe_offers_it_under_none_only_and_the_run_carries_it_where_it_wins(tmp_path, monkeypatch):
    monkeypatch.setattr(recipe, "NONE_TUNED_GRID", GRID)
    seqs = _recs(3, seconds=45.0)
    lines: list[str] = []
    rec = run_recipe(seqs, classical=("vqf-calibrated",), learned=False, uncalibrated={}, log=lines.append)
    assert NONE_TUNED in rec["candidates"] and rec["candidates"][NONE_TUNED]["only_under"] == "none"
    assert NONE_TUNED not in rec["validation"] and NONE_TUNED in rec["validation_none"]
    assert NONE_TUNED in rec["none_choice"]["noise"]["candidates"]
    # the recordings' biases differ from the fold's constant by a few mrad/s: an estimate that moves on a 30 s
    # forgetting time rather than the library's 100 s does better from the constant, and the choice says so
    means = rec["validation_none"]
    assert means[NONE_TUNED] < means["vqf-calibrated"] - 0.5
    assert rec["candidates"][NONE_TUNED]["final"]["gains"]["biasForgettingTime"] == 30.0
    assert rec["none_choice"]["winner"] == NONE_TUNED and not rec["none_choice"]["same_as_winner"]
    assert any(NONE_TUNED in line for line in lines)
    doc = json.loads(write_classical(tmp_path, rec, 50.0).read_text())
    assert doc["none"] == {"candidate": NONE_TUNED, "method": "vqf-calibrated",
                           "gains": rec["candidates"][NONE_TUNED]["final"]["gains"],
                           "reason": rec["none_choice"]["reason"]}
    table = recipe.fold_table(rec)
    row = next(line for line in table.splitlines() if line.startswith(f"| {NONE_TUNED} "))
    # no gt cells (three recordings and the mean, then rest), its none mean last
    assert row == f"| {NONE_TUNED} (chosen under none) | – | – | – | – | – | {means[NONE_TUNED]:.3f} |"


def test_past_six_recordings_a_fold_holds_several_and_none_sees_its_own_bias():
    """Seven recordings: six folds, the first holding R0 and R6; both are scored with the constant of the
    other five, and each chose on those five with constants that leave out the fold and the recording."""
    seqs = [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=50.0, seed=70 + i,
                                        gyro_bias_rad_s=tuple(B_IMU + 1e-3 * i), name=f"R{i}")) for i in range(7)]
    one = {"tauAcc": [10.0], "biasSigmaInit": [0.05], "biasSigmaMotion": [0.1], "biasForgettingTime": [30.0],
           "motionBiasEstEnabled": [True]}
    res = none_tuned_candidate(seqs, 2.0, QUIET, grid=one)
    whole = [imu_profile.whole_recording_bias(a) for a in seqs]
    gains = {k: v[0] for k, v in one.items()}
    for i in (0, 6):
        b = np.mean([whole[k] for k in range(1, 6)], axis=0)
        assert res.folds[seqs[i].name] == pytest.approx(_score(seqs[i], gains, b), abs=1e-12)
        inner = np.mean([_score(seqs[j], gains, np.mean([whole[k] for k in range(1, 6) if k != j], axis=0))
                         for j in range(1, 6)])
        assert res.extra["inner_mean_deg"][seqs[i].name] == pytest.approx([inner], abs=1e-12)
