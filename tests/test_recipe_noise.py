"""The recipe's noise rule (`training.filters.recipe.noise_rule`): held-out recordings scored in pieces, a
learned or uncalibrated candidate eligible only when it beats the best calibrated classical one by more
than `NOISE_Z` paired standard errors. Hand-computed cases for the pieces and the rule; on simulated
recordings with a known answer, the learned VQF is chosen where a gyro scale error is there to learn and
the classical filter where there is none."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.segment import Protocol, calibrate
from service.core.types import GroundTruth, ImuData, Sequence
from service.errors import ConfigError
from training.filters.recipe import (
    LEARNED_FILTER,
    NOISE_Z,
    RECIPE_CLASSICAL,
    RECIPE_UNCALIBRATED,
    CandidateResult,
    _why_not_none,
    candidate_count,
    classical_candidate,
    combined_pieces,
    learned_vqf_candidate,
    noise_rule,
    piece_scores,
    pieces,
    rest_fold_offsets,
    rest_offset,
    run_recipe,
    safer_choice,
)


def _aligned(seconds: float, rate_hz: float = 100.0, seed: int = 1):
    return align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=seconds, rate_hz=rate_hz, seed=seed,
                                       name=f"R{seed}"))


def test_pieces_cut_forty_seconds_and_join_a_short_tail():
    a = _aligned(100.0)  # 0 … 100 s at 100 Hz: 10001 samples
    ps = pieces(a, 40.0)
    assert [p.name for p in ps] == ["R1@0", "R1@1", "R1@2"]  # the 20 s tail is half a piece: kept
    assert [len(p) for p in ps] == [4000, 4000, 2001]
    b = _aligned(95.0)
    assert [len(p) for p in pieces(b, 40.0)] == [4000, 5501]  # a 15 s tail joins the piece before it
    assert sum(len(p) for p in pieces(b, 40.0)) == len(b)
    np.testing.assert_array_equal(pieces(b, 40.0)[1].quat_gt_wxyz[0], b.quat_gt_wxyz[4000])
    assert [len(p) for p in pieces(_aligned(30.0), 40.0)] == [3001]  # shorter than a piece: one


def test_the_rule_by_hand():
    """A: the calibrated reference (mean 1.05°; B is worse). L1 = A + (−0.3, +0.1, −0.2, 0): paired mean
    −0.1°, std (ddof 1) √(0.1/3) = 0.18257, SE 0.091287: −0.1 is not below −2 SE = −0.18257, not eligible.
    L2 = A − (0.3, 0.25, 0.35, 0.3): mean −0.3°, std √(0.005/3) = 0.040825, SE 0.020412: eligible."""
    a = {"r1": [1.0, 1.2], "r2": [1.1, 0.9]}
    scores = {
        "A": a,
        "B": {"r1": [2.0, 2.0], "r2": [2.0, 2.0]},
        "L1": {"r1": [0.7, 1.3], "r2": [0.9, 0.9]},
        "L2": {"r1": [0.7, 0.95], "r2": [0.75, 0.6]},
    }
    out = noise_rule(scores, {"A", "B"}, z=2.0)
    c = out["candidates"]
    assert out["reference"] == "A" and out["pieces"] == 4 and out["z"] == 2.0
    assert c["A"]["mean_deg"] == pytest.approx(1.05) and c["A"]["diff_deg"] == 0.0 and c["A"]["eligible"]
    assert c["A"]["se_deg"] == pytest.approx(np.sqrt(0.05 / 3) / 2)  # deviations ±0.05, ±0.15
    assert c["B"]["eligible"] and c["B"]["diff_deg"] == pytest.approx(0.95)  # calibrated classical: always
    assert c["L1"]["diff_deg"] == pytest.approx(-0.1) and c["L1"]["diff_se_deg"] == pytest.approx(0.0912871, rel=1e-5)
    assert not c["L1"]["eligible"]
    assert c["L2"]["diff_deg"] == pytest.approx(-0.3) and c["L2"]["diff_se_deg"] == pytest.approx(0.0204124, rel=1e-5)
    assert c["L2"]["eligible"]
    # a looser rule admits L1: −0.1 < −1 × 0.0913
    assert noise_rule(scores, {"A", "B"}, z=1.0)["candidates"]["L1"]["eligible"]


def _result(name: str, learned: bool, whole_deg: float) -> CandidateResult:
    return CandidateResult(name, learned, {"r1": whole_deg}, {}, {})


def test_a_learned_winner_gives_way_to_the_safer_one_unless_it_beats_it_beyond_the_noise():
    """A: the calibrated reference; U learned nothing (an uncalibrated filter) and is eligible against A; the
    learned L1 and L2 rank above U on whole recordings. L1 − U = (−0.1, +0.1, −0.05, +0.05): mean 0, std
    (ddof 1) √(0.025/3) = 0.091287, SE 0.045644: not below −2 SE, U ships. L2 − U = −(0.2, 0.25, 0.15, 0.2):
    mean −0.2, std √(0.005/3) = 0.040825, SE 0.020412: L2 ships."""
    scores = {"A": {"r1": [1.0, 1.2], "r2": [1.1, 0.9]},
              "U": {"r1": [0.5, 0.6], "r2": [0.6, 0.5]},
              "L1": {"r1": [0.4, 0.7], "r2": [0.55, 0.55]},
              "L2": {"r1": [0.3, 0.35], "r2": [0.45, 0.3]}}
    a, u = _result("A", False, 1.0), _result("U", False, 0.6)
    l1, l2 = _result("L1", True, 0.5), _result("L2", True, 0.5)
    rule = noise_rule(scores, {"A"})["candidates"]
    assert rule["U"]["eligible"] and rule["L1"]["eligible"] and rule["L2"]["eligible"]
    key = lambda r: r.mean_deg
    ships, safer = safer_choice(l1, [a, u, l1], key, scores)
    assert ships is u and safer["candidate"] == "U" and not safer["kept"]
    assert safer["diff_deg"] == pytest.approx(0.0, abs=1e-12)
    assert safer["diff_se_deg"] == pytest.approx(0.0456435, rel=1e-5)
    ships, safer = safer_choice(l2, [a, u, l2], key, scores)
    assert ships is l2 and safer["kept"] and safer["candidate"] == "U"
    assert safer["diff_deg"] == pytest.approx(-0.2) and safer["diff_se_deg"] == pytest.approx(0.0204124, rel=1e-5)
    # the safer one is the best by the key of those that learned nothing: here A once U is not eligible
    ships, safer = safer_choice(l1, [a, l1], key, scores)
    assert ships is l1 and safer["candidate"] == "A" and safer["kept"]  # L1 − A: mean −0.5, SE 0.054
    # picked by the key, not by the pieces: C is best on the pieces but ranks below U
    c = _result("C", False, 0.9)
    ships, safer = safer_choice(l1, [a, c, u, l1], key, {**scores, "C": {"r1": [0.2, 0.2], "r2": [0.2, 0.2]}})
    assert ships is u and safer["candidate"] == "U"
    # a winner that learned nothing, or no safer one eligible: nothing to compare
    assert safer_choice(u, [a, u, l1], key, scores) == (u, None)
    assert safer_choice(l1, [l1], key, scores) == (l1, None)


def test_the_rule_refuses_unequal_pieces_and_a_set_without_a_calibrated_classical_candidate():
    with pytest.raises(ConfigError, match="different pieces"):
        noise_rule({"A": {"r1": [1.0, 2.0]}, "L": {"r1": [1.0]}}, {"A"})
    with pytest.raises(ConfigError, match="calibrated classical"):
        noise_rule({"L": {"r1": [1.0, 2.0]}}, {"A"})


def test_one_piece_is_the_whole_recording_scored_from_its_start():
    """A recording shorter than a piece scored in pieces gives the candidate's own fold figure."""
    seqs = [_aligned(30.0, seed=s) for s in (1, 2)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    res = classical_candidate("sins-tilt", seqs, cals, 2.0, log=lambda _m: None)
    got = piece_scores(res, seqs, 2.0)
    for a in seqs:
        assert got[a.name] == [pytest.approx(res.folds[a.name], abs=1e-12)]


def _scaled(seed: int, scale: tuple[float, float, float]) -> Sequence:
    """A simulated IMU whose gyro reads diag(scale)⁻¹·ω (+ the simulator's bias and noise)."""
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=90.0, rate_hz=100.0, seed=seed, name=f"S{seed}")
    gyro = seq.imu.gyro_rad_s / np.asarray(scale)
    g = seq.groundtruth
    return Sequence(seq.name, ImuData(seq.imu.t_ns, gyro, seq.imu.accel_m_s2),
                    GroundTruth(g.t_ns, g.quat_wxyz, g.position_m), [])


def _choose(scale):
    seqs = [align_sequence(_scaled(s, scale)) for s in (30, 31, 32)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    quiet = lambda _m: None
    results = [classical_candidate(m, seqs, cals, 2.0, quiet) for m in ("sins-tilt", "vqf-calibrated")]
    results.append(learned_vqf_candidate(seqs, 2.0, quiet))
    return noise_rule({r.name: piece_scores(r, seqs, 2.0) for r in results}, {"sins-tilt", "vqf-calibrated"})


@pytest.mark.slow
def test_a_gyro_scale_error_is_learned_and_passes_the_rule():
    """3 % and 2 % scale errors on y and z: no classical filter corrects them; the learned VQF's gyro scale
    does, by far more than the noise of 6 held-out pieces."""
    out = _choose((1.0, 1.03, 0.98))
    c = out["candidates"]["learned-vqf"]
    assert c["eligible"] and c["diff_deg"] < -NOISE_Z * c["diff_se_deg"] < 0, out


@pytest.mark.slow
def test_without_an_error_to_learn_the_learned_vqf_is_not_eligible():
    """The same recordings with an exact gyro scale: the learned VQF is no better than sins-tilt beyond the
    noise (measured +0.056° ± 0.089°), so a classical candidate is what may ship."""
    out = _choose((1.0, 1.0, 1.0))
    assert out["reference"] == "sins-tilt"
    assert not out["candidates"]["learned-vqf"]["eligible"], out


def test_a_spent_budget_runs_the_floor_and_names_what_it_left_out():
    from training.filters.recipe import run_recipe

    seqs = [_aligned(30.0, seed=s) for s in (1, 2)]
    out = run_recipe(seqs, 2.0, classical=("sins-tilt", "vqf-calibrated"), log=lambda _m: None, learned=True,
                     learned_iterations=0, uncalibrated={}, max_minutes=1e-9)
    assert out["winner"] == "sins-tilt" and set(out["validation"]) == {"sins-tilt"}
    assert out["not_run"] == ["vqf-calibrated", "tilt", "tilt-noalign", "learned-vqf", "learned-imu", "bias-prior",
                              "vqf-calibrated-none"]
    # with the learned filter among them, the one built on it and the tuned VQF is named too
    out = run_recipe(seqs, 2.0, classical=("sins-tilt", "vqf-calibrated"), log=lambda _m: None, learned=True,
                     learned_iterations=1, uncalibrated={}, max_minutes=1e-9)
    assert out["not_run"][-3:] == ["bias-prior", "vqf-calibrated-none", "learned-filter-vqf-bias"]


def test_jobs_give_the_figures_of_one_process():
    from training.filters.recipe import run_recipe

    seqs = [_aligned(30.0, seed=s) for s in (1, 2)]
    kw = {"classical": ("sins-tilt", "vqf-calibrated"), "log": lambda _m: None, "learned": False,
          "uncalibrated": {"vqf": {"tauAcc": [1.0, 3.0]}}}
    seen: list[str] = []
    one, two = run_recipe(seqs, 2.0, jobs=1, done=seen.append, **kw), run_recipe(seqs, 2.0, jobs=2, **kw)
    # the progress callback, once per candidate (the one tuned under none too: two recordings leave it out)
    assert seen == ["sins-tilt", "vqf-calibrated", "vqf", "vqf-calibrated-none"]
    assert candidate_count(kw["classical"], kw["uncalibrated"], learned=False) == 4
    # the one tuned under none, 5 learned, the learned filter and the learned filter on the tuned VQF's bias
    assert candidate_count() == len(RECIPE_CLASSICAL) + len(RECIPE_UNCALIBRATED) + 1 + 6 + 1
    assert list(one["validation"]) == list(two["validation"]) == ["sins-tilt", "vqf-calibrated", "vqf"]
    assert one["validation"] == two["validation"] and one["noise"]["candidates"] == two["noise"]["candidates"]


def test_a_gap_longer_than_a_piece_leaves_no_empty_piece():
    a = _aligned(30.0)
    from service.core.alignment import AlignedSequence

    t = a.t_ns.copy()
    t[1500:] += 100 * 10**9  # 100 s without samples after 15 s
    gapped = AlignedSequence(a.name, t, a.gyro_rad_s, a.accel_m_s2, a.quat_gt_wxyz)
    ps = pieces(gapped, 40.0)
    assert [len(p) for p in ps] == [1500, 1501] and all(len(p) >= 2 for p in ps)


def test_protocols_are_combined_piece_by_piece_by_hand():
    per = {"gt": {"A": {"r1": [1.0, 3.0], "r2": [2.0]}}, "rest": {"A": {"r1": [2.0, 5.0], "r2": [4.0]}}}
    assert combined_pieces(per) == {"A": {"r1": [1.5, 4.0], "r2": [3.0]}}


def test_the_rest_offset_each_fold_applies():
    seqs = [_aligned(30.0, seed=s) for s in (1, 2, 3)]
    names = [a.name for a in seqs]
    classical = CandidateResult("sins-tilt", False, {}, {}, {})
    assert rest_fold_offsets(classical, seqs, {"learned": False}) == dict.fromkeys(names)
    folds = {"R1": [5.5, 0.0, 0.0], "R2": [4.5, 0.0, 0.0], "R3": [2.0, 0.0, 0.0]}
    got = rest_fold_offsets(classical, seqs, {"learned": True, "fold_offsets_rad_s": folds})
    assert [got[n][0] for n in names] == [5.5, 4.5, 2.0]  # the offsets rest_offset validated, fold by fold
    lf = CandidateResult(LEARNED_FILTER, True, {}, {n: {"rest_bias_offset_rad_s": [float(i), 0.0, 0.0]}
                                                    for i, n in enumerate(names)}, {})
    got = rest_fold_offsets(lf, seqs, {"learned": True})
    assert [got[n][0] for n in names] == [0.0, 1.0, 2.0]  # the learned filter's own Δb of each fold


def _with_rest(seed: int, seconds: float = 90.0):
    return align_sequence(sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=seconds, rate_hz=100.0, seed=seed,
                                       name=f"W{seed}"))


def test_each_folds_rest_offset_is_the_mean_of_the_recordings_outside_it():
    seqs = [_with_rest(s, 30.0) for s in (1, 2, 3)]
    res = CandidateResult("sins-tilt", False, {}, {a.name: {} for a in seqs}, {})
    rec = rest_offset(res, seqs, 2.0, log=lambda _m: None)
    d = {n: np.asarray(v) for n, v in rec["per_recording_rad_s"].items()}
    for a in seqs:
        others = [d[n] for n in d if n != a.name]
        np.testing.assert_allclose(rec["fold_offsets_rad_s"][a.name], (others[0] + others[1]) / 2, rtol=0, atol=1e-15)


def test_under_rest_every_piece_runs_on_its_recordings_rest_bias():
    a = _with_rest(3)
    res = CandidateResult("sins-tilt", False, {}, {a.name: {}}, {})
    right = piece_scores(res, [a], 2.0, protocol=Protocol.REST)[a.name]
    wrong_offset = {a.name: np.array([0.0, 0.0, 0.02])}  # 20 mrad/s off in z: ~46° of heading over a piece
    wrong = piece_scores(res, [a], 2.0, protocol=Protocol.REST, rest_offsets=wrong_offset)[a.name]
    assert len(right) == len(wrong) == 2
    assert all(w > r + 5.0 for w, r in zip(wrong, right, strict=True)), (right, wrong)
    assert max(right) < 2.0
    # under gt each piece measures its own bias: the rest offsets do not reach it
    assert piece_scores(res, [a], 2.0, rest_offsets=wrong_offset) == piece_scores(res, [a], 2.0)


def test_with_rests_the_rule_compares_the_mean_of_gt_and_rest_pieces():
    kw = {"classical": ("sins-tilt", "vqf-calibrated"), "log": lambda _m: None, "learned": False, "uncalibrated": {}}
    out = run_recipe([_with_rest(s, 60.0) for s in (1, 2)], 2.0, **kw)
    noise = out["noise"]
    assert noise["protocols"] == ["gt", "rest"]
    for name, c in noise["candidates"].items():
        per = [noise["per_protocol"][p]["candidates"][name]["mean_deg"] for p in ("gt", "rest")]
        assert c["mean_deg"] == pytest.approx(sum(per) / 2, abs=1e-12)
    assert noise["per_protocol"]["rest"]["candidates"] != noise["per_protocol"]["gt"]["candidates"]
    without = run_recipe([align_sequence(sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=60.0, rate_hz=100.0,
                                                      seed=s, name=f"N{s}")) for s in (1, 2)], 2.0, **kw)
    assert without["noise"]["protocols"] == ["gt"] and "per_protocol" not in without["noise"]


def test_the_none_choice_says_why_its_first_does_not_run():
    """The reason under `none` names the one cause: the rule stopped the first, or it passed the rule and a
    card cannot run it there."""
    stopped = {"diff_deg": -0.1, "diff_se_deg": 0.091287, "eligible": False}
    said = _why_not_none(stopped, "sins-tilt", 4, 2.0)
    assert said == "on 4 held-out pieces its difference to sins-tilt is -0.100° ± 0.091°, not below −2 standard errors"
    passed = {"diff_deg": -0.163, "diff_se_deg": 0.005, "eligible": True}
    said = _why_not_none(passed, "aqua-calibrated", 15, 2.0)
    assert said.startswith("a card cannot run it under none")
    assert "-0.163° ± 0.005°, which the rule admits" in said and "not below" not in said
