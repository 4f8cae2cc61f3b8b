"""sins-tilt's compiled loop (`service.core.tilt_kernel`): the numbers of the plain float maths
it is written in, to the bit, on real EuRoC data, in any chunking; and a session saved by the service
before the loop was compiled (its state as per-attribute lists) restores into it and continues exactly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.api.runtime import snapshot
from service.core import tilt_kernel
from service.core.integrators import TiltCorrectedIntegrator, TiltParams
from service.core.streaming import Samples

REPO = Path(__file__).resolve().parents[1]
LEARNED_GAINS = json.loads((REPO / "models" / "learned-recipe" / "model.json").read_text())["classical"]["gains"]


class _Interpreted(TiltCorrectedIntegrator):
    """The same streamer with the loop run by the interpreter (`steps_python`), not numba."""

    def push(self, samples: Samples):
        if self._kernel is None:
            super().push(Samples(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))))
        self._kernel = self._kernel[:2] + (tilt_kernel.steps_python,)
        return super().push(samples)


@pytest.fixture(scope="module")
def v1(euroc_root):
    from training.networks.windows import load_aligned

    return load_aligned(euroc_root, ["V1_01_easy"])[0]


CASES = {
    "learned gains, live world up": (LEARNED_GAINS, None),
    "learned gains, given world up": (LEARNED_GAINS, [0.0, 0.0, 1.0]),
    "classical defaults, live world up": ({}, None),
    "no low-pass, a gyro matrix": ({"gain_rad_s": 0.1, "tau_s": 0.0,
                                    "gyro_matrix": [1.001, 0.002, 0, -0.001, 0.999, 0, 0, 0.003, 1.0]}, [0.1, 0, 1]),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_compiled_loop_equals_the_interpreted_one_to_the_bit_in_any_chunking(v1, case):
    gains, up = CASES[case]
    n = 6000  # 30 s: the live world up's window, the gate, the low-pass all at work
    a = v1
    s = Samples(a.t_ns[:n], a.gyro_rad_s[:n], a.accel_m_s2[:n])
    bias = np.array([0.001, -0.0005, 0.002])

    def make(cls=TiltCorrectedIntegrator):
        return cls(a.quat_gt_wxyz[0], bias, up, TiltParams(**gains))

    interpreted = make(_Interpreted).push(s).quat_wxyz
    whole = make()
    compiled = whole.push(s).quat_wxyz
    assert np.array_equal(compiled, interpreted)
    for size in (1, 7, 10):
        f = make()
        parts = [f.push(Samples(s.t_ns[i:i + size], s.gyro_rad_s[i:i + size], s.accel_m_s2[i:i + size])).quat_wxyz
                 for i in range(0, n, size)]
        assert np.array_equal(np.concatenate(parts), compiled), size
        assert np.array_equal(f._fstate, whole._fstate) and np.array_equal(f._istate, whole._istate)
    assert whole.world_up is not None and abs(np.linalg.norm(whole.world_up) - 1) < 1e-12
    # the correction was at work: without its gain the estimate is another one
    plain = TiltCorrectedIntegrator(a.quat_gt_wxyz[0], bias, up, TiltParams(**{**gains, "gain_rad_s": 0.0}))
    assert np.abs(plain.push(s).quat_wxyz - compiled).max() > 1e-3


def test_the_loop_is_the_filter_written_out_on_one_hand_computed_step():
    # One step, no correction (gain 0): q1 = q0 ⊗ exp(ω·Δt) with ω = gyro_0 − b held over (t0, t1].
    f = TiltCorrectedIntegrator([1.0, 0, 0, 0], np.array([0.0, 0.0, 0.1]), [0, 0, 1], TiltParams(gain_rad_s=0.0))
    dt_s, wz = 0.01, 0.5
    out = f.push(Samples(np.array([0, 10_000_000]), np.array([[0, 0, wz], [0, 0, 9.0]]), np.array([[0, 0, 9.81]] * 2)))
    half = 0.5 * (wz - 0.1) * dt_s
    assert out.quat_wxyz[0].tolist() == [1.0, 0, 0, 0]
    assert out.quat_wxyz[1] == pytest.approx([np.cos(half), 0, 0, np.sin(half)], abs=1e-15)
    assert f._last_t_ns == 10_000_000 and f.bias_rad_s.tolist() == [0.0, 0.0, 0.1]


@pytest.mark.slow
def test_a_session_saved_before_the_loop_was_compiled_restores_and_continues_exactly(v1):
    stored = json.loads((REPO / "tests" / "data" / "legacy_sins_tilt_state.json").read_text())
    assert "_q" in stored["state"]["a"]  # the older layout, as that service wrote it
    a, k = v1, stored["samples_pushed"]

    def make():
        return TiltCorrectedIntegrator(a.quat_gt_wxyz[0], np.array(stored["bias_rad_s"]), None,
                                       TiltParams(**LEARNED_GAINS))

    whole = make().push(Samples(a.t_ns[:2000], a.gyro_rad_s[:2000], a.accel_m_s2[:2000])).quat_wxyz
    restored = snapshot.overlay(make(), stored["state"])
    assert restored._last_t_ns == int(a.t_ns[k - 1]) and restored.world_up is not None
    rest = restored.push(Samples(a.t_ns[k:2000], a.gyro_rad_s[k:2000], a.accel_m_s2[k:2000])).quat_wxyz
    assert np.array_equal(rest, whole[k:])
    # and its next snapshot is in the new layout, which restores as well
    state, replay = snapshot.encode_state(restored)
    assert not replay and sorted(state["a"]) == ["_fstate", "_istate"]
    again = snapshot.overlay(make(), snapshot.loads(snapshot.dumps({"version": snapshot.VERSION, "s": state}))["s"])
    assert np.array_equal(again._fstate, restored._fstate) and np.array_equal(again._istate, restored._istate)
