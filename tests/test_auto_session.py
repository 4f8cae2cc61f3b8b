"""A session with no flags (`method` left to `auto`) never misleads either: over a real uvicorn, on a
simulated IMU that is not the default model's (100 Hz, another bias, 3× the noise), with and without a
rest, and on a TUM-VI room (a BMI160), the start chooses the generic filter `orinet estimate` chooses on
the same file, names it (`resolved_method`), says why in a frame's warnings, answers every sample, and
scores within 15 % (+0.15°) of the best generic filter run offline. On a EuRoC flight it keeps the default
model and says nothing of another IMU. A started `auto` session restored from its saved state keeps the
method it chose, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from server import running_server

from benchmarks.session_table import push_frame, session_table
from service.api.runtime.sessions import AUTO_CHECK_SECONDS
from service.api.runtime.store import MemoryStore, SqliteStore
from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence, first_state_align
from service.core.models import default_model_name, read_card, resolve_model_path
from service.core.streaming import Emitted, Samples
from service.formats.euroc import load_sequence
from service.workflows import estimation
from tests.helpers import require_tumvi

GENERIC = [("vqf", "auto"), ("vqf", "none"), ("vqf-calibrated", "auto"), ("madgwick-calibrated", "auto")]
MISMATCH = "does not look like"
BIAS = (0.012, -0.006, -0.015)


@pytest.fixture(scope="module")
def client():
    with running_server(Settings(max_samples_per_frame=2000)) as s, Client(s.url) as c:
        yield c


def _other_imu(rest_s: float, seed: int):
    return sim.simulate(sim.SmoothMotion(rest_s=rest_s), duration_s=60.0, rate_hz=100.0, gyro_bias_rad_s=BIAS,
                        noise_density=3 * sim.ADIS16448_GYRO_NOISE_DENSITY, seed=seed, name="OTHER_100")


def _theta(t_ns, quat_wxyz, aligned) -> float:
    k = np.searchsorted(t_ns, aligned.t_ns)
    keep = k < len(t_ns)
    est = first_state_align(quat_wxyz[k[keep]], aligned.quat_gt_wxyz[keep])
    return float(np.mean(quat.distance_deg(est, aligned.quat_gt_wxyz[keep])))


def _stream(client: Client, imu, **create) -> tuple[dict, Quaternions, dict]:
    """Create a session (no method: the server's default), stream the whole recording, flush."""
    r = client._http.post("/sessions", json=create)
    assert r.status_code == 201, r.text
    made = r.json()
    assert made["method"] == "auto"
    with client.stream(made["session_id"], frame_samples=500) as stream:
        assert stream.hello["resolved_method"] is None  # not chosen before the start
        out = Quaternions.concat([stream.send(imu.t_ns[k:k + 500], imu.gyro_rad_s[k:k + 500], imu.accel_m_s2[k:k + 500])
                                  for k in range(0, len(imu.t_ns), 500)] + [stream.flush()])
        out.warnings[:0] = stream.hello.get("warnings", [])
    return made, out, client.session(made["session_id"])


@pytest.mark.parametrize("rest_s", [3.0, 0.0])
def test_a_session_on_another_imu_runs_the_generic_filter_the_cli_runs(client, rest_s):
    """The recording of `tests/test_default_on_other_imus.py` (seed 11), where `orinet estimate` is held to
    the same bound. (The bound is not a law: on simulated seed 21 with a rest, vqf-calibrated scores 1.27°
    where madgwick-calibrated scores 0.63°; on twelve other simulated seeds and on TUM-VI's rooms the
    fallback was within it. The session is held to the CLI's own figure on the same file as well.)"""
    seq = _other_imu(rest_s, seed=11)
    aligned = align_sequence(seq)
    create = {"auto_calibrate": rest_s} if rest_s else {}
    _, out, info = _stream(client, seq.imu, **create)
    offline = estimation.estimate(seq.imu, rest=f"{rest_s:g}" if rest_s else "none")
    theta = _theta(out.t_ns, out.quat_wxyz, aligned)
    assert theta <= 1.10 * _theta(offline.t_ns, offline.quat_wxyz, aligned) + 0.15
    assert info["resolved_method"] == offline.resolved_method == (
        estimation.FALLBACK_WITH_REST if rest_s else estimation.FALLBACK_WITHOUT_REST)
    assert any(MISMATCH in w and info["resolved_method"] in w for w in out.warnings), out.warnings
    assert out.t_ns.tolist() == seq.imu.t_ns.tolist()  # every sample answered, in order
    best = min(_theta(r.t_ns, r.quat_wxyz, aligned)
               for r in (estimation.estimate(seq.imu, m, rest=rest) for m, rest in GENERIC))
    assert theta <= 1.15 * best + 0.15


def test_a_session_on_a_tumvi_room_runs_the_generic_filter(client):
    seq = load_sequence(require_tumvi() / "dataset-room1_512_16")
    aligned = align_sequence(seq)
    _, out, info = _stream(client, seq.imu)
    assert info["resolved_method"] == estimation.FALLBACK_WITHOUT_REST
    assert any(MISMATCH in w for w in out.warnings) and len(out.t_ns) == len(seq.imu.t_ns)
    best = min(_theta(r.t_ns, r.quat_wxyz, aligned)
               for r in (estimation.estimate(seq.imu, m, rest=rest) for m, rest in GENERIC))
    assert _theta(out.t_ns, out.quat_wxyz, aligned) <= 1.15 * best + 0.15


def test_a_session_on_a_euroc_flight_keeps_the_default_model(client, euroc_root):
    seq = load_sequence(euroc_root / "V1_01_easy")
    n = 20 * 200  # 20 s: past the 10 s check
    imu = type(seq.imu)(seq.imu.t_ns[:n], seq.imu.gyro_rad_s[:n], seq.imu.accel_m_s2[:n])
    _, out, info = _stream(client, imu)
    assert info["resolved_method"] == f"orinet:{default_model_name()}"
    assert not any(MISMATCH in w for w in out.warnings) and len(out.t_ns) == n
    # no rest, no bias: the model runs what its card runs when nothing is measured
    card = read_card(resolve_model_path(default_model_name()))
    assert info["running_method"] == (card.none_classical or card.classical)[0]


def test_the_start_waits_the_check_seconds_then_answers_what_it_buffered(client):
    """Without a rest, an `auto` session holds its replies for `AUTO_CHECK_SECONDS`: the frame that
    completes them is answered with everything buffered."""
    seq = _other_imu(0.0, seed=22)
    imu = seq.imu
    r = client._http.post("/sessions", json={})
    sid = r.json()["session_id"]
    k_start = int(np.searchsorted(imu.t_ns - imu.t_ns[0], int(AUTO_CHECK_SECONDS * 1e9)))
    with client.stream(sid, frame_samples=2000) as stream:
        first = stream.send(imu.t_ns[:k_start], imu.gyro_rad_s[:k_start], imu.accel_m_s2[:k_start])
        assert len(first.t_ns) == 0
        second = stream.send(imu.t_ns[k_start:k_start + 10], imu.gyro_rad_s[k_start:k_start + 10],
                             imu.accel_m_s2[k_start:k_start + 10])
    assert second.t_ns.tolist() == imu.t_ns[:k_start + 10].tolist()


def _frames(imu, size: int):
    for a in range(0, len(imu.t_ns), size):
        yield Samples(imu.t_ns[a:a + size], imu.gyro_rad_s[a:a + size], imu.accel_m_s2[a:a + size])


def test_a_restored_auto_session_keeps_the_method_it_chose(tmp_path):
    """Saved after every frame; a fresh table (another process) restores it after the start and streams
    the rest: the same generic filter, the same quaternions as an uninterrupted stream."""
    seq = _other_imu(0.0, seed=23)
    frames = list(_frames(seq.imu, 250))[:16]  # 40 s at 100 Hz: the start at 10 s, the restore at 25 s
    whole_table = session_table(MemoryStore())
    s = whole_table.create("auto", None, None, None)
    whole = Emitted.concat([push_frame(s, f)[0] for f in frames])
    assert s.resolved_method == estimation.FALLBACK_WITHOUT_REST

    store = SqliteStore(tmp_path / "state.sqlite")
    table = session_table(store)
    first = table.create("auto", None, None, None)
    head = []
    for f in frames[:10]:
        out, op = push_frame(first, f)
        head.append(out)
        table.durable.save(first, [], op)
    assert first.resolved_method == estimation.FALLBACK_WITHOUT_REST
    store.close()
    again = session_table(SqliteStore(tmp_path / "state.sqlite"))
    restored = again.get(first.session_id)
    assert restored is not first and restored.resolved_method == estimation.FALLBACK_WITHOUT_REST
    rest = [push_frame(restored, f)[0] for f in frames[10:]]
    got = Emitted.concat(head + rest)
    assert got.t_ns.tolist() == whole.t_ns.tolist()
    np.testing.assert_array_equal(got.quat_wxyz, whole.quat_wxyz)


def test_a_gate_asked_for_the_model_does_not_break_the_generic_filter_chosen_instead():
    """`gate` applies to a network; the default here is not one, so the gate is refused at create.
    A gate given to `auto` with a network default would reach the fallback: `_make_chosen` drops it."""
    from service.api.runtime.methods import ResolvedMethod
    from service.api.runtime.sessions import _make_chosen
    from service.core.gates import Gate

    table = session_table(MemoryStore())
    chosen = ResolvedMethod(estimation.FALLBACK_WITHOUT_REST, None)
    q0, b = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    assert _make_chosen(table._registry, chosen, q0, b, Gate.WEIGHTING) is not None  # no "gate applies to …"


def test_a_model_without_an_imu_block_streams_the_gyro_alone_from_a_rest():
    """`compact-paper` (gyro-only, a card with no `imu` block): with `auto_calibrate` and an initial
    quaternion the start needs no accelerometer (there is no IMU check to make)."""
    table = session_table(MemoryStore())
    s = table.create("orinet:compact-paper", [1.0, 0.0, 0.0, 0.0], None, None, auto_calibrate_s=0.5)
    assert s.needs_accel is False
    t = 10**18 + np.arange(300, dtype=np.int64) * 5_000_000
    push_frame(s, Samples(t, np.zeros((300, 3)), None))
    assert s.started and s.resolved_method == "orinet:compact-paper"


def test_an_auto_session_flushed_before_the_check_keeps_the_model_and_says_so():
    seq = _other_imu(0.0, seed=24)
    imu = seq.imu
    table = session_table(MemoryStore())
    s = table.create("auto", None, None, None)
    push_frame(s, Samples(imu.t_ns[:100], imu.gyro_rad_s[:100], imu.accel_m_s2[:100]))  # 1 s at 100 Hz
    flushed = s.streamer.flush()
    warned = s.adopt_started(lambda st: None)
    assert len(flushed.t_ns) == 100 and s.resolved_method == f"orinet:{default_model_name()}"
    assert any("before the IMU could be checked" in w for w in warned), warned
