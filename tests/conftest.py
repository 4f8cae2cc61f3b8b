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
