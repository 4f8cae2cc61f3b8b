"""The service's accuracy advice comes from a measured results file, never from constants."""

from __future__ import annotations

import json

import pytest

from service.errors import ConfigError
from service.workflows.leaderboard import RESULTS_NAME, advisory, load_mean_rows, recommend, write


def _rows(**means: float) -> list[dict]:
    rows = [{"sequence": "mean", "method": m, "theta_d_mean_deg": v} for m, v in means.items()]
    rows.append({"sequence": "MH_02_easy", "method": "sins", "theta_d_mean_deg": 0.01})  # not a mean row
    return rows


def test_best_streamable_classical_method_is_recommended_over_a_worse_model(tmp_path):
    # aqua-calibrated is lower but cannot stream in a session, so the advice names madgwick-calibrated
    (tmp_path / RESULTS_NAME).write_text(json.dumps({"rows": _rows(**{
        "aqua-calibrated": 1.0, "madgwick-calibrated": 1.063, "sins-tilt": 1.093, "sins": 112.5,
        "orinet:compact-paper": 5.64, "orinet-published": 7.89})}))
    rec = recommend(tmp_path, "compact-paper")
    assert rec.best_classical_method == "madgwick-calibrated"
    assert rec.best_classical_theta_d_mean_deg == 1.063
    assert rec.model_theta_d_mean_deg == 5.64 and rec.model_is_better is False
    text = advisory(tmp_path, "compact-paper")
    assert text == (
        "model 'compact-paper' scores 5.64° mean θ_D on the EuRoC test split (Table I), mean θ_D over 5 sequences; "
        "the classical method 'madgwick-calibrated' scores 1.06°: create the session with method "
        "'madgwick-calibrated' for better accuracy (it needs accel in every sample) "
        "(measured on EuRoC MAV's ADIS16448; unmeasured for other IMUs)"
    )


def test_no_advice_when_the_model_is_better_or_unmeasured_or_no_file(tmp_path):
    assert recommend(tmp_path, "m") is None and advisory(tmp_path, "m") is None  # no file
    (tmp_path / RESULTS_NAME).write_text(json.dumps({"rows": _rows(**{"sins-calibrated": 1.3, "orinet:good": 0.9})}))
    assert recommend(tmp_path, "good").model_is_better is True
    assert advisory(tmp_path, "good") is None
    assert recommend(tmp_path, "other").model_theta_d_mean_deg is None
    assert advisory(tmp_path, "other") is None


def test_write_merges_mean_rows_later_files_win_and_bad_file_is_a_clear_error(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"rows": _rows(**{"sins-calibrated": 1.3, "orinet:x": 6.0})}))
    b.write_text(json.dumps({"rows": _rows(**{"orinet:x": 5.5})}))
    doc = write([a, b], tmp_path / RESULTS_NAME)
    assert [(r["method"], r["theta_d_mean_deg"]) for r in doc["rows"]] == [("sins-calibrated", 1.3), ("orinet:x", 5.5)]
    assert set(load_mean_rows(tmp_path)) == {"sins-calibrated", "orinet:x"}
    (tmp_path / RESULTS_NAME).write_text("{not json")
    with pytest.raises(ConfigError, match="is not a valid results file"):
        load_mean_rows(tmp_path)


def test_markdown_table_orders_methods_by_mean_and_marks_missing_sequences(tmp_path):
    a = tmp_path / "a.json"
    a.write_text(json.dumps({"rows": [
        {"sequence": "S1", "method": "m1", "theta_d_mean_deg": 2.0},
        {"sequence": "S2", "method": "m1", "theta_d_mean_deg": 4.0},
        {"sequence": "mean", "method": "m1", "theta_d_mean_deg": 3.0},
        {"sequence": "S1", "method": "m2", "theta_d_mean_deg": 1.0},
        {"sequence": "mean", "method": "m2", "theta_d_mean_deg": 1.0},
    ]}))
    from service.workflows.leaderboard import markdown_table

    assert markdown_table([a]).splitlines() == [
        "| method | S1 | S2 | mean |",
        "|---|---|---|---|",
        "| `m2` | 1.00 | – | **1.00** |",
        "| `m1` | 2.00 | 4.00 | **3.00** |",
    ]


def test_rest_rows_are_what_a_session_gets_and_decide_the_advice(tmp_path):
    """Files measured under both protocols: each mean row keeps its protocol, and the advice uses the
    rest figures (a session is calibrated from a rest), where the model is better."""
    gt, rest = tmp_path / "gt.json", tmp_path / "rest.json"
    gt.write_text(json.dumps({"rows": [{**r, "calibration": "gt"} for r in _rows(
        **{"madgwick-calibrated": 1.063, "orinet:m": 1.073})]}))
    rest.write_text(json.dumps({"rows": [{**r, "calibration": "rest"} for r in _rows(
        **{"madgwick-calibrated": 2.46, "orinet:m": 1.68})]}))
    doc = write([gt, rest], tmp_path / RESULTS_NAME)
    assert {(r["method"], r["protocol"]) for r in doc["rows"]} >= {("orinet:m", "gt"), ("orinet:m", "rest")}
    rec = recommend(tmp_path, "m")
    assert rec.protocol == "rest" and rec.model_is_better is True and rec.model_theta_d_mean_deg == 1.68
    assert "bias from a rest" in rec.split and advisory(tmp_path, "m") is None
    bench = recommend(tmp_path, "m", protocol="gt")
    assert bench.model_is_better is False and bench.best_classical_method == "madgwick-calibrated"


def test_write_merge_keeps_the_rows_a_new_file_does_not_measure(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"rows": _rows(**{"sins-calibrated": 1.3, "orinet:x": 6.0})}))
    write([a], tmp_path / RESULTS_NAME)
    b.write_text(json.dumps({"rows": _rows(**{"orinet:x": 5.5, "orinet:y": 0.9})}))
    doc = write([b], tmp_path / RESULTS_NAME, merge=True)
    assert {(r["method"], r["theta_d_mean_deg"]) for r in doc["rows"]} == {
        ("sins-calibrated", 1.3), ("orinet:x", 5.5), ("orinet:y", 0.9)}
    assert doc["from"] == [str(a), str(b)]
    # without merge the file holds only what was given
    assert [r["method"] for r in write([b], tmp_path / RESULTS_NAME)["rows"]] == ["orinet:y", "orinet:x"]


def test_the_write_command_writes_into_the_models_folder_by_default(tmp_path):
    """`python -m service.workflows.leaderboard write FILE` with no --out writes the models folder's
    RESULTS.json (`ORINET_MODELS_DIR` here), the file the service reads its advice from."""
    import os
    import subprocess
    import sys

    from service import paths

    src = tmp_path / "a.json"
    src.write_text(json.dumps({"rows": _rows(**{"sins-calibrated": 1.3, "orinet:x": 6.0})}))
    models = tmp_path / "models"
    models.mkdir()
    env = {**os.environ, "ORINET_MODELS_DIR": str(models)}
    out = subprocess.run([sys.executable, "-m", "service.workflows.leaderboard", "write", str(src)], env=env,
                         cwd=paths.repo_root(), capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    assert set(load_mean_rows(models)) == {"sins-calibrated", "orinet:x"}
    assert "orinet:x" in out.stdout and "6.000" in out.stdout


def test_write_refuses_a_file_measured_under_none_instead_of_filing_it_as_gt(tmp_path):
    """A `--calibration none` file has no place in RESULTS.json (gt, rest): refused, and the file is not
    touched (before, its rows replaced the benchmark's `gt` figures of the same methods)."""
    gt, none = tmp_path / "gt.json", tmp_path / "none.json"
    gt.write_text(json.dumps({"rows": [{"sequence": "mean", "method": "orinet:x", "theta_d_mean_deg": 7.2,
                                        "calibration": "gt"}]}))
    none.write_text(json.dumps({"rows": [{"sequence": "mean", "method": "orinet:x", "theta_d_mean_deg": 8.4,
                                          "calibration": "none"}]}))
    write([gt], tmp_path / RESULTS_NAME)
    before = (tmp_path / RESULTS_NAME).read_bytes()
    with pytest.raises(ConfigError, match="none.json: measured under none; RESULTS.json holds only gt, rest"):
        write([none], tmp_path / RESULTS_NAME, merge=True)
    assert (tmp_path / RESULTS_NAME).read_bytes() == before
