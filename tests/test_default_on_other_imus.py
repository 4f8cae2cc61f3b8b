"""The default never misleads on an IMU it has not learned: `orinet estimate` with no flags (`--method
auto`) keeps the default model on its own IMU and runs a generic filter, with a warning naming why, on
another — simulated IMUs at 100 and 400 Hz with another bias and noise, with and without a rest, and the
TUM-VI rooms (a BMI160) against the EuRoC default — scoring within 15 % (+0.15°) of the best generic filter
run the same way. On EuRoC's own flights it keeps the model and says nothing of another IMU."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence, first_state_align
from service.core.imu_check import NO_REST_RATIO_MAX, check_imu, innovation_energy
from service.core.imu_profile import ImuProfile
from service.core.models import default_model_name, read_card, resolve_model_path
from service.formats.euroc import load_sequence
from service.workflows import estimation
from tests.helpers import require_tumvi

GENERIC = [("vqf", "auto"), ("vqf", "none"), ("vqf-calibrated", "auto"), ("madgwick-calibrated", "auto")]
MISMATCH = "does not look like"


def _theta(res, aligned) -> float:
    k = np.searchsorted(res.t_ns, aligned.t_ns)
    est = first_state_align(res.quat_wxyz[k], aligned.quat_gt_wxyz)
    return float(np.mean(quat.distance_deg(est, aligned.quat_gt_wxyz)))


def _other_imu(rate_hz: float, rest_s: float, seed: int):
    # a cheaper IMU than EuRoC's: 3× the gyro noise, a bias EuRoC's ADIS16448 never had
    return sim.simulate(sim.SmoothMotion(rest_s=rest_s), duration_s=60.0, rate_hz=rate_hz,
                        gyro_bias_rad_s=(0.012, -0.006, -0.015), noise_density=3 * sim.ADIS16448_GYRO_NOISE_DENSITY,
                        seed=seed, name=f"OTHER_{rate_hz:g}")


def _default_card():
    return read_card(resolve_model_path(default_model_name()))


@pytest.mark.parametrize(("rate_hz", "rest_s"), [(100.0, 3.0), (100.0, 0.0), (400.0, 3.0), (400.0, 0.0)])
def test_another_imu_gets_a_generic_filter_as_good_as_the_best_and_a_warning(rate_hz, rest_s):
    seq = _other_imu(rate_hz, rest_s, seed=11)
    a = align_sequence(seq)
    res = estimation.estimate(seq.imu)  # no flags, as `orinet estimate FILE --out OUT`
    assert res.method == "auto"
    assert res.resolved_method == (estimation.FALLBACK_WITH_REST if rest_s else estimation.FALLBACK_WITHOUT_REST)
    warning = next(w for w in res.warnings if MISMATCH in w)
    assert ("bias at the recording's rest" in warning) if rest_s else ("innovation ratio" in warning)
    best = min(_theta(estimation.estimate(seq.imu, m, rest=r), a) for m, r in GENERIC)
    assert _theta(res, a) <= 1.15 * best + 0.15
    # forced: the model runs, and the same reason is given
    forced = estimation.estimate(seq.imu, "orinet")
    assert forced.resolved_method.startswith("orinet:")
    assert any(MISMATCH in w and "as asked" in w for w in forced.warnings)


def test_the_innovation_test_tells_the_cards_bias_from_another():
    """On a recording of an IMU with the card's bias the card's bias explains the accelerometer far better
    than none; with a bias of zero it does not."""
    card = _default_card()
    b = card.imu.gyro_bias_mean_rad_s
    own = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=40.0, rate_hz=200.0, gyro_bias_rad_s=tuple(b), seed=2)
    other = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=40.0, rate_hz=200.0,
                         gyro_bias_rad_s=(0.0, 0.0, 0.0), seed=2)
    r_own = innovation_energy(own.imu, b) / innovation_energy(own.imu, np.zeros(3))
    r_other = innovation_energy(other.imu, b) / innovation_energy(other.imu, np.zeros(3))
    assert r_own < NO_REST_RATIO_MAX < 1.0 < r_other
    assert check_imu(card.imu, own.imu, None, has_graphs=False).matches
    assert not check_imu(card.imu, other.imu, None, has_graphs=False).matches


def test_rate_is_decisive_for_a_network_and_a_note_for_the_learned_filter():
    profile = ImuProfile(200.0, np.zeros(3), np.zeros(3), np.zeros(3))
    seq = sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=10.0, rate_hz=100.0, gyro_bias_rad_s=(0, 0, 0), seed=3)
    rest = np.zeros(3)
    net = check_imu(profile, seq.imu, rest, has_graphs=True)
    filt = check_imu(profile, seq.imu, rest, has_graphs=False)
    assert not net.matches and "100.0 Hz, 50 % from the 200.0 Hz" in net.reasons[0]
    assert filt.matches and filt.notes and not filt.reasons


@pytest.mark.parametrize("room", ["dataset-room1_512_16", "dataset-room3_512_16", "dataset-room5_512_16"])
def test_tumvi_rooms_against_the_euroc_default(room):
    seq = load_sequence(require_tumvi() / room)
    a = align_sequence(seq)
    res = estimation.estimate(seq.imu)
    assert res.resolved_method == estimation.FALLBACK_WITHOUT_REST and any(MISMATCH in w for w in res.warnings)
    best = min(_theta(estimation.estimate(seq.imu, m, rest=r), a) for m, r in GENERIC)
    assert _theta(res, a) <= 1.15 * best + 0.15


@pytest.mark.parametrize("rest", ["auto", "none"])
@pytest.mark.parametrize("flight", ["MH_04_difficult", "V1_01_easy"])
def test_euroc_flights_keep_the_default_model_without_a_word_of_another_imu(euroc_root, flight, rest):
    seq = load_sequence(euroc_root / flight)
    res = estimation.estimate(seq.imu, rest=rest)
    assert res.resolved_method == f"orinet:{default_model_name()}"
    assert not any(MISMATCH in w for w in res.warnings)


def test_a_bag_copy_carries_no_euroc_uncertainty_for_another_imu():
    seq = _other_imu(100.0, 0.0, seed=12)
    res = estimation.estimate(seq.imu, "vqf-calibrated")
    assert res.imu_matches is False and res.metadata()["imu_matches"] is False
    np.testing.assert_array_equal(estimation.orientation_covariance(res.resolved_method, same_imu=res.imu_matches),
                                  np.zeros(9))
    measured = estimation.orientation_covariance("vqf-calibrated", same_imu=True)
    assert measured[0] > 0 and measured[0] == measured[4] == measured[8]


def test_the_cli_and_post_estimate_fall_back_the_same_way(tmp_path):
    """`orinet estimate FILE --out OUT` with no flags and `POST /estimate` with no options, on a simulated
    100 Hz IMU without a rest: exit 0 / a finished job, the generic filter named in the header and the
    result, the reason in the warnings, the same orientations."""
    from service.api.settings import Settings
    from tests.cli_files import run_cli
    from tests.helpers import no_keepalive_client, wait_job
    from tests.server import running_server

    seq = _other_imu(100.0, 0.0, seed=13)
    sim.write_asl(seq, tmp_path / "OTHER", gyro_bias_rad_s=(0.012, -0.006, -0.015))
    csv = tmp_path / "OTHER" / "mav0" / "imu0" / "data.csv"
    rc, _, err = run_cli("estimate", str(csv), "--out", str(tmp_path / "o.csv"), "--quiet")
    assert rc == 0 and MISMATCH in err
    text = (tmp_path / "o.csv").read_text()
    assert f"# method: {estimation.FALLBACK_WITHOUT_REST}" in text.splitlines()
    with running_server(Settings()) as srv, no_keepalive_client(srv.url) as http:
        r = http.post("/estimate", files={"imu": ("data.csv", csv.read_bytes())})
        assert r.status_code == 202, r.text
        job = wait_job(http, r.json()["status_url"])
        assert job["status"] == "done", job
        res = job["result"]
        assert res["method"] == "auto" and res["resolved_method"] == estimation.FALLBACK_WITHOUT_REST
        assert res["imu_matches"] is False and any(MISMATCH in w for w in res["warnings"])
        served = http.get(res["estimate_url"]).text
    rows = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert rows == [ln for ln in served.splitlines() if not ln.startswith("#")]
