"""`orinet train` hosts three procedures (the recipe, `--variant tilt`, a network's training); a flag the
chosen one does not read is refused naming it and the procedure, before any data is read, instead of
silently doing nothing."""

from __future__ import annotations

import pytest

from service import cli


@pytest.mark.parametrize(("argv", "message"), [
    (["--max-minutes", "0"], "--max-minutes must be positive, got 0.0"),
    (["--jobs", "0"], "--jobs must be ≥ 1, got 0"),
])
def test_the_recipes_budget_and_jobs_are_checked(tmp_path, capsys, argv, message):
    rc = cli.main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), *argv])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["--epochs", "3"], "--epochs does not apply to the recipe"),
    (["--use-accel", "--threads", "2"], "--use-accel, --threads do not apply to the recipe"),
    (["--variant", "paper", "--jobs", "2"], "--jobs does not apply to a network's training"),
    (["--resume"], "--resume does not apply to the recipe"),
    (["--variant", "tilt", "--lr", "0.1"], "--lr does not apply to --variant tilt"),
    (["--variant", "paper", "--learned-iterations", "2"], "--learned-iterations does not apply to a network's training"),
    (["--variant", "residual", "--calib-seconds", "5"], "--calib-seconds does not apply to a network's training"),
])
def test_a_flag_the_procedure_does_not_read_is_refused(tmp_path, capsys, argv, message):
    rc = cli.main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), *argv])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
