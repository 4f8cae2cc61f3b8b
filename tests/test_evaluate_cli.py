"""`orinet evaluate` / `orinet score` and the evaluation API behind them.

Synthetic sequences (conftest `tmp_sequence`, or built here) for the mechanics; the OriNet published
estimates for the known θ_D figures (orinet_published/README.md).
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service import cli
from service.core import catalogue
from service.core import quaternion as quat
from service.core.alignment import align_sequence
from service.errors import ConfigError, DataFormatError
from service.formats.estimates import Estimate, read_estimate_csv, write_estimate_csv
from service.formats.euroc import load_sequence
from service.workflows import evaluation

ROW_FIELDS = {
    "sequence", "method", "theta_d_mean_deg", "theta_d_median_deg", "theta_d_rmse_deg", "theta_d_max_deg",
    "theta_tilt_mean_deg", "theta_heading_mean_deg", "mae_qw", "mae_qx", "mae_qy", "mae_qz", "q_error_len_mean", "dq_mae", "dq_rmse", "samples",
    "calib_seconds", "warnings",
}
PUBLISHED_THETA_D = {"MH_02_easy": 5.10, "MH_04_difficult": 7.67, "V1_03_difficult": 12.30,
                     "V2_02_medium": 9.21, "V1_01_easy": 5.17}
SINS = "sins,sins-calibrated,sins-tilt"


def test_evaluate_json_rows_have_every_field(tmp_sequence, tmp_path, capsys):
    out = tmp_path / "rows.json"
    rc = cli.main(["evaluate", str(tmp_sequence), "--method", SINS, "--json", str(out), "--quiet"])
    assert rc == 0
    rows = json.loads(out.read_text())["rows"]
    per_seq = [r for r in rows if r["sequence"] != "mean"]
    means = [r for r in rows if r["sequence"] == "mean"]
    assert [r["method"] for r in per_seq] == SINS.split(",")
    assert [r["method"] for r in means] == SINS.split(",")
    for r in rows:
        assert ROW_FIELDS <= set(r), ROW_FIELDS - set(r)
    by = {r["method"]: r for r in per_seq}
    seq = load_sequence(tmp_sequence)
    assert by["sins"]["samples"] == len(align_sequence(seq))
    assert by["sins"]["calib_seconds"] is None and by["sins-calibrated"]["calib_seconds"] == 2.0
    # the simulated bias is EuRoC-sized: the raw integration drifts, the calibrated one does not
    assert by["sins-calibrated"]["theta_d_mean_deg"] < 0.5
    assert by["sins"]["theta_d_mean_deg"] > 5.0
    text = capsys.readouterr().out
    assert "overall" in text and "θD mean" in text and "sins-tilt" in text


def test_evaluate_mean_row_is_the_mean_of_the_sequences(sim_sequence):
    second = load_sequence_copy(sim_sequence, "SIM_02", seed_shift=1)
    res = evaluation.evaluate([sim_sequence, second], ["sins-calibrated"])
    rows = res.per_sequence()
    mean = res.row("mean", "sins-calibrated")
    for f in evaluation.METRIC_FIELDS:
        assert mean[f] == pytest.approx((rows[0][f] + rows[1][f]) / 2, rel=1e-12)
    assert mean["samples"] == rows[0]["samples"] + rows[1]["samples"] and mean["sequences"] == 2


def load_sequence_copy(seq, name, seed_shift):
    """The same recording with a different name and a constant extra bias on gyro z (a distinct row)."""
    from dataclasses import replace

    imu = replace(seq.imu, gyro_rad_s=seq.imu.gyro_rad_s + np.array([0.0, 0.0, 0.01 * seed_shift]))
    return replace(seq, name=name, imu=imu)


def test_evaluate_plot_save_estimates_and_zip_input(tmp_sequence, tmp_path):
    archive = shutil.make_archive(str(tmp_path / "SIM_Z"), "zip", root_dir=tmp_sequence)
    png = tmp_path / "fig.png"
    errors_png = tmp_path / "errors.png"
    est_dir = tmp_path / "est"
    rc = cli.main(["evaluate", archive, "--method", "sins-calibrated,madgwick", "--plot", str(png),
                   "--plot-errors", str(errors_png), "--save-estimates", str(est_dir), "--quiet"])
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert errors_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = read_estimate_csv(est_dir / "SIM_Z" / "sins-calibrated.csv")
    res = evaluation.evaluate([load_sequence(archive)], ["sins-calibrated"])
    # written with repr; the reader renormalises, which may move the last bit
    np.testing.assert_array_equal(saved.t_ns, res.aligned["SIM_Z"].t_ns)
    np.testing.assert_allclose(saved.quat_wxyz, res.estimates["SIM_Z"]["sins-calibrated"], rtol=0, atol=1e-15)
    assert (est_dir / "SIM_Z" / "madgwick.csv").is_file()


def test_unknown_method_is_a_config_error_listing_the_names(tmp_sequence, capsys):
    rc = cli.main(["evaluate", str(tmp_sequence), "--method", "sins,kalman", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown method 'kalman'; valid names: sins, sins-calibrated, sins-tilt, madgwick" in err
    with pytest.raises(ConfigError, match="unknown method 'kalman'"):
        evaluation.expand_methods(["kalman"])


def test_all_expands_to_baselines_and_installed_models(tmp_path):
    baselines = catalogue.names()
    assert evaluation.expand_methods(["all"], tmp_path / "none") == baselines
    for name in ("tiny", "paper"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "model.json").write_text("{}")
    (tmp_path / "junk").mkdir()  # no model.json: not a model
    assert evaluation.expand_methods(["sins", "all"], tmp_path) == baselines + ["orinet", "orinet:paper",
                                                                               "orinet:tiny"]


def test_model_method_dispatches_to_run_model(sim_sequence, monkeypatch):
    calls = []

    def run_model(method, aligned_sequences, calib_seconds, protocol, threads, stage):
        calls.append((method, [a.name for a in aligned_sequences], calib_seconds, protocol, threads))
        return [a.quat_gt_wxyz for a in aligned_sequences]  # a perfect "model"

    monkeypatch.setattr(evaluation.model_runs, "run_model", run_model)
    res = evaluation.evaluate([sim_sequence], ["orinet:fake"], calib_seconds=1.5)
    assert calls == [("orinet:fake", [sim_sequence.name], 1.5, "gt", 1)]
    evaluation.evaluate([sim_sequence], ["orinet:fake"], calib_seconds=1.5, workers=3)
    assert calls[-1][-1] == 3  # --jobs: the model's graphs on that many threads
    assert res.row(sim_sequence.name, "orinet:fake")["theta_d_max_deg"] < 1e-5


def test_external_estimates_are_scored_and_missing_files_warned(sim_sequence, tmp_path):
    folder = tmp_path / "ext"
    gt = sim_sequence.groundtruth
    # truth rotated by a constant 2° about world z: first-state alignment must remove it
    r = quat.exp_rotvec(np.radians([0.0, 0.0, 2.0]))
    write_estimate_csv(folder / f"{sim_sequence.name}.csv", gt.t_ns, quat.multiply(r, gt.quat_wxyz))
    other = load_sequence_copy(sim_sequence, "NO_FILE", 1)
    res = evaluation.evaluate([sim_sequence, other], ["sins"], external={"mine": folder})
    assert res.row(sim_sequence.name, "mine")["theta_d_max_deg"] < 1e-5
    assert res.row("mean", "mine")["sequences"] == 1
    assert any("NO_FILE" in w for w in res.warnings)
    with pytest.raises(ConfigError, match="expected NAME=DIR"):
        evaluation.parse_external(["nodir"])
    with pytest.raises(ConfigError, match="is a method name"):
        evaluation.parse_external([f"sins={folder}"])


def test_score_estimate_outside_the_groundtruth_span_is_rejected(sim_sequence):
    t = sim_sequence.groundtruth.t_ns[-1] + np.arange(1, 4, dtype=np.int64) * 5_000_000
    est = Estimate(t, np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))
    with pytest.raises(DataFormatError, match="inside the ground-truth span"):
        evaluation.score_estimate(est, sim_sequence)


def test_score_cli_on_a_gt_csv_and_a_folder(tmp_sequence, tmp_path, capsys):
    seq = load_sequence(tmp_sequence)
    est_path = tmp_path / "est.csv"
    gt = seq.groundtruth
    write_estimate_csv(est_path, gt.t_ns[::2], gt.quat_wxyz[::2])
    gt_csv = tmp_sequence / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    for target in (gt_csv, tmp_sequence):
        out = tmp_path / "score.json"
        assert cli.main(["score", str(est_path), "--groundtruth", str(target), "--json", str(out)]) == 0
        doc = json.loads(out.read_text())
        assert doc["theta_d_max_deg"] < 1e-5 and doc["samples"] == len(gt.t_ns[::2])
    assert "theta_d_mean_deg" in capsys.readouterr().out
    assert cli.main(["score", str(est_path), "--groundtruth", str(tmp_path / "missing.csv")]) == 3


@pytest.mark.slow
def test_score_published_estimates_gives_the_reference_theta(euroc_root, orinet_published_root, tmp_path):
    for name, ref in PUBLISHED_THETA_D.items():
        gt_csv = Path(euroc_root) / name / "mav0" / "state_groundtruth_estimate0" / "data.csv"
        out = tmp_path / f"{name}.json"
        rc = cli.main(["score", str(orinet_published_root / f"{name}.csv"), "--groundtruth", str(gt_csv),
                       "--json", str(out)])
        assert rc == 0
        doc = json.loads(out.read_text())
        assert doc["layout"] == "orinet_published"
        assert doc["theta_d_mean_deg"] == pytest.approx(ref, abs=0.01), name


@pytest.mark.slow
def test_evaluate_real_sequence_with_published_row(euroc_root, orinet_published_root, tmp_path):
    out = tmp_path / "rows.json"
    rc = cli.main(["evaluate", str(Path(euroc_root) / "MH_04_difficult"), "--method", "sins-calibrated",
                   "--published", str(orinet_published_root), "--json", str(out), "--quiet"])
    assert rc == 0
    rows = {(r["sequence"], r["method"]): r for r in json.loads(out.read_text())["rows"]}
    assert rows[("MH_04_difficult", "sins-calibrated")]["theta_d_mean_deg"] == pytest.approx(0.89, abs=0.02)
    assert rows[("MH_04_difficult", "orinet-published")]["theta_d_mean_deg"] == pytest.approx(7.67, abs=0.01)
    assert rows[("mean", "orinet-published")]["sequences"] == 1


@pytest.mark.slow
def test_evaluate_in_two_processes_gives_the_rows_of_one(euroc_root, tmp_path):
    """`orinet evaluate --jobs 2` (the classical runs in two forked processes, the models here, a network's
    graphs on two threads, its GA included) writes the rows of `--jobs 1`, in the same order, every number
    equal; `--jobs 0` is refused."""
    seqs = [str(euroc_root / n) for n in ("MH_04_difficult", "V1_01_easy")]
    methods = "sins-tilt,orinet:learned-recipe,vqf-calibrated,sins-calibrated,orinet:compact-residual"
    out = {}
    for jobs in (1, 2):
        out[jobs] = tmp_path / f"rows{jobs}.json"
        assert cli.main(["evaluate", *seqs, "--method", methods, "--jobs", str(jobs), "--json", str(out[jobs]),
                         "--quiet"]) == 0
    one, two = (json.loads(out[j].read_text())["rows"] for j in (1, 2))
    assert [(r["sequence"], r["method"]) for r in two] == [(r["sequence"], r["method"]) for r in one]
    assert two == one and len(one) == 5 * 3
    assert cli.main(["evaluate", *seqs, "--method", methods, "--jobs", "0", "--quiet"]) != 0


def test_a_model_run_says_its_ga_generations_and_its_rollout(sim_sequence):
    """`evaluate(stage=…)` hears a network's GA generation by generation (the fitness falling or flat),
    then its rollout with the samples it covers: what `orinet evaluate`'s progress bar shows meanwhile."""
    heard: list[str] = []
    res = evaluation.evaluate([sim_sequence], ["orinet:compact-paper"], calib_seconds=1.0, stage=heard.append)
    ga = [t for t in heard if "GA generation" in t]
    assert ga and ga[0].startswith("orinet:compact-paper: GA generation 0/50, 1 of 1 segments running, "
                                   "lowest fitness ")  # generation 0: the initial population
    gens = [int(t.split("generation ")[1].split("/")[0]) for t in ga]
    assert gens == list(range(len(gens))) and len(gens) > 1
    best = [float(t.rsplit(" ", 1)[1]) for t in ga]
    assert all(b <= a for a, b in itertools.pairwise(best))  # the elite is kept: the best never gets worse
    samples = res.row(sim_sequence.name, "orinet:compact-paper")["samples"]
    assert heard[-1] == f"orinet:compact-paper: rollout of {samples} samples"
    heard.clear()  # under `none` no GA runs: the rollout alone
    res = evaluation.evaluate([sim_sequence], ["orinet:compact-paper"], calibration="none", stage=heard.append)
    assert heard == [f"orinet:compact-paper: rollout of {res.row(sim_sequence.name, 'orinet:compact-paper')['samples']} samples"]
