"""The own-IMU recipe (`training.filters.recipe`), run as a user runs it: the three commands of the README on a
root of simulated recordings at 100 Hz, with no split.json and no sensor.yaml.

    orinet train --data ROOT --sequences A,B,C --out RUN --no-progress
    orinet export RUN --out models/NAME --euroc ROOT --parity-sequence A
    orinet evaluate ROOT/X ROOT/Y --method orinet:NAME --calib-seconds 2 --quiet --json F
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from service.core import catalogue
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.segment import closed_form_bias
from service.formats.euroc import load_sequence
from tests.helpers import require_tumvi

pytestmark = [pytest.mark.slow, pytest.mark.torch]
RATE_HZ = 100.0


def orinet(argv: list[str]) -> int:
    from service.cli import main

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["orinet"])
        return main(argv)


@pytest.fixture(scope="module")
def user_root(tmp_path_factory) -> Path:
    """Five recordings of one simulated IMU at 100 Hz: A, B, C to train on, X, Y to check."""
    root = tmp_path_factory.mktemp("imu100")
    for i, name in enumerate(["A", "B", "C", "X", "Y"]):
        seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=20.0, rate_hz=RATE_HZ, seed=20 + i, name=name,
                           accel_bias_m_s2=(0.05, -0.03, 0.0))
        sim.write_asl(seq, root / name, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
        for f in (root / name).rglob("sensor.yaml"):
            f.unlink()  # a new user's recordings carry no noise description
    assert not (root / "split.json").exists() and not list(root.rglob("sensor.yaml"))
    return root


def test_the_three_commands_on_a_new_imu(user_root, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path / "models"))
    root, run = user_root, tmp_path / "RUN"
    assert orinet(["train", "--data", str(root), "--sequences", "A,B,C", "--out", str(run), "--no-progress",
                   "--learned-iterations", "3"]) == 0
    assert orinet(["export", str(run), "--out", "models/mine", "--euroc", str(root), "--parity-sequence", "A"]) == 0
    out = tmp_path / "F.json"
    assert orinet(["evaluate", str(root / "X"), str(root / "Y"), "--method", "orinet:mine", "--calib-seconds", "2",
                   "--quiet", "--json", str(out)]) == 0
    capsys.readouterr()

    card = json.loads((tmp_path / "models" / "mine" / "model.json").read_text())
    recipe = card["training"]["recipe"]
    assert set(recipe) >= {"winner", "learned", "validation"}
    v = recipe["validation"]
    # every classical candidate (and VQF without the calibration) and the six learned ones were validated;
    # the winner is the best of them
    learned = ("tilt", "tilt-noalign", "learned-filter", "learned-vqf", "learned-imu", "bias-prior")
    assert set(v) == {*("sins-tilt", "madgwick-calibrated", "mahony-calibrated", "aqua-calibrated",
                        "vqf-calibrated", "fusion-calibrated", "vqf"), *learned}
    # the winner: the best of those the noise rule admits (the calibrated classical candidates, and the
    # others only where they beat the best of those by more than the noise of the held-out pieces)
    noise = recipe["noise"]
    eligible = {c for c, x in noise["candidates"].items() if x["eligible"]}
    assert set(noise["candidates"]) == set(v) and eligible >= {"sins-tilt", "vqf-calibrated"}
    # … and a learned one of those only when it also beats the best of them that learned nothing beyond the
    # noise (else that one ships)
    # the rank: the gt figure, or with a rest in every recording the mean of the gt and rest figures
    vr = recipe["validation_rest"]
    rank = v.get if recipe["rank"] == "gt" else (lambda c: 0.5 * (v[c] + vr[c]) if c in vr else v[c])
    assert recipe["rank"] in ("gt", "mean of gt and rest")
    first, safer = min(eligible, key=rank), noise["safer"]
    if first in learned:
        assert safer["candidate"] == min((c for c in eligible if c not in learned), key=rank)
        assert safer["kept"] == (safer["diff_deg"] < -noise["z"] * safer["diff_se_deg"])
    else:
        assert safer is None
    assert recipe["winner"] == (first if safer is None or safer["kept"] else safer["candidate"]) and noise["reason"]
    assert recipe["learned"] == (recipe["winner"] in learned)
    assert card.get("learned", card["variant"] != "classical") == recipe["learned"]
    # the same rule under `none`: its choice is recorded, and a classical card carries it when it differs
    # (and its two candidates of that choice only: VQF with its bias estimation tuned under none, and the
    # learned filter on that VQF's bias)
    choice = recipe["none_choice"]
    none_only = {"vqf-calibrated-none", "learned-filter-vqf-bias"}
    assert choice["winner"] in {*v, *none_only} and choice["reason"]
    nsafer = choice["noise"]["safer"]  # the same last step under none
    if nsafer is not None:  # a learned one ranked first of the eligible: it runs, or the safer one does
        assert (choice["learned"] and nsafer["diff_deg"] < -2 * nsafer["diff_se_deg"]) if nsafer["kept"] \
            else (choice["winner"] == nsafer["candidate"] and not choice["learned"])
    assert set(choice["noise"]["candidates"]) == {*v, *none_only}
    if card["variant"] == "classical":
        assert ("none" in card["classical"]) == (not choice["same_as_winner"])
    assert card["training"]["sequences"] == ["A", "B", "C"]  # only the named recordings were read
    # every candidate under `none` too; whichever kind won, the card carries its IMU's bias for `none`:
    # the mean whole-recording bias of A, B, C
    assert set(recipe["validation_none"]) == {*v, *none_only}
    trained = [align_sequence(load_sequence(root / n)) for n in "ABC"]
    want = np.mean([closed_form_bias(a, (a.t_ns[-1] - a.t_ns[0]) * 1e-9) for a in trained], axis=0)
    np.testing.assert_allclose(card["imu"]["gyro_bias_rad_s"]["mean"], want, atol=1e-12)
    rows = {r["sequence"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"X", "Y", "mean"}
    assert rows["mean"]["calib_seconds"] == 2.0

    # the folder does what its card says: a classical winner (or the learned filter: sins-tilt with learned
    # gains) is that method with those gains, exactly; a tilt winner is a `tilt` model folder with graphs
    if card["variant"] == "classical":
        method, gains = card["classical"]["method"], card["classical"]["gains"]
        x = align_sequence(load_sequence(root / "X"))
        direct = catalogue.run_offline(method, x, 2.0, gains)
        theta = float(np.mean(np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(direct * x.quat_gt_wxyz, 1)), 0, 1)))))
        assert rows["X"]["theta_d_mean_deg"] == pytest.approx(theta, abs=1e-9)
    else:
        assert card["variant"] == "tilt" and set(card["files"]) == {"lstm.onnx", "dqnet.onnx"}


def test_a_tilt_winner_carries_its_imu_bias_into_the_card_and_runs_with_it_under_none(user_root, tmp_path, monkeypatch):
    """The recipe's tilt checkpoint holds its recordings' IMU profile; `orinet export` makes it the card's
    `imu` block (not a training field), and under `none` the folder runs with that block's mean bias."""
    import time

    from export.onnx_export import export_run
    from service.core import imu_profile
    from service.core.imu_profile import IMU_BLOCK
    from service.workflows import model_runs
    from training.filters.tilt import write_tilt_checkpoint
    from training.networks.windows import load_aligned

    seqs = load_aligned(user_root, ["A", "B"])
    write_tilt_checkpoint(tmp_path / "RUN", seqs, np.zeros(3), 0.05, 1.0, "tiny", 0,
                          {IMU_BLOCK: imu_profile.profile(seqs)}, time.time())
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path / "models"))
    res = export_run(tmp_path / "RUN", tmp_path / "models" / "t", euroc_root=user_root, parity_sequence="A")
    want = np.mean([closed_form_bias(a, (a.t_ns[-1] - a.t_ns[0]) * 1e-9) for a in seqs], axis=0)
    np.testing.assert_allclose(res.card.no_rest_bias_rad_s, want, atol=1e-12)
    assert IMU_BLOCK not in res.card.training
    x = align_sequence(load_sequence(user_root / "X"))
    run = model_runs.run_model_detailed("orinet:t", [x], 2.0, protocol="none")
    np.testing.assert_allclose(run.gyro_biases_rad_s[0], want, atol=1e-12)


def test_a_classical_winner_exports_a_folder_that_runs_the_method(user_root, tmp_path, monkeypatch):
    """Forced to the classical candidates only, the recipe's winner becomes a `classical` card; through
    `orinet:NAME` (offline and in a session) it is that method with the recipe's gains, exactly."""
    from export.onnx_export import export_run
    from service.api.runtime.methods import MethodRegistry
    from service.core.streaming import Samples
    from service.workflows import model_runs
    from training.filters.recipe import run_recipe, write_classical
    from training.networks.windows import load_aligned

    seqs = load_aligned(user_root, ["A", "B"])
    recipe = run_recipe(seqs, 2.0, classical=("madgwick-calibrated", "sins-tilt"), log=lambda _m: None,
                        learned=False, uncalibrated={})
    run = tmp_path / "RUN"
    write_classical(run, {**recipe, "record": {"winner": recipe["winner"], "learned": False,
                                               "validation": recipe["validation"]}}, RATE_HZ, user_root)
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path / "models"))
    # no root and no recording named: the parity check runs on the run's own first recording (A)
    res = export_run(run, tmp_path / "models" / "cl")
    assert res.parity["classical_vs_folder"] == 0.0
    method, gains = res.card.classical
    assert method == recipe["winner"] and gains == recipe["candidates"][method]["final"]["gains"]
    x = align_sequence(load_sequence(user_root / "X"))
    via = model_runs.run_model("orinet:cl", [x], 2.0)[0]
    np.testing.assert_array_equal(via, catalogue.run_offline(method, x, 2.0, gains))
    # a session of orinet:cl streams the same method with the same gains
    reg = MethodRegistry()
    st = reg.make_streamer(reg.resolve("orinet:cl"), x.quat_gt_wxyz[0], np.zeros(3), None)
    ref = catalogue.make_streamer(method, x.quat_gt_wxyz[0], np.zeros(3), **gains)
    s = Samples(x.t_ns[:300], x.gyro_rad_s[:300], x.accel_m_s2[:300])
    np.testing.assert_array_equal(st.push(s).quat_wxyz, ref.push(s).quat_wxyz)


def test_the_recipe_needs_two_recordings_and_names_missing_ones(user_root, tmp_path):
    from service.errors import ConfigError, DataFormatError
    from training.filters.recipe import recipe_run

    with pytest.raises(ConfigError, match="give at least 2 recordings, got 1"):
        recipe_run(tmp_path / "r1", user_root, ["A"], progress=False)
    with pytest.raises(DataFormatError, match=r"recording\(s\) \['Q'\] not found under .*; found: A, B, C, X, Y"):
        recipe_run(tmp_path / "r2", user_root, ["A", "Q"], progress=False)
    with pytest.raises(ConfigError, match="no split.json there and no recording .* under it; name the recordings"):
        recipe_run(tmp_path / "r3", tmp_path, None, progress=False)


def test_without_split_json_or_sequences_every_recording_under_the_root_is_trained_on(user_root, tmp_path):
    """`orinet train --data ROOT --out RUN` on a root of one's own recordings: no list needed."""
    from training.networks.windows import training_names

    assert training_names(user_root, None) == ["A", "B", "C", "X", "Y"]
    (tmp_path / "notes").mkdir()  # a folder that is not a recording is not one
    for n in ("B", "A"):
        (tmp_path / n / "mav0").mkdir(parents=True)
    assert training_names(tmp_path, None) == ["A", "B"]


@pytest.fixture(scope="module")
def tumvi_root():
    return require_tumvi()


@pytest.mark.slow
def test_on_tumvi_the_uncalibrated_vqf_wins(tumvi_root):
    """Real data: on TUM-VI's three rooms (leave one room out, the benchmark's 2 s calibration) VQF
    without the calibration beats VQF with it (measured with the recipe's grid: 1.168° against 2.236°),
    so the recipe's classical winner is the uncalibrated `vqf`. Asserted as margins, not those figures."""
    from training.filters.recipe import RECIPE_UNCALIBRATED, run_recipe
    from training.networks.windows import load_aligned

    names = json.loads((tumvi_root / "split.json").read_text())["train"]
    recipe = run_recipe(load_aligned(tumvi_root, names), 2.0, classical=("vqf-calibrated",), log=lambda _m: None,
                        learned=False, uncalibrated=RECIPE_UNCALIBRATED)
    assert recipe["winner"] == "vqf" and not recipe["learned"]
    # and by more than the noise: on the 40 s pieces, beyond two paired standard errors
    c = recipe["noise"]["candidates"]["vqf"]
    assert recipe["noise"]["reference"] == "vqf-calibrated" and c["eligible"] and c["diff_deg"] < -2 * c["diff_se_deg"]
    v = recipe["validation"]
    assert v["vqf"] < 1.3, v  # a tuned VQF on these rooms (measured 1.168°)
    assert v["vqf-calibrated"] - v["vqf"] >= 0.5, v  # the calibration costs VQF clearly (measured 1.07°)


def test_on_tumvi_the_learned_constant_beats_the_2s_window(tumvi_root):
    """Real data: on TUM-VI's hand-held rooms a 2 s window in motion measures the bias worse than the IMU's
    constant learned from the other rooms; `bias-prior` on `sins-tilt` trusts the constant (w ≤ ¼ in every
    fold) and wins by more than the noise on the pieces (measured 2026-12-22: 1.460° against 2.811° leave
    one room out, −1.088° ± 0.394° on 12 pieces). Asserted as margins."""
    from service.core.segment import Protocol, calibrate
    from training.filters.recipe import bias_prior_candidate, classical_candidate, piece_scores
    from training.networks.windows import load_aligned

    names = json.loads((tumvi_root / "split.json").read_text())["train"]
    seqs = load_aligned(tumvi_root, names)
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    base = classical_candidate("sins-tilt", seqs, cals, 2.0, lambda _m: None)
    prior = bias_prior_candidate([base], seqs, cals, 2.0, lambda _m: None)
    assert all(c["bias_prior"]["weight"] <= 0.25 for c in prior.chosen.values()), prior.chosen
    assert prior.mean_deg < base.mean_deg - 0.8, (prior.mean_deg, base.mean_deg)
    pb, pp = piece_scores(base, seqs, 2.0), piece_scores(prior, seqs, 2.0)
    d = np.concatenate([np.subtract(pp[n], pb[n]) for n in names])
    assert d.mean() < -2 * d.std(ddof=1) / np.sqrt(len(d)), d
