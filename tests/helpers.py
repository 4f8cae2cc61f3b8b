"""Helpers for test modules, imported as `tests.helpers` (pytest runs from the repository root).

- `tumvi_path()`: where the TUM-VI recordings are (the ASL layout with `split.json`), beside the EuRoC
  root: `<euroc>/../tumvi` (`service.paths.euroc_root()`, so `ORINET_EUROC` moves it too).
- `require_tumvi()`: that path, or the calling test skipped with a reason that names it (`require_tumvi_raw()`:
  the raw rooms beside it). A module that
  needs the data wraps it in its own `tumvi_root` fixture (a name conftest.py marks as real data).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from service import paths


def tumvi_path() -> Path:
    return paths.euroc_root().parent / "tumvi"


def require_tumvi_raw() -> Path:
    """The raw TUM-VI rooms (`<euroc>/../tumvi-raw`: the BMI160 without its calibration), or the calling
    test skipped with a reason that names the path."""
    root = paths.euroc_root().parent / "tumvi-raw"
    if not (root / "split.json").is_file():
        pytest.skip(f"raw TUM-VI data not found at {root} (expected beside the EuRoC root)")
    return root


def require_tumvi() -> Path:
    root = tumvi_path()
    if not (root / "split.json").is_file():
        pytest.skip(f"TUM-VI data not found at {root} (expected beside the EuRoC root; set ORINET_EUROC "
                    "to move both)")
    return root


def no_keepalive_client(url: str):
    """An httpx client without keep-alive, for tests that run the CLI for seconds between requests: past
    uvicorn's 5 s keep-alive, a request on a connection the server is closing meets a reset."""
    import httpx

    return httpx.Client(base_url=url, timeout=20, limits=httpx.Limits(max_keepalive_connections=0))


def wait_job(http, url: str, timeout_s: float = 120.0) -> dict:
    """Poll a job's status URL until it is done, failed or cancelled (AssertionError after `timeout_s`)."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = http.get(url).json()
        if j["status"] in ("done", "failed", "cancelled"):
            return j
        time.sleep(0.05)
    raise AssertionError(f"job {url} not finished within {timeout_s} s")
