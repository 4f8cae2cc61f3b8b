"""The newcomer's list of issue 16 ("Smaller:"): one test per item fixed."""

from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from service import cli, version

REPO = Path(__file__).resolve().parents[1]
PYPROJECT_VERSION = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]


def test_cli_version_prints_the_version_and_exits_0(capsys, monkeypatch):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"orinet {metadata.version('orinet-service')}\n"

    def not_installed(name: str) -> str:
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(version.metadata, "version", not_installed)  # a checkout never pip-installed
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"orinet {PYPROJECT_VERSION}\n"
