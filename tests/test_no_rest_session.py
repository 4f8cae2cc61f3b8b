"""A session with nothing measured runs what its model's card runs then (`core.no_rest.NoRestStart`).

The default card names a `none` method (`classical.none`: the learned filter on the bias VQF estimates from
the IMU's learned constant) beside its own (the learned filter). A session created with no bias and no rest holds both and decides at the first
event: a calibration before the first sample runs the card's own method; the first sample with nothing
measured runs the `none` method, exactly as `orinet evaluate --calibration none` runs the card.
"""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from service.api.runtime import snapshot
from service.api.runtime.methods import MethodRegistry
from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import catalogue
from service.core import quaternion as quat
from service.core.alignment import align_sequence
from service.core.no_rest import NoRestStart
from service.core.segment import WORLD_UP_NONE
from service.core.streaming import Emitted, Samples
from service.errors import SessionError
from service.formats.euroc import load_sequence
from service.workflows import evaluation
from tests.helpers import wait_job
from tests.server import running_server

DEFAULT = "orinet:learned-recipe"
Q0 = np.array([0.9, 0.1, -0.2, 0.3]) / np.linalg.norm([0.9, 0.1, -0.2, 0.3])


def _samples(n: int = 600, k0: int = 0) -> Samples:
    """A slow turn about a tilted axis at 200 Hz, the accelerometer reading the up of the start."""
    k = np.arange(k0, k0 + n)
    g = np.c_[0.1 * np.sin(k * 0.01), np.full(n, 0.05), -0.02 * np.cos(k * 0.003)]
    a = np.tile(quat.rotate(quat.conjugate(Q0), np.array([0.0, 0.0, 9.81])), (n, 1)) + 0.01 * np.sin(k)[:, None]
    return Samples(1_000_000_000 + k.astype(np.int64) * 5_000_000, g, a)


def _cut(s: Samples, i: int, j: int) -> Samples:
    return Samples(s.t_ns[i:j], s.gyro_rad_s[i:j], s.accel_m_s2[i:j])


@pytest.fixture(scope="module")
def default():
    reg = MethodRegistry()
    resolved = reg.resolve(DEFAULT)
    card = reg.card_of(resolved.model_name)
    assert card.none_classical is not None and card.none_classical[0] != card.classical[0]
    return reg, resolved, card


def _wrapper(default) -> NoRestStart:
    reg, resolved, card = default
    s = reg.make_streamer(resolved, Q0, card.no_rest_bias_rad_s, None, nothing_measured=True)
    assert isinstance(s, NoRestStart)
    return s


def _plain(method_gains, bias) -> object:
    return catalogue.make_streamer(method_gains[0], Q0, bias, **method_gains[1])


def _none(card, bias) -> object:
    """The card's `none` method alone, in the `none` protocol's up (+z) when it takes one, as sessions run it."""
    method, gains = card.none_classical
    up = {"world_up": WORLD_UP_NONE.copy()} if catalogue.get(method).takes_world_up else {}
    return catalogue.make_streamer(method, Q0, bias, **up, **gains)


def _same(a: Emitted, b: Emitted) -> None:
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)


def test_nothing_measured_runs_the_cards_none_method_with_its_constant_to_the_bit(default):
    _, _, card = default
    s, x = _wrapper(default), _samples()
    assert s.running_method is None
    got = Emitted.concat([s.push(_cut(x, 0, 7)), s.push(_cut(x, 7, 600)), s.flush()])
    assert s.running_method == card.none_classical[0] == "sins-tilt-vqf-bias"
    ref = _none(card, card.no_rest_bias_rad_s)
    _same(got, Emitted.concat([ref.push(x), ref.flush()]))
    own = _plain(card.classical, card.no_rest_bias_rad_s)
    assert not np.array_equal(own.push(x).quat_wxyz, got.quat_wxyz)  # the two methods do differ here


def test_a_calibration_before_the_first_sample_runs_the_cards_own_method(default):
    _, _, card = default
    s, x, bias = _wrapper(default), _samples(), np.array([0.002, -0.001, 0.003])
    s.set_bias(bias)
    assert s.running_method == card.classical[0] == "sins-tilt"
    np.testing.assert_array_equal(s.bias_rad_s, bias)
    ref = _plain(card.classical, card.no_rest_bias_rad_s)
    ref.set_bias(bias)
    _same(s.push(x), ref.push(x))


def test_a_calibration_after_the_first_sample_calibrates_the_none_method(default):
    """A bias given as the own method takes it (a rest's plus its learned offset) goes to the running
    `none` method without that offset."""
    _, _, card = default
    s, x, bias = _wrapper(default), _samples(), np.array([0.002, -0.001, 0.003])
    ref = _none(card, card.no_rest_bias_rad_s)
    _same(s.push(_cut(x, 0, 300)), ref.push(_cut(x, 0, 300)))
    s.set_bias(bias)
    ref.set_bias(bias - card.rest_bias_offset_rad_s)
    np.testing.assert_array_equal(s.bias_rad_s, bias - card.rest_bias_offset_rad_s)
    assert s.running_method == "sins-tilt-vqf-bias"
    _same(s.push(_cut(x, 300, 600)), ref.push(_cut(x, 300, 600)))
    with pytest.raises(SessionError, match="before the first sample"):
        s.set_world_up([0.0, 0.0, 1.0])


def test_the_wrapper_restores_from_a_snapshot_mid_stream_to_the_bit(default):
    x = _samples()
    whole = _wrapper(default)
    ref = whole.push(x)
    s = _wrapper(default)
    head = s.push(_cut(x, 0, 250))
    state, replay = snapshot.encode_state(s)
    assert not replay
    text = snapshot.dumps({"version": snapshot.VERSION, "s": state})
    back = snapshot.overlay(_wrapper(default), snapshot.loads(text)["s"])
    assert back.running_method == "sins-tilt-vqf-bias"
    _same(Emitted.concat([head, back.push(_cut(x, 250, 600))]), ref)


def test_a_call_the_streamers_refuse_chooses_nothing(default):
    s, x = _wrapper(default), _samples()
    with pytest.raises(SessionError):
        s.set_world_up([0.0, 0.0, 0.0])
    with pytest.raises(SessionError):
        s.set_bias([np.nan, 0.0, 0.0])
    no_up = NoRestStart(_plain(("sins-calibrated", {}), np.zeros(3)), _plain(default[2].none_classical, np.zeros(3)),
                        "sins-calibrated", default[2].none_classical[0])
    with pytest.raises(SessionError, match="sins-calibrated.*takes no world up"):
        no_up.set_world_up([0.0, 0.0, 1.0])
    assert no_up.chosen is None
    with pytest.raises(SessionError):
        s.push(Samples(x.t_ns[::-1].copy(), x.gyro_rad_s, x.accel_m_s2))  # t_ns decreasing
    assert s.chosen is None
    s.set_bias([0.001, 0.0, 0.0])
    assert s.running_method == "sins-tilt"


def test_a_session_stored_before_the_wrapper_is_restored_as_it_ran(default, tmp_path):
    """A session with nothing measured stored by a version that ran the card's own method (its state that
    method's, not a `NoRestStart`'s) is restored into that method and goes on to the bit."""
    from benchmarks.session_table import Q0 as TABLE_Q0
    from benchmarks.session_table import push_frame, session_table
    from service.api.runtime.store import SqliteStore
    from service.api.runtime.worker import Target

    x = _samples()
    frames = [_cut(x, a, a + 50) for a in range(0, 600, 50)]
    spec = {"method": DEFAULT, "initial_quaternion": TABLE_Q0, "gyro_bias_rad_s": None, "gate": None}
    store = SqliteStore(tmp_path / "state.sqlite")
    table = session_table(store)
    s = table.create(**spec)
    assert isinstance(s.streamer, NoRestStart)
    s.streamer = s.streamer.own  # what the earlier version built for this spec
    s.target = Target(s.streamer, None)
    whole = []
    for f in frames[:5]:
        out, op = push_frame(s, f)
        whole.append(out)
        table.durable.save(s, [], op)
    sid = s.session_id
    ref = s.streamer
    store.close()
    again = session_table(SqliteStore(tmp_path / "state.sqlite"))
    back = again.get(sid)
    assert type(back.streamer) is type(ref) and not isinstance(back.streamer, NoRestStart)
    for f in frames[5:]:
        _same(push_frame(back, f)[0], ref.push(f))


def test_without_a_none_method_or_with_a_bias_nothing_is_wrapped(default):
    reg, resolved, card = default
    assert not isinstance(reg.make_streamer(resolved, Q0, card.no_rest_bias_rad_s, None), NoRestStart)
    plain = reg.resolve("sins-tilt")
    assert not isinstance(reg.make_streamer(plain, Q0, np.zeros(3), None, nothing_measured=True), NoRestStart)


@pytest.mark.slow
def test_a_live_session_with_nothing_measured_equals_offline_none(euroc_root):
    """V1_01_easy (a test flight; nothing is chosen here) through a real uvicorn, created at the
    ground-truth first state with no bias and no calibration: its θ_D equals `orinet evaluate
    --calibration none` of the default within 0.01°."""
    seq = load_sequence(euroc_root / "V1_01_easy")
    aligned = align_sequence(seq)
    offline = evaluation.evaluate([seq], [DEFAULT], 2.0, calibration="none").row("V1_01_easy", DEFAULT)
    with running_server(Settings(max_samples_per_frame=500)) as srv, httpx.Client(base_url=srv.url, timeout=30) as http:
        r = http.post("/sessions", json={"initial_quaternion": aligned.quat_gt_wxyz[0].tolist(), "method": DEFAULT})
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        with Client(srv.url) as client, client.stream(sid, frame_samples=500) as stream:
            got = Quaternions.concat([stream.send(aligned.t_ns, aligned.gyro_rad_s, aligned.accel_m_s2), stream.flush()])
    theta = float(np.mean(quat.distance_deg(got.quat_wxyz, aligned.quat_gt_wxyz)))
    print(f"live {theta:.6f}°, offline none {offline['theta_d_mean_deg']:.6f}°")
    assert abs(theta - offline["theta_d_mean_deg"]) <= 0.01, (theta, offline["theta_d_mean_deg"])


def _calibrate(http, sid: str, gyro_rad_s: np.ndarray) -> dict:
    rest = [{"t_ns": 1_000_000 * k, "gyro": [float(v) for v in gyro_rad_s], "accel": [0.0, 0.0, 9.81]}
            for k in range(0, 400, 5)]
    r = http.post(f"/sessions/{sid}/calibration", json={"samples": rest})
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["status_url"], timeout_s=30)
    assert job["status"] == "done", job
    return job["result"]


def test_over_a_socket_the_first_event_decides_and_says_so(default):
    """A real uvicorn: a session calibrated before its first sample runs the card's own method with the
    card's rest-to-flight offset; one that streamed first runs the `none` method, and a calibration after
    that gives it the rest's bias without that offset; `running_method` says which."""
    _, _, card = default
    x, rest_gyro = _samples(200), np.array([0.001, -0.002, 0.003])
    offset = card.rest_bias_offset_rad_s
    assert offset is not None and np.any(offset != 0)
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=30) as http:
        sids = []
        for _ in range(2):
            r = http.post("/sessions", json={"initial_quaternion": Q0.tolist(), "method": DEFAULT})
            assert r.status_code == 201, r.text
            sids.append(r.json()["session_id"])
            assert http.get(f"/sessions/{sids[-1]}").json()["running_method"] is None
        first, late = sids
        got = _calibrate(http, first, rest_gyro)
        np.testing.assert_allclose(got["gyro_bias"], rest_gyro + offset, rtol=0, atol=1e-12)
        with Client(srv.url) as client:
            for sid in (first, late):
                with client.stream(sid, frame_samples=50) as stream:
                    stream.send(x.t_ns, x.gyro_rad_s, x.accel_m_s2)
        assert http.get(f"/sessions/{first}").json()["running_method"] == "sins-tilt"
        assert http.get(f"/sessions/{late}").json()["running_method"] == "sins-tilt-vqf-bias"
        got = _calibrate(http, late, rest_gyro)
        np.testing.assert_allclose(got["gyro_bias"], rest_gyro, rtol=0, atol=1e-12)
        assert http.get(f"/sessions/{late}").json()["running_method"] == "sins-tilt-vqf-bias"


def test_a_session_stored_under_an_earlier_none_method_is_restored_where_it_can_be(default):
    """A session stored while its card named another `none` method (VQF alone, the default's before a
    re-export with `--none-only`): one that chose its own method goes on to the bit with the card's new `none`
    method in place of the one it never ran; one that ran the old `none` method is refused, saying why."""
    from service.api.runtime.durable import _none_method_changed

    _, _, card = default
    x, bias = _samples(), np.array([0.002, -0.001, 0.003])

    def earlier() -> NoRestStart:  # what the earlier card built for a session with nothing measured
        old_none = catalogue.make_streamer("vqf-calibrated", Q0, card.no_rest_bias_rad_s, tauAcc=10.0)
        return NoRestStart(_plain(card.classical, card.no_rest_bias_rad_s), old_none, card.classical[0],
                           "vqf-calibrated", card.rest_bias_offset_rad_s)

    def stored(s: NoRestStart) -> dict:
        state, _ = snapshot.encode_state(s)
        return snapshot.loads(snapshot.dumps({"version": snapshot.VERSION, "s": state}))["s"]

    own = earlier()
    own.set_bias(bias)  # calibrated before the first sample: its own method runs
    head = own.push(_cut(x, 0, 250))
    st = stored(own)
    with pytest.raises(snapshot.SnapshotError):
        snapshot.overlay(_wrapper(default), st)  # as it was before: the none method's class differs
    back = snapshot.overlay(_wrapper(default), _none_method_changed(_wrapper(default), st))
    assert back.running_method == card.classical[0] and back.none_name == card.none_classical[0]
    _same(Emitted.concat([head, back.push(_cut(x, 250, 600))]), Emitted.concat([head, own.push(_cut(x, 250, 600))]))

    ran = earlier()
    ran.push(_cut(x, 0, 250))  # nothing measured: the old none method ran
    with pytest.raises(snapshot.SnapshotError, match="'vqf-calibrated'.*cannot go on as it ran"):
        _none_method_changed(_wrapper(default), stored(ran))
