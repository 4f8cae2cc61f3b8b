"""The foundation on the real EuRoC data: readers, alignment and metrics against known results.

Known results: row counts of `PROVENANCE.txt`, the OriNet published estimates' θ_D
(`orinet_published/README.md`, `BASELINES.md`) and the gyro-integration anchors of `BASELINES.md`.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from service.core import metrics
from service.core import quaternion as quat
from service.core.alignment import align_sequence, first_state_align, groundtruth_at
from service.core.types import Sequence
from service.formats.estimates import read_estimate_csv
from service.formats.euroc import load_sequence

pytestmark = pytest.mark.slow

# θ_D mean (deg) of the authors' estimates, first-state aligned, GT interpolated at their instants
PUBLISHED_THETA_D = {
    "MH_02_easy": 5.10,
    "MH_04_difficult": 7.67,
    "V1_03_difficult": 12.30,
    "V2_02_medium": 9.21,
    "V1_01_easy": 5.17,
}
# BASELINES.md: exact gyro integration from the GT start, raw and with the bias from the first 2 s
RAW_THETA_D = {
    "MH_02_easy": 114.78,
    "MH_04_difficult": 121.37,
    "V1_03_difficult": 112.47,
    "V2_02_medium": 108.50,
    "V1_01_easy": 105.65,
}
CALIBRATED_2S_THETA_D = {
    "MH_02_easy": 0.54,
    "MH_04_difficult": 0.89,
    "V1_03_difficult": 1.11,
    "V2_02_medium": 1.46,
    "V1_01_easy": 2.49,
}


@cache
def _load(root: str, name: str) -> Sequence:
    return load_sequence(Path(root) / name)


def provenance_rows(root: Path) -> dict[tuple[str, str], int]:
    """{(sequence, 'imu0' | 'ground truth'): rows} parsed from PROVENANCE.txt."""
    out = {}
    pattern = re.compile(r"^(\w+) (imu0|ground truth): .*\((\d+) rows\)\s*$")
    for line in (root / "PROVENANCE.txt").read_text(encoding="utf-8").splitlines():
        m = pattern.match(line)
        if m:
            out[(m.group(1), m.group(2))] = int(m.group(3))
    return out


def test_all_sequences_load_with_provenance_row_counts(euroc_root: Path, split: dict):
    rows = provenance_rows(euroc_root)
    names = sorted(split["train"] + split["test"])
    assert len(names) == 11
    assert sorted({name for name, _ in rows}) == names
    for name in names:
        seq = _load(str(euroc_root), name)
        assert seq.name == name
        assert len(seq.imu) == rows[(name, "imu0")], name
        assert len(seq.groundtruth) == rows[(name, "ground truth")], name
        assert seq.warnings == [], name  # no interval above 1.5× the median in any EuRoC file
        dt_s = np.diff(seq.imu.t_ns) * 1e-9  # ns → s
        assert abs(np.median(dt_s) - 0.005) < 1e-6, name  # ADIS16448 at 200 Hz
        np.testing.assert_allclose(np.linalg.norm(seq.groundtruth.quat_wxyz, axis=1), 1.0, atol=1e-12)


def test_split_is_table_i_of_the_paper(split: dict):
    assert split["test"] == ["MH_02_easy", "MH_04_difficult", "V1_03_difficult", "V2_02_medium", "V1_01_easy"]
    assert not set(split["train"]) & set(split["test"])


@pytest.mark.parametrize("name", list(PUBLISHED_THETA_D))
def test_orinet_published_estimates_score(euroc_root: Path, orinet_published_root: Path, name: str):
    seq = _load(str(euroc_root), name)
    est = read_estimate_csv(orinet_published_root / f"{name}.csv")
    assert est.layout == "orinet_published"
    mask, q_gt = groundtruth_at(seq, est.t_ns)
    assert np.count_nonzero(mask) == len(est.t_ns)  # every published instant lies inside the GT span
    # the authors' own GT column is EuRoC's ground truth at those instants (6-decimal rounding aside)
    assert np.max(quat.distance_deg(est.quat_gt_wxyz, q_gt)) < 1e-3
    aligned = first_state_align(est.quat_wxyz[mask], q_gt)
    table = metrics.table_v(aligned, q_gt)
    assert abs(table.theta_d_mean_deg - PUBLISHED_THETA_D[name]) < 0.05
    assert table.theta_d_mean_deg <= table.theta_d_rmse_deg <= table.theta_d_max_deg  # RMSE ≥ mean (Jensen)


def _integrate(name: str, root: Path, bias_window_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Exact integration from the GT start; bias = mean(measured − true rate) over the first window."""
    a = align_sequence(_load(str(root), name))
    dt_s = a.dt_s
    gyro = a.gyro_rad_s[:-1]  # sample k is held over [t_k, t_{k+1}]
    if bias_window_s is not None:
        k = len(a.head(bias_window_s)) - 1
        true_rate = quat.rate_from_quaternions(a.quat_gt_wxyz[: k + 1], dt_s[:k])
        gyro = gyro - np.mean(gyro[:k] - true_rate, axis=0)
    return quat.integrate_gyro(a.quat_gt_wxyz[0], gyro, dt_s), a.quat_gt_wxyz


@pytest.mark.parametrize("name", list(RAW_THETA_D))
def test_gyro_integration_anchors(euroc_root: Path, name: str):
    raw, gt = _integrate(name, euroc_root, None)
    assert abs(metrics.table_v(raw, gt).theta_d_mean_deg - RAW_THETA_D[name]) < 0.01
    cal, gt = _integrate(name, euroc_root, 2.0)
    assert abs(metrics.table_v(cal, gt).theta_d_mean_deg - CALIBRATED_2S_THETA_D[name]) < 0.01


def test_v1_01_initial_rest(euroc_root: Path):
    """V1_01_easy starts at rest: over the first 0.5 s ground truth moves < 0.1°, calibrated integration
    stays within 0.1° of it, and raw integration (bias ≈ 0.08 rad/s) is already off by more than 1°."""
    a = align_sequence(_load(str(euroc_root), "V1_01_easy")).head(0.5)
    assert np.max(quat.distance_deg(a.quat_gt_wxyz, a.quat_gt_wxyz[0])) < 0.1
    cal, gt = _integrate("V1_01_easy", euroc_root, 2.0)
    raw, _ = _integrate("V1_01_easy", euroc_root, None)
    n = len(a)
    assert np.max(quat.distance_deg(cal[:n], gt[:n])) < 0.1
    assert quat.distance_deg(raw[n - 1], gt[n - 1]) > 1.0
