"""The service's version: the installed `orinet-service` distribution's, else the checkout's
`pyproject.toml` (running from a source tree that was never `pip install`ed), else "unknown"."""

from __future__ import annotations

import tomllib
from importlib import metadata

from service import paths

DISTRIBUTION = "orinet-service"


def package_version() -> str:
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        pass
    try:
        with (paths.repo_root() / "pyproject.toml").open("rb") as fh:
            return str(tomllib.load(fh)["project"]["version"])
    except (OSError, tomllib.TOMLDecodeError, KeyError):
        return "unknown"
