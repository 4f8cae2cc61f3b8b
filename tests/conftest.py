"""Shared fixtures.

- `euroc_root`: the EuRoC sequences (env `ORINET_EUROC`, else `<repo>/../shared/data/euroc`); the test is
  skipped, with the path in the reason, when they are absent.
- `orinet_published_root`: the OriNet authors' estimates (env `ORINET_PUBLISHED`, else
  `<repo>/../shared/data/orinet_published`), skipped likewise.
- `split`: the parsed `split.json` (Table I of the paper).
- `sim_sequence`: a simulated `Sequence` (10 s at 200 Hz, 1 s rest then smooth multi-axis motion,
  ADIS16448 noise, EuRoC-sized bias `service.core.simulate.DEFAULT_GYRO_BIAS_RAD_S`, seed 7).
- `tmp_sequence`: that sequence written in the ASL layout to a temporary folder (returns the folder).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from service import paths
from service.core import simulate as sim
from service.core.types import Sequence

REPO = Path(__file__).resolve().parents[1]

# The service keeps sessions and jobs in a SQLite file by default; tests that do not ask for a store
# get one in memory per app (no file in the working tree, no state shared between tests).
os.environ.setdefault("ORINET_STATE_BACKEND", "memory")


def euroc_path() -> Path:
    return paths.euroc_root()


def published_path() -> Path:
    return Path(os.environ.get("ORINET_PUBLISHED", REPO.parent / "shared" / "data" / "orinet_published"))


@pytest.fixture(scope="session")
def euroc_root() -> Path:
    root = euroc_path()
    if not (root / "split.json").is_file():
        pytest.skip(f"EuRoC data not found at {root} (set ORINET_EUROC to the folder holding the sequences)")
    return root


@pytest.fixture(scope="session")
def orinet_published_root() -> Path:
    root = published_path()
    if not (root / "MH_02_easy.csv").is_file():
        pytest.skip(f"OriNet published estimates not found at {root} (set ORINET_PUBLISHED)")
    return root


@pytest.fixture(scope="session")
def split(euroc_root: Path) -> dict:
    return json.loads((euroc_root / "split.json").read_text(encoding="utf-8"))


@pytest.fixture
def sim_sequence() -> Sequence:
    return sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=10.0, rate_hz=200.0, seed=7)


@pytest.fixture
def tmp_sequence(tmp_path: Path, sim_sequence: Sequence) -> Path:
    folder = tmp_path / "SIM_01"
    sim.write_asl(sim_sequence, folder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    return folder


@pytest.fixture(scope="module")
def http(srv):
    """An HTTP client for the module's own real-uvicorn `srv` fixture (each test module defines `srv`
    with the settings it needs)."""
    import httpx

    with httpx.Client(base_url=srv.url, timeout=20) as c:
        yield c


# ---------------------------------------------------------------------------------------------
# The fast tier (`make test-fast`): markers applied here to each test by what it needs, so that no test
# file has to remember them. A test is
# - `server` when it starts a real server (its fixtures include `srv`/`http`, or its code, or a fixture
#   of its module, calls `running_server` / uvicorn),
# - `euroc` when it reads the benchmark's recordings or other real data (EuRoC, TUM-VI, the published
#   estimates),
# - `torch` when its module imports torch or the torch side of `training`,
# - `train` when it trains a model (`train_run`, `orinet train`, the recipe).
# `make test-fast` deselects all four and `slow`; `make test` runs everything.

import inspect
import types

_SERVER_FIXTURES = {"srv", "http", "server", "live_server"}
_DATA_FIXTURES = {"euroc_root", "split", "orinet_published_root", "tumvi_root", "tumvi_raw_root"}
_SERVER_WORDS = ("running_server(", "start_server(", "uvicorn.run(", "uvicorn.Server(", "orinet serve", '"serve"')
_DATA_WORDS = ("euroc_path(", "euroc_root(", "tumvi", "published_path(", "BASELINES.md")
_TRAIN_WORDS = ("train_run(", '"train"', "run_recipe(", "recipe.run(", "fit_learned(", "fit_tilt(")
_TORCH_MODULES = ("torch", "training.networks.model", "training.networks.train", "training.networks.variants", "training.networks.windows",
                  "export.onnx_export")


def _source(obj) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _module_imports_torch(module: types.ModuleType) -> bool:
    for value in vars(module).values():
        name = getattr(value, "__module__", None) if not isinstance(value, types.ModuleType) else value.__name__
        if isinstance(name, str) and any(name == m or name.startswith(m + ".") for m in _TORCH_MODULES):
            return True
    return False


_module_cache: dict[str, tuple[bool, str]] = {}


def _module_facts(module: types.ModuleType) -> tuple[bool, str]:
    """(imports torch, the module's source) once per module."""
    key = module.__name__
    if key not in _module_cache:
        _module_cache[key] = (_module_imports_torch(module), _source(module))
    return _module_cache[key]


def _fixture_sources(item) -> str:
    """The source of every fixture the test uses that is defined in its own module (where a module's
    `srv` fixture starts its server)."""
    module = item.module
    out = []
    for name in getattr(item, "fixturenames", ()):
        fn = vars(module).get(name)
        if fn is not None:
            out.append(_source(getattr(fn, "__wrapped__", fn)))
    return "\n".join(out)


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        module = getattr(item, "module", None)
        fn = getattr(item, "function", None)
        if module is None or fn is None:
            continue
        fixtures = set(getattr(item, "fixturenames", ()))
        imports_torch, _ = _module_facts(module)
        code = _source(fn) + "\n" + _fixture_sources(item)
        if fixtures & _SERVER_FIXTURES or any(w in code for w in _SERVER_WORDS):
            item.add_marker(pytest.mark.server)
        if fixtures & _DATA_FIXTURES or any(w in code for w in _DATA_WORDS):
            item.add_marker(pytest.mark.euroc)
        if imports_torch:
            item.add_marker(pytest.mark.torch)
        if any(w in code for w in _TRAIN_WORDS):
            item.add_marker(pytest.mark.train)
