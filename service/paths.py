"""The one place that decides where things are: the repository, the models folder, the EuRoC root.

- `repo_root()`: the checkout this package runs from (the folder holding `service/`).
- `models_dir()`: `$ORINET_MODELS_DIR` if set, else `<repo>/models` (the shipped models and their cards).
- `euroc_root()`: `$ORINET_EUROC` if set, else `<repo>/../shared/data/euroc` (the ASL layout of the
  benchmark, with `split.json`).
- `tuned_gains_path()`: the gains of the tuned classical methods (`service/core/tuned_gains.json`,
  written by `python -m service.tuning`).

Every module that needs one of these calls the function here (read at call time, so a test or a
server may set the environment variable after import).
"""

from __future__ import annotations

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parents[1]


def repo_root() -> Path:
    return _REPO_ROOT


def models_dir() -> Path:
    """`$ORINET_MODELS_DIR` if set, else the repository's `models/`."""
    env = os.environ.get("ORINET_MODELS_DIR")
    return Path(env) if env else _REPO_ROOT / "models"


def euroc_root() -> Path:
    """`$ORINET_EUROC` if set, else `<repo>/../shared/data/euroc`."""
    env = os.environ.get("ORINET_EUROC")
    return Path(env) if env else _REPO_ROOT.parent / "shared" / "data" / "euroc"


def tuned_gains_path() -> Path:
    return _REPO_ROOT / "service" / "core" / "tuned_gains.json"
