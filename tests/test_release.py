"""The release a user sees: `orinet --version`, the package metadata, pyproject.toml and the newest
released version of CHANGELOG.md (Keep a Changelog: `## [X.Y.Z] - YYYY-MM-DD`, newest first, under an
`## [Unreleased]` heading) all say the same version."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

from service import cli

REPO = Path(__file__).resolve().parents[1]
RELEASE = re.compile(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", re.MULTILINE)


def _changelog() -> str:
    return (REPO / "CHANGELOG.md").read_text(encoding="utf-8")


def test_the_changelog_lists_releases_newest_first_under_unreleased():
    text = _changelog()
    headings = re.findall(r"^## .*$", text, re.MULTILINE)
    assert headings[0] == "## [Unreleased]"
    releases = RELEASE.findall(text)
    assert len(releases) == len(headings) - 1, f"headings that are not releases: {headings}"
    versions = [tuple(int(x) for x in v.split(".")) for v, _ in releases]
    assert versions == sorted(versions, reverse=True) and len(set(versions)) == len(versions)
    dates = [d for _, d in releases]
    assert dates == sorted(dates, reverse=True)


def test_the_version_is_the_newest_release_everywhere(capsys):
    newest = RELEASE.findall(_changelog())[0][0]
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]
    assert pyproject == newest
    assert metadata.version("orinet-service") == newest
    try:
        cli.main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert capsys.readouterr().out.strip() == f"orinet {newest}"
