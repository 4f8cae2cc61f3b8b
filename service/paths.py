"""The one place that decides where things are: the repository, the models folder, the EuRoC root.

- `repo_root()`: the checkout this package runs from (the folder holding `service/`).
- `models_dir()`: `$ORINET_MODELS_DIR` if set, else the checkout's `models/` (a source tree or an editable
  install: models written there are found at once), else the models shipped inside the wheel
  (`service/shipped_models/`, copied there by setup.py's build_py).
- `euroc_root()`: `$ORINET_EUROC` if set, else `<repo>/../shared/data/euroc` (the ASL layout of the
  benchmark, with `split.json`).
- `tuned_gains_path()`: the gains of the tuned classical methods (`service/core/tuned_gains.json`,
  written by `python -m service.workflows.tuning`).

Every module that needs one of these calls the function here (read at call time, so a test or a
server may set the environment variable after import).
"""

from __future__ import annotations

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODELS = Path(__file__).resolve().parent / "shipped_models"


def repo_root() -> Path:
    return _REPO_ROOT


def models_dir() -> Path:
    """`$ORINET_MODELS_DIR` if set, else the checkout's `models/` (it holds `DEFAULT`), else the wheel's
    `service/shipped_models/`. An installed wheel's shipped models are read-only in spirit: write your
    own models into a folder of yours and point `ORINET_MODELS_DIR` at it."""
    env = os.environ.get("ORINET_MODELS_DIR")
    if env:
        return Path(env)
    checkout = _REPO_ROOT / "models"
    if (checkout / "DEFAULT").is_file() or not (SHIPPED_MODELS / "DEFAULT").is_file():
        return checkout
    return SHIPPED_MODELS


def euroc_root() -> Path:
    """`$ORINET_EUROC` if set, else `<repo>/../shared/data/euroc`."""
    env = os.environ.get("ORINET_EUROC")
    return Path(env) if env else _REPO_ROOT.parent / "shared" / "data" / "euroc"


def tuned_gains_path() -> Path:
    return _REPO_ROOT / "service" / "core" / "tuned_gains.json"
