"""The newcomer's list of issue 16 ("Smaller:"): one test per item fixed."""

from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from server import running_server

from service import cli, version
from service.api.settings import Settings

REPO = Path(__file__).resolve().parents[1]
PYPROJECT_VERSION = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings()) as s:
        yield s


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


def test_root_is_an_index_of_the_service(http):
    r = http.get("/")
    assert r.status_code == 200
    assert r.json() == {
        "service": "OriNet orientation service",
        "version": metadata.version("orinet-service"),
        "links": {"docs": "/docs", "redoc": "/redoc", "openapi": "/openapi.json", "health": "/health",
                  "models": "/models"},
    }
    for path in r.json()["links"].values():
        assert http.get(path).status_code == 200, path
