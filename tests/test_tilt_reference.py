"""The sins-tilt recursion is written four times; one is the reference and the others are pinned to it.

The reference is `service.core.integrators.TiltCorrectedIntegrator` with its loop run by the interpreter,
`service.core.tilt_kernel.steps_python` (ARCHITECTURE.md, "Reference implementations"). Its numba build is
pinned to it bit for bit by tests/test_tilt_kernel.py; here the two that are not the same source:

- `training.filters.learned.rollout_errors` (numpy, P parameter sets × B recordings at once, what the learned
  filter is fitted through): the same errors as the reference's estimate, to rounding, with every learned
  part away from its identity and under both calibration protocols;
- `training.networks.variants.tilt_increments` (torch, the `tilt` variant's graph): over one window with a constant
  accelerometer (its window mean is then the sample, and the reference with τ = 0 has no low-pass) the
  same states as the reference, to rounding.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.integrators import TiltCorrectedIntegrator, TiltParams
from service.core.streaming import Samples


@pytest.mark.parametrize("protocol", ["gt", "rest"])
def test_the_learned_filters_rollout_is_the_reference_recursion(protocol):
    from training.filters import learned

    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=10.0, rate_hz=200.0, seed=5))
    p = learned.LearnedParams(np.array([[1.001, 0.0005, 0.0], [-0.0003, 0.999, 0.0], [0.0, 0.0002, 1.002]]),
                              np.array([0.01, -0.004, 0.002]), 0.1, 1.0,
                              rest_bias_offset_rad_s=np.array([1e-3, -2e-3, 5e-4]))
    # the reference: sins-tilt with the learned gains, as the service runs them (the offset in the rest's bias)
    est = learned.run(a, p, learned.calibration(a, protocol, 2.0, p), 2.0)
    ref = quat.log_rotvec(quat.multiply(quat.conjugate(a.quat_gt_wxyz), est))
    # the rollout: prepared as the recipe prepares it (the calibration without the offset, which it adds itself)
    no_offset = dataclasses.replace(p, rest_bias_offset_rad_s=np.zeros(3))
    roll = learned.prepare(a, learned.calibration(a, protocol, 2.0, no_offset), 2.0, p.tau_s)
    got = learned.rollout_errors(learned.to_vector(p)[None], learned._batch([roll]), 1)[0, 0]
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)  # measured: ~1e-15 rad
    assert np.abs(ref).max() > 1e-3  # the filter is not at the ground truth: the comparison means something


@pytest.mark.torch
def test_the_tilt_variants_graph_is_the_reference_recursion_over_a_window():
    torch = pytest.importorskip("torch")
    from training.networks.variants import tilt_increments

    rng = np.random.default_rng(0)
    n, dt_s, k, sigma, g = 11, 0.005, 0.3, 1.0, 9.81
    gyro = rng.normal(0.0, 0.5, (n + 1, 3))
    accel = np.array([0.8, -0.5, 9.6])  # |a| off g: the gate is at work
    q0 = quat.normalize(rng.normal(size=4))
    t_ns = (np.arange(n + 1) * round(dt_s * 1e9)).astype(np.int64)
    ref = TiltCorrectedIntegrator(q0, np.zeros(3), [0.0, 0.0, 1.0],
                                  TiltParams(gain_rad_s=k, tau_s=0.0, gate_sigma_m_s2=sigma, gravity_m_s2=g)
                                  ).push(Samples(t_ns, gyro, np.tile(accel, (n + 1, 1)))).quat_wxyz

    def t(x):
        return torch.tensor(np.asarray(x), dtype=torch.float64)

    dq = tilt_increments(t(gyro[None, :n]), t(np.full((1, n, 1), dt_s)), t(q0[None]), t(np.tile(accel, (1, n, 1))),
                         t(np.eye(3)), k, sigma, g).numpy()[0]
    np.testing.assert_allclose(q0 + np.cumsum(dq, axis=0), ref[1:], rtol=0, atol=1e-12)
    assert np.abs(ref[-1] - ref[0]).max() > 1e-3  # the state moved
