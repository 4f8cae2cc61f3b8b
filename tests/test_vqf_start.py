"""How VQF starts from a given initial state (`library_filters.VqfStreamer`, `settled_acc_state`): its
accelerometer low-pass settled there, so a sensor at rest stays where it was told and a recording that starts
in motion is not turned to its first samples' accelerometer; `library_start: true` is the library's own start,
to the bit; a snapshot taken after the first sample continues with the unbroken stream's numbers."""

from __future__ import annotations

import numpy as np
import pytest
from vqf import VQF

from service.api.runtime import snapshot
from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.library_filters import VqfStreamer, settled_acc_state
from service.core.streaming import Emitted, Samples
from service.errors import ConfigError

T0 = 1_000_000_000


def test_the_settled_state_is_the_low_pass_steady_state_by_hand():
    """b = (1, 2, 1)/16, a = (−1, 0.25) (unit gain at rest: Σb / (1 + Σa) = 0.25 / 0.25): for the input
    x = (0, 0, 9.81) the states are (b1 + b2 − a1 − a2)·x = 0.9375·x and (b2 − a2)·x = −0.1875·x on z, 0 on x
    and y; one step of the library's filter (y = b0 x + s0; s0' = b1 x − a1 y + s1; s1' = b2 x − a2 y)
    gives y = x and the same states back."""
    st = settled_acc_state({"accLpB": [1 / 16, 2 / 16, 1 / 16], "accLpA": [-1.0, 0.25]})
    assert st["lastAccLp"] == [0.0, 0.0, 9.81]
    np.testing.assert_allclose(st["accLpState"], [0, 0, 0, 0, 0.9375 * 9.81, -0.1875 * 9.81], rtol=1e-15, atol=0)
    x, (s0, s1) = 9.81, st["accLpState"][4:]
    y = 1 / 16 * x + s0
    assert y == pytest.approx(x, rel=1e-15)
    assert 2 / 16 * x + 1.0 * y + s1 == pytest.approx(s0, rel=1e-15)
    assert 1 / 16 * x - 0.25 * y == pytest.approx(s1, rel=1e-15)


def test_a_sensor_at_rest_stays_at_its_tilted_initial_state():
    """Zero rates and the accelerometer reading gravity in a 30°-tilted start, 20 s at 200 Hz: every output
    within 1e-6° of the start."""
    q0 = quat.normalize(np.array([np.cos(np.pi / 12), np.sin(np.pi / 12), 0.0, 0.0]))
    t = T0 + np.arange(4000, dtype=np.int64) * 5_000_000
    acc = np.tile(quat.rotate(quat.conjugate(q0)[None], np.array([[0.0, 0, 9.81]]))[0], (len(t), 1))
    out = VqfStreamer(q0, None, tauAcc=10.0).push(Samples(t, np.zeros((len(t), 3)), acc)).quat_wxyz
    assert float(np.max(quat.distance_deg(out, np.tile(q0, (len(t), 1))))) < 1e-6


def test_a_start_in_motion_keeps_the_given_state_where_the_library_turned_to_the_accelerometer():
    """A simulated IMU turning and swaying from its first sample (linear accelerations up to ~2 m/s²), the
    start from ground truth, no bias: 1 s in, the settled start is within 1.5° of the truth (measured 1.14°);
    the library's start is more than four times as far off (10.5°: it took the first samples' accelerometer
    as the up)."""
    traj = sim.SmoothMotion(rest_s=0.0, translation_amplitude_m=(0.3, 0.3, 0.0), translation_freq_hz=(0.4, 0.35, 0.2))
    a = align_sequence(sim.simulate(traj, duration_s=3.0, rate_hz=200.0, gyro_bias_rad_s=(0.0, 0.0, 0.0), seed=2))
    i = int(np.searchsorted(a.t_ns - a.t_ns[0], 1_000_000_000))
    err = {}
    for start in (False, True):
        est = catalogue.run_offline("vqf", a, 2.0, {"tauAcc": 3.0, "library_start": start})
        err[start] = float(quat.distance_deg(est[i:i + 1], a.quat_gt_wxyz[i:i + 1])[0])
    assert err[False] < 1.5, err
    assert err[True] > 4 * err[False], err


def test_library_start_is_the_library_to_the_bit_and_a_bad_value_is_refused():
    """`library_start: true`: the library's VQF with only its strapdown state set to q0, sample for sample."""
    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=0.5), duration_s=4.0, rate_hz=200.0, seed=5))
    ours = VqfStreamer(a.quat_gt_wxyz[0], None, tauAcc=3.0, library_start=True).push(
        Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)).quat_wxyz
    f = VQF(float(np.diff(a.t_ns[:2])[0]) * 1e-9, tauAcc=3.0)
    state = f.state
    state["gyrQuat"] = [float(v) for v in a.quat_gt_wxyz[0]]
    f.state = state
    lib = f.updateBatch(np.ascontiguousarray(a.gyro_rad_s[1:]), np.ascontiguousarray(a.accel_m_s2[1:]))["quat6D"]
    np.testing.assert_array_equal(ours[1:], lib)
    with pytest.raises(ConfigError, match="library_start"):
        VqfStreamer(a.quat_gt_wxyz[0], None, library_start="yes")


@pytest.mark.parametrize("first", [1, 2, 300])
def test_a_snapshot_after_the_first_samples_continues_the_unbroken_stream(first):
    """Captured after `first` samples (before the filter exists, just after, and later) and restored into a
    fresh streamer: the rest of the stream equals the unbroken one to the bit."""
    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=4.0, rate_hz=200.0, seed=6))

    def make():
        return VqfStreamer(a.quat_gt_wxyz[0], None, tauAcc=3.0)

    whole = make().push(Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)).quat_wxyz
    st = make()
    head = st.push(Samples(a.t_ns[:first], a.gyro_rad_s[:first], a.accel_m_s2[:first]))
    state, _ = snapshot.encode_state(st)
    back = snapshot.overlay(make(), snapshot.loads(snapshot.dumps({"version": snapshot.VERSION, "s": state}))["s"])
    tail = back.push(Samples(a.t_ns[first:], a.gyro_rad_s[first:], a.accel_m_s2[first:]))
    np.testing.assert_allclose(Emitted.concat([head, tail]).quat_wxyz, whole, rtol=0, atol=1e-15)
