"""The sliding-window engine: schedule, slots, gates, bias, split-equals-whole, batch API, torch-free import.

Most checks use window models written here or `ExactIntegrationModel` (exact physics increments), so
the expected numbers are known; the ONNX path uses a tiny randomly initialised model exported to a
temporary folder (needs torch, marked `torch`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.core import quaternion as quat
from service.core.engine import Engine, ExactIntegrationModel, Gate, advance_many
from service.core.geometry import rotation_between
from service.core.streaming import Emitted, Samples
from service.errors import ConfigError, ModelError, SessionError

REPO = Path(__file__).resolve().parents[1]
N = 11


def _stream(k: int, seed: int = 0, rate_rad_s: float = 1.0) -> Samples:
    """Irregular timestamps around 200 Hz and a wandering body rate (rad/s)."""
    rng = np.random.default_rng(seed)
    t = 1_400_000_000_000_000_000 + np.cumsum(rng.integers(4_000_000, 6_000_000, size=k)).astype(np.int64)
    g = rate_rad_s * np.cumsum(rng.normal(0.0, 0.2, size=(k, 3)), axis=0) / np.sqrt(np.arange(1, k + 1))[:, None]
    a = np.tile([0.0, 0.0, 9.81], (k, 1)) + rng.normal(0.0, 0.1, size=(k, 3))
    return Samples(t, g, a)


def _q0(seed: int = 1) -> np.ndarray:
    return quat.normalize(np.random.default_rng(seed).normal(size=4))


def _exact(q0: np.ndarray, s: Samples, bias: float | np.ndarray = 0.0) -> np.ndarray:
    """integrate_gyro with sample k's rate held over k → k+1 (the ExactIntegrationModel's convention)."""
    return quat.integrate_gyro(q0, s.gyro_rad_s[:-1] - bias, np.diff(s.t_ns).astype(float) * 1e-9)


def _chunks(session, s: Samples, size: int) -> Emitted:
    parts = []
    for i in range(0, len(s), size):
        acc = None if s.accel_m_s2 is None else s.accel_m_s2[i : i + size]
        parts.append(session.push(Samples(s.t_ns[i : i + size], s.gyro_rad_s[i : i + size], acc)))
    parts.append(session.flush())
    return Emitted.concat(parts)


# -- schedule against exact integration ----------------------------------------------------------------


@pytest.mark.parametrize("gate", ["average", "dq_net", "weighting"])
def test_exact_increments_reproduce_integration(gate):
    # A window model returning the exact increments makes the N estimates of a step equal, so any gate
    # gives that increment, and Q_{k−1} + ΔQ_k is already unit: the engine must be exact integration.
    s = _stream(900)
    q0 = _q0()
    out = Engine(ExactIntegrationModel(), gate).run([q0], [s])[0]
    ref = _exact(q0, s)
    assert np.array_equal(out.t_ns, s.t_ns)
    assert np.max(np.abs(out.quat_wxyz - ref)) < 1e-9
    # and the motion is not trivial: the state turned by more than a radian
    assert np.max(quat.distance_deg(ref[:1], ref)) > 60.0


@pytest.mark.parametrize("k", [1, 2, 3, N - 1, N, N + 1, N + 2, 2 * N + 3])
def test_short_and_startup_streams(k):
    # 2..N samples never fill a window: flush runs one padded window; the padding must not leak.
    s = _stream(k, seed=k)
    q0 = _q0(k)
    out = Engine(ExactIntegrationModel()).run([q0], [s])[0]
    assert len(out) == k
    assert np.array_equal(out.t_ns, s.t_ns)
    assert np.max(np.abs(out.quat_wxyz - _exact(q0, s))) < 1e-12


def test_output_lags_n_minus_1_samples():
    s = _stream(40)
    sess = Engine(ExactIntegrationModel()).open(_q0())
    assert sess.lag_samples == N - 1
    emitted = 0
    for k in range(1, len(s) + 1):
        got = sess.push(Samples(s.t_ns[k - 1 : k], s.gyro_rad_s[k - 1 : k]))
        emitted += len(got)
        # sample 0 at once (it is the initial state), then sample t−N+1 when sample t arrives
        assert emitted == max(1, k - N + 1)
        if len(got):
            assert got.t_ns[-1] == s.t_ns[emitted - 1]
    assert len(sess.flush()) == N - 1


# -- the estimate slots ---------------------------------------------------------------------------------


class _Probe:
    """Window model whose estimates say where they come from: dq[p−1] = [0, step, p, window end].

    The step index comes in as gyro_prev x (the stream's gyro x = sample index), so gyro_t x = step."""

    window_n = N
    needs_accel = False
    gate_default = "dq_net"
    gate_weights = (1.0, 1.0)

    def __init__(self):
        self.seen: list[np.ndarray] = []

    def run_windows(self, gyro_t, gyro_prev, dt_s, q_prev, accel):
        b = gyro_t.shape[0]
        step = gyro_t[:, :, 0]
        pos = np.broadcast_to(np.arange(1, N + 1, dtype=float), (b, N))
        end = np.broadcast_to(step[:, -1:], (b, N))
        return np.stack([np.zeros((b, N)), step, pos, end], axis=-1)

    def run_dqnet(self, dq_estimates):
        self.seen.append(np.array(dq_estimates))
        return np.zeros((len(dq_estimates), 4))  # the state never moves, only the slots are probed


def test_estimate_slots_follow_the_model_contract():
    k = 40
    t = 1_000_000_000 + 5_000_000 * np.arange(k, dtype=np.int64)
    g = np.zeros((k, 3))
    g[:, 0] = np.arange(k)
    probe = _Probe()
    out = Engine(probe).run([np.array([1.0, 0, 0, 0])], [Samples(t, g)])[0]
    assert len(out) == k
    rows = np.concatenate(probe.seen)  # one row per step 1..K−1, in order
    assert len(rows) == k - 1
    for step, est in enumerate(rows, start=1):
        assert np.all(est[:, 1] == step)
        present = [i for i in range(N) if est[i, 2] == N - i]  # estimate i+1 sits at position N−i
        for i in present:
            assert est[i, 3] == step + i  # from the window ending i steps after the step
        first_window_end = max(N, step)  # windows end at N at the earliest
        last_window_end = min(step + N - 1, k - 1)  # and at the last sample
        want = [i for i in range(N) if first_window_end <= step + i <= last_window_end]
        assert present == want, f"step {step}"
        missing = [i for i in range(N) if i not in want]
        if missing:  # filled with the mean of the present estimates
            assert np.allclose(est[missing], est[want].mean(axis=0))


# -- gates -----------------------------------------------------------------------------------------


class _Constant:
    """Every estimate is `a`; ΔQ_Net answers `c`."""

    window_n = 3
    needs_accel = False
    gate_default = "average"
    gate_weights = (1.0, 3.0)
    a = np.array([0.0, 1e-3, 0.0, 0.0])
    c = np.array([0.0, 0.0, 2e-3, 0.0])

    def run_windows(self, gyro_t, gyro_prev, dt_s, q_prev, accel):
        return np.broadcast_to(self.a, gyro_t.shape[:2] + (4,)).copy()

    def run_dqnet(self, dq_estimates):
        return np.broadcast_to(self.c, (len(dq_estimates), 4)).copy()


@pytest.mark.parametrize(
    "gate, increment",
    [
        ("average", [0.0, 1e-3, 0.0, 0.0]),
        ("dq_net", [0.0, 0.0, 2e-3, 0.0]),
        ("weighting", [0.0, 0.25e-3, 1.5e-3, 0.0]),  # (1·a + 3·c) / 4
    ],
)
def test_gates(gate, increment):
    s = _stream(8)
    out = Engine(_Constant(), gate).run([np.array([1.0, 0, 0, 0])], [s])[0]
    q = np.array([1.0, 0, 0, 0])
    for k in range(1, 8):
        q = q + np.array(increment)
        q = q / np.linalg.norm(q)
        assert np.allclose(out.quat_wxyz[k], q, atol=1e-15, rtol=0)


def test_gate_default_comes_from_the_model_and_bad_gates_fail():
    assert Engine(_Constant()).gate is Gate.AVERAGE
    with pytest.raises(ConfigError, match="unknown gate 'mean'"):
        Engine(_Constant(), "mean")
    bad = _Constant()
    bad.gate_weights = (1.0, -1.0)
    with pytest.raises(ModelError, match="w1 \\+ w2"):
        Engine(bad, "weighting")


# -- bias --------------------------------------------------------------------------------------------


def test_bias_is_subtracted_from_samples_pushed_after_set_bias():
    s = _stream(300)
    q0 = _q0()
    b = np.array([-0.002, 0.021, 0.077])
    eng = Engine(ExactIntegrationModel())
    biased = Samples(s.t_ns, s.gyro_rad_s + b)
    with_b = eng.run([q0], [biased], [b])[0]
    assert np.max(np.abs(with_b.quat_wxyz - _exact(q0, s))) < 1e-12
    # set mid-stream: samples 0..149 raw, 150.. corrected
    sess = eng.open(q0)
    first = sess.push(Samples(biased.t_ns[:150], biased.gyro_rad_s[:150]))
    sess.set_bias(b)
    rest = sess.push(Samples(biased.t_ns[150:], biased.gyro_rad_s[150:]))
    out = Emitted.concat([first, rest, sess.flush()])
    g = biased.gyro_rad_s.copy()
    g[150:] -= b
    ref = quat.integrate_gyro(q0, g[:-1], np.diff(s.t_ns).astype(float) * 1e-9)
    assert np.max(np.abs(out.quat_wxyz - ref)) < 1e-12
    assert np.array_equal(sess.bias_rad_s, b)


def test_world_up_turns_the_frame_in_and_back():
    """Exact integration does not care where up is: with the frame turned in (Q' = r ⊗ Q) and back, a
    session given a world up emits what one without does; the model saw the turned states."""
    s = _stream(200)
    q0 = _q0()
    up = np.array([0.3, -0.5, 0.8])
    seen = []

    class Recording(ExactIntegrationModel):
        def run_windows(self, gyro_t, gyro_prev, dt_s, q_prev, accel):
            seen.append(np.array(q_prev))
            return super().run_windows(gyro_t, gyro_prev, dt_s, q_prev, accel)

    eng = Engine(Recording())
    plain = eng.run([q0], [s])[0]
    seen.clear()
    sess = eng.open(q0, world_up=up)
    np.testing.assert_allclose(sess.world_up, up / np.linalg.norm(up), atol=1e-15)
    turned = _chunks(sess, s, 37)
    np.testing.assert_array_equal(turned.t_ns, plain.t_ns)
    assert np.max(np.abs(turned.quat_wxyz - plain.quat_wxyz)) < 1e-12
    r = rotation_between(up, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(seen[0][0], quat.multiply(r, q0), atol=1e-15)  # the first window's Q_0
    assert np.max(np.abs(seen[0][0] - q0)) > 0.1


def test_world_up_is_refused_after_the_first_sample_and_when_zero():
    s = _stream(20)
    sess = Engine(ExactIntegrationModel()).open(_q0())
    with pytest.raises(SessionError, match="not all zero"):
        sess.set_world_up([0.0, 0.0, 0.0])
    sess.push(Samples(s.t_ns[:3], s.gyro_rad_s[:3]))
    with pytest.raises(SessionError, match="before the first sample"):
        sess.set_world_up([0.0, 1.0, 0.0])
    np.testing.assert_array_equal(sess.world_up, [0.0, 0.0, 1.0])


# -- batch API -------------------------------------------------------------------------------------------


def test_batch_of_three_equals_each_alone_exact_model():
    eng = Engine(ExactIntegrationModel(), "weighting")
    streams = [_stream(400, seed=1), _stream(37, seed=2), _stream(5, seed=3)]
    q0s = [_q0(1), _q0(2), _q0(3)]
    biases = [np.zeros(3), np.array([0.01, -0.02, 0.03]), np.array([0.1, 0.0, 0.0])]
    together = eng.run(q0s, streams, biases)
    for q0, s, b, got in zip(q0s, streams, biases, together):
        alone = eng.run([q0], [s], [b])[0]
        assert np.array_equal(alone.t_ns, got.t_ns)
        assert np.max(np.abs(alone.quat_wxyz - got.quat_wxyz)) <= 1e-12


def test_step_batch_in_rounds_and_advance_many_over_two_engines():
    e1 = Engine(ExactIntegrationModel())
    e2 = Engine(ExactIntegrationModel(), "dq_net")
    s1, s2 = _stream(120, seed=4), _stream(90, seed=5)
    a, b = e1.open(_q0(4)), e2.open(_q0(5))
    parts = {id(a): [], id(b): []}
    for lo in range(0, 120, 13):  # uneven chunks, the second stream ends earlier
        pairs = [(a, Samples(s1.t_ns[lo : lo + 13], s1.gyro_rad_s[lo : lo + 13]))]
        if lo < 90:
            pairs.append((b, Samples(s2.t_ns[lo : lo + 13], s2.gyro_rad_s[lo : lo + 13])))
        for (sess, _), em in zip(pairs, advance_many(pairs)):
            parts[id(sess)].append(em)
    for sess, s, q0 in ((a, s1, _q0(4)), (b, s2, _q0(5))):
        out = Emitted.concat(parts[id(sess)] + [sess.flush()])
        assert np.max(np.abs(out.quat_wxyz - _exact(q0, s))) < 1e-12


# -- misuse -------------------------------------------------------------------------------------------------


def test_session_misuse_raises_session_errors():
    eng = Engine(ExactIntegrationModel())
    s = _stream(30)
    sess = eng.open(_q0())
    sess.push(Samples(s.t_ns[:10], s.gyro_rad_s[:10]))
    with pytest.raises(SessionError, match="not after the previous sample"):
        sess.push(Samples(s.t_ns[5:12], s.gyro_rad_s[5:12]))
    with pytest.raises(SessionError, match="increase strictly"):
        sess.push(Samples(s.t_ns[[12, 11]], s.gyro_rad_s[[12, 11]]))
    with pytest.raises(SessionError, match="shape \\(2, 3\\)"):
        sess.push(Samples(s.t_ns[10:12], s.gyro_rad_s[10:12, :2]))
    bad = s.gyro_rad_s[10:12].copy()
    bad[1, 0] = np.nan
    with pytest.raises(SessionError, match=f"t_ns={s.t_ns[11]} is not finite"):
        sess.push(Samples(s.t_ns[10:12], bad))
    with pytest.raises(SessionError, match="integer nanoseconds"):
        sess.push(Samples(s.t_ns[10:12].astype(float), s.gyro_rad_s[10:12]))
    with pytest.raises(SessionError, match="appears twice"):
        eng.step_batch([(sess, Samples(s.t_ns[10:11], s.gyro_rad_s[10:11]))] * 2)
    with pytest.raises(SessionError, match="bias must be 3 finite"):
        sess.set_bias(np.array([0.0, np.inf, 0.0]))
    with pytest.raises(SessionError, match="did not open it"):
        Engine(ExactIntegrationModel()).step_batch([(sess, Samples(s.t_ns[10:11], s.gyro_rad_s[10:11]))])
    # the failed pushes changed nothing: the stream goes on and matches exact integration
    out = Emitted.concat([sess.push(Samples(s.t_ns[10:], s.gyro_rad_s[10:])), sess.flush()])
    assert len(out) == 30 - 1  # sample 0 came with the first push
    with pytest.raises(SessionError, match="flushed"):
        sess.push(Samples(s.t_ns[-1:] + 1, s.gyro_rad_s[-1:]))
    assert len(sess.flush()) == 0
    with pytest.raises(SessionError, match="initial quaternion"):
        eng.open(np.zeros(4))


def test_accel_model_demands_accel():
    m = ExactIntegrationModel(needs_accel=True)
    sess = Engine(m).open(_q0())
    s = _stream(5)
    with pytest.raises(SessionError, match="needs the accelerometer"):
        sess.push(Samples(s.t_ns, s.gyro_rad_s))
    assert len(sess.push(s)) == 1


# -- the ONNX path (a random tiny model exported from torch) ------------------------------------------------


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    from export.onnx_export import export_random_model

    out = tmp_path_factory.mktemp("models") / "tiny"
    export_random_model(out, preset="tiny", seed=3, gate_default="weighting", gate_weights=(0.3, 0.7))
    return out


@pytest.mark.torch
@pytest.mark.slow
def test_onnx_engine_split_equals_whole(tiny_model_dir):
    from service.core.models import load_model

    eng = Engine(load_model(tiny_model_dir))
    assert eng.gate is Gate.WEIGHTING
    s = _stream(150, seed=8, rate_rad_s=0.5)
    q0 = _q0(8)
    whole = eng.run([q0], [s])[0]
    assert len(whole) == 150
    for size in (1, 7, 150):
        got = _chunks(eng.open(q0), s, size)
        assert np.array_equal(got.t_ns, whole.t_ns)
        assert np.max(np.abs(got.quat_wxyz - whole.quat_wxyz)) <= 1e-12, size
    assert np.allclose(np.linalg.norm(whole.quat_wxyz, axis=1), 1.0, atol=1e-12)


@pytest.mark.torch
@pytest.mark.slow
def test_onnx_engine_batch_equals_alone(tiny_model_dir):
    from service.core.models import load_model

    eng = Engine(load_model(tiny_model_dir))
    streams = [_stream(120, seed=1, rate_rad_s=0.5), _stream(40, seed=2, rate_rad_s=0.5), _stream(7, seed=3)]
    q0s = [_q0(1), _q0(2), _q0(3)]
    biases = [np.zeros(3), np.array([0.01, -0.02, 0.03]), np.zeros(3)]
    together = eng.run(q0s, streams, biases)
    for q0, s, b, got in zip(q0s, streams, biases, together):
        alone = eng.run([q0], [s], [b])[0]
        # float32 kernels may round a row differently in a batch of 3 than alone (SIMD tails)
        assert np.max(np.abs(alone.quat_wxyz - got.quat_wxyz)) <= 1e-6


@pytest.mark.torch
@pytest.mark.slow
def test_engine_imports_and_runs_without_torch(tiny_model_dir):
    code = f"""
import sys
sys.modules['torch'] = None  # any 'import torch' now fails
import numpy as np
from service.core.engine import Engine
from service.core.models import load_model
from service.core.streaming import Samples
import service.workflows.calibration, service.workflows.model_runs
m = load_model({str(tiny_model_dir)!r})
t = 1_000_000_000 + 5_000_000 * np.arange(30, dtype=np.int64)
out = Engine(m).run([np.array([1.0, 0, 0, 0])], [Samples(t, np.full((30, 3), 0.1))])[0]
assert len(out) == 30 and 'torch' not in [k for k, v in sys.modules.items() if v is not None]
print('ok', len(out))
"""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok 30"
