"""Progress counts samples, not runs: `evaluation.evaluate`'s callback and `orinet evaluate`'s bar."""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout

from service.cli import main
from service.formats.euroc import load_sequence
from service.workflows import evaluation


def test_evaluate_reports_samples_after_each_run(tmp_sequence):
    seq = load_sequence(tmp_sequence)
    span = evaluation.scored_samples(seq)
    calls = []
    evaluation.evaluate([seq], ["sins", "sins-calibrated"], 1.0, progress=lambda *a: calls.append(a))
    assert calls == [(seq.name, "sins", span, 2 * span), (seq.name, "sins-calibrated", 2 * span, 2 * span)]
    assert span == len(seq.imu)  # the simulated ground truth covers every IMU sample


def test_evaluate_cli_bar_counts_samples(tmp_sequence):
    err = io.StringIO()
    with redirect_stdout(io.StringIO()), redirect_stderr(err):
        assert main(["evaluate", str(tmp_sequence), "--method", "sins,sins-calibrated", "--calib-seconds", "1"]) == 0
    last = err.getvalue().replace("\r", "\n").strip().splitlines()[-1]
    n = 2 * evaluation.scored_samples(load_sequence(tmp_sequence))
    assert "sample/s" in last and f"{n / 1000:.2f}k/{n / 1000:.2f}k" in last and "100%" in last, last
