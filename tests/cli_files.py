"""Shared by the estimate tests: the CLI run in-process, and the head of a EuRoC IMU file alone in a folder."""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

from service.cli import main
from service.formats.euroc import IMU_REL


def run_cli(*argv: str) -> tuple[int, str, str]:
    """`orinet ARGV` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def imu_head_csv(euroc_root: Path, sequence: str, seconds: float, folder: Path) -> Path:
    """The first `seconds` of `sequence`'s imu0/data.csv, written alone (no ground truth beside it) as
    `folder`/data.csv."""
    lines = (euroc_root / sequence / IMU_REL).read_text().splitlines()
    t0 = int(lines[1].split(",")[0])
    rows = [r for r in lines[1:] if int(r.split(",")[0]) - t0 <= seconds * 1e9]
    p = folder / "data.csv"
    p.write_text("\n".join([lines[0], *rows]) + "\n")
    return p
