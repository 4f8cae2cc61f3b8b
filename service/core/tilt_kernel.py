"""`sins-tilt`'s per-sample loop, compiled by numba: the hot path of the default model's sessions.

`TiltCorrectedIntegrator.push` (service/core/integrators.py) owns the state and its meaning; this module
is only its loop, so that a frame of 10 samples costs a few µs instead of ~100 µs of interpreted float
maths (the largest share of a streamed sample's server time: BENCHMARKS.md, "Capacity", the profile).

The same source runs interpreted as `steps_python` (the tests compare both, bit for bit). Compiled and
interpreted agree to the bit because the compiled code does the same IEEE operations in the same order:
no fast-math, no FMA contraction, and the two calls into the C library, `exp` and the gate's square, go to
the very same libm functions CPython's `math.exp` and `float ** 2` call. The square is `pow(d, two)` with
`two` read from the parameters at run time: CPython's `d ** 2` is libm's `pow`, which is not always the
correctly rounded `d * d` (they differ in about 1 case in 1,000), and a literal 2 would let LLVM turn
`pow` into a multiplication.

`steps_python` run by `TiltCorrectedIntegrator` is the reference implementation of the sins-tilt recursion
(`service.core.integrators`' docstring; ARCHITECTURE.md, "Reference implementations"); `steps()` mirrors
it, the same source compiled, and tests/test_tilt_kernel.py pins the two to the bit in any chunking
(`test_compiled_loop_equals_the_interpreted_one_to_the_bit_in_any_chunking`) and the loop to the formula on
a hand-computed step (`test_the_loop_is_the_filter_written_out_on_one_hand_computed_step`).

`steps()` compiles it on first use (numba is imported then, so a process that never runs `sins-tilt`
never loads it) and keeps the machine code in `__pycache__` (numba's `cache=True`; elsewhere through
`NUMBA_CACHE_DIR`): a later process loads it in a fraction of a second.
"""

from __future__ import annotations

import math

import numpy as np

from service.core import jit

# fstate: the float state, in this order (TiltCorrectedIntegrator's attributes)
Q, BIAS, UP, UP_SUM, LAST_GYRO, ACC_LP = 0, 4, 7, 10, 13, 16
N_FSTATE = 19
# istate: has_last (0/1), last_t_ns, t0_ns, has_up (0/1)
HAS_LAST, LAST_T, T0, HAS_UP = 0, 1, 2, 3
N_ISTATE = 4
# params: k_gain, tau_s, sigma (inf: no gate), gravity, two (2.0: the gate's exponent, see above),
# has_matrix, M (9, row by row), has_rot, R_a (9, row by row)
K_GAIN, TAU, SIGMA, GRAVITY, TWO, HAS_M, M, HAS_ROT, ROT = 0, 1, 2, 3, 4, 5, 6, 15, 16
N_PARAMS = 25


def steps_python(t_ns, gyro, accel, fstate, istate, params, up_window_ns, out):
    """Advance the filter over the samples (t_ns int64[n], gyro and accel float64[n, 3]), writing the
    quaternion after each into out[n, 4] (w, x, y, z) and the new state into fstate and istate."""
    k_gain = params[K_GAIN]
    tau_s = params[TAU]
    sigma = params[SIGMA]
    gravity = params[GRAVITY]
    two = params[TWO]
    gated = math.isfinite(sigma)
    has_m = params[HAS_M] != 0.0
    m00, m01, m02 = params[M], params[M + 1], params[M + 2]
    m10, m11, m12 = params[M + 3], params[M + 4], params[M + 5]
    m20, m21, m22 = params[M + 6], params[M + 7], params[M + 8]
    has_rot = params[HAS_ROT] != 0.0
    r0, r1, r2 = params[ROT], params[ROT + 1], params[ROT + 2]
    r3, r4, r5 = params[ROT + 3], params[ROT + 4], params[ROT + 5]
    r6, r7, r8 = params[ROT + 6], params[ROT + 7], params[ROT + 8]
    w, x, y, z = fstate[Q], fstate[Q + 1], fstate[Q + 2], fstate[Q + 3]
    bx, by, bz = fstate[BIAS], fstate[BIAS + 1], fstate[BIAS + 2]
    lx, ly, lz = fstate[ACC_LP], fstate[ACC_LP + 1], fstate[ACC_LP + 2]
    ox0, oy0, oz0 = fstate[LAST_GYRO], fstate[LAST_GYRO + 1], fstate[LAST_GYRO + 2]
    has_last = istate[HAS_LAST] != 0
    last_t = istate[LAST_T]
    t0 = istate[T0]
    has_up = istate[HAS_UP] != 0
    for i in range(t_ns.shape[0]):
        ti = t_ns[i]
        ax, ay, az = accel[i, 0], accel[i, 1], accel[i, 2]
        if not has_last:
            t0 = ti
            lx, ly, lz = ax, ay, az
        else:
            dt_s = (ti - last_t) * 1e-9  # ns → s (types.NS_TO_S)
            ox, oy, oz = ox0 - bx, oy0 - by, oz0 - bz
            if has_m:
                ox, oy, oz = (m00 * ox + m01 * oy + m02 * oz, m10 * ox + m11 * oy + m12 * oz,
                              m20 * ox + m21 * oy + m22 * oz)
            if has_up and k_gain > 0.0:
                ln = math.sqrt(lx * lx + ly * ly + lz * lz)
                if ln > 1e-12:
                    ux, uy, uz = fstate[UP], fstate[UP + 1], fstate[UP + 2]
                    # v̂ = R(q)ᵀ u: world up seen in the body frame
                    vx = (1 - 2 * (y * y + z * z)) * ux + 2 * (x * y + w * z) * uy + 2 * (x * z - w * y) * uz
                    vy = 2 * (x * y - w * z) * ux + (1 - 2 * (x * x + z * z)) * uy + 2 * (y * z + w * x) * uz
                    vz = 2 * (x * z + w * y) * ux + 2 * (y * z - w * x) * uy + (1 - 2 * (x * x + y * y)) * uz
                    hx, hy, hz = lx / ln, ly / ln, lz / ln
                    if has_rot:  # â = R_a·a_lp / |a_lp| (a rotation keeps the norm)
                        hx, hy, hz = (r0 * hx + r1 * hy + r2 * hz, r3 * hx + r4 * hy + r5 * hz,
                                      r6 * hx + r7 * hy + r8 * hz)
                    kg = k_gain * math.exp(-math.pow((ln - gravity) / sigma, two)) if gated else k_gain
                    ox += kg * (hy * vz - hz * vy)
                    oy += kg * (hz * vx - hx * vz)
                    oz += kg * (hx * vy - hy * vx)
            rx, ry, rz = ox * dt_s, oy * dt_s, oz * dt_s
            ang = math.sqrt(rx * rx + ry * ry + rz * rz)
            if ang < 1e-6:
                s = 0.5 - ang * ang / 48.0 + ang * ang * ang * ang / 3840.0
            else:
                s = math.sin(0.5 * ang) / ang
            qa, qb, qc, qd = math.cos(0.5 * ang), rx * s, ry * s, rz * s
            w, x, y, z = (
                w * qa - x * qb - y * qc - z * qd,
                w * qb + x * qa + y * qd - z * qc,
                w * qc - x * qd + y * qa + z * qb,
                w * qd + x * qc - y * qb + z * qa,
            )
            n = math.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / n, x / n, y / n, z / n
            alpha = 1.0 - math.exp(-dt_s / tau_s) if tau_s > 0 else 1.0
            lx += alpha * (ax - lx)
            ly += alpha * (ay - ly)
            lz += alpha * (az - lz)
        if not has_up:
            # Live world up: accumulate q ⊗ (R_a·a) ⊗ q* over the first window, then fix it.
            if has_rot:
                ax, ay, az = (r0 * ax + r1 * ay + r2 * az, r3 * ax + r4 * ay + r5 * az,
                              r6 * ax + r7 * ay + r8 * az)
            fstate[UP_SUM] += (1 - 2 * (y * y + z * z)) * ax + 2 * (x * y - w * z) * ay + 2 * (x * z + w * y) * az
            fstate[UP_SUM + 1] += 2 * (x * y + w * z) * ax + (1 - 2 * (x * x + z * z)) * ay + 2 * (y * z - w * x) * az
            fstate[UP_SUM + 2] += 2 * (x * z - w * y) * ax + 2 * (y * z + w * x) * ay + (1 - 2 * (x * x + y * y)) * az
            if ti - t0 >= up_window_ns:
                sx, sy, sz = fstate[UP_SUM], fstate[UP_SUM + 1], fstate[UP_SUM + 2]
                un = math.sqrt(sx * sx + sy * sy + sz * sz)
                if un > 1e-12:
                    fstate[UP], fstate[UP + 1], fstate[UP + 2] = sx / un, sy / un, sz / un
                    has_up = True
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = w, x, y, z
        has_last = True
        last_t = ti
        ox0, oy0, oz0 = gyro[i, 0], gyro[i, 1], gyro[i, 2]
    fstate[Q], fstate[Q + 1], fstate[Q + 2], fstate[Q + 3] = w, x, y, z
    fstate[ACC_LP], fstate[ACC_LP + 1], fstate[ACC_LP + 2] = lx, ly, lz
    fstate[LAST_GYRO], fstate[LAST_GYRO + 1], fstate[LAST_GYRO + 2] = ox0, oy0, oz0
    istate[HAS_LAST] = 1 if has_last else 0
    istate[LAST_T] = last_t
    istate[T0] = t0
    istate[HAS_UP] = 1 if has_up else 0


_KERNEL = jit.Lazy(steps_python)  # the GIL kept: a release would let a thread in for up to 5 ms


def steps():
    """`steps_python` compiled (numba, once per process; from the cache when it is there)."""
    return _KERNEL.get()


def warm() -> float:
    """Compile `steps` for the argument types `TiltCorrectedIntegrator.push` passes (or load it from the
    cache) now, not on a session's first frame; returns the seconds it took (~3 s once per machine, then
    well under 1 s). `orinet serve` calls it at start-up."""
    import time

    t0 = time.perf_counter()
    steps()(np.zeros(1, dtype=np.int64), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(N_FSTATE),
            np.zeros(N_ISTATE, dtype=np.int64), np.zeros(N_PARAMS), 0, np.empty((1, 4)))
    return time.perf_counter() - t0


def pack_params(k_gain: float, tau_s: float, sigma: float, gravity: float,
                matrix: tuple[float, ...] | None, rot: list[float] | None) -> np.ndarray:
    """The parameter vector of `steps` (see the indices above)."""
    p = np.zeros(N_PARAMS)
    p[[K_GAIN, TAU, SIGMA, GRAVITY, TWO]] = k_gain, tau_s, sigma, gravity, 2.0
    if matrix is not None:
        p[HAS_M], p[M:M + 9] = 1.0, matrix
    if rot is not None:
        p[HAS_ROT], p[ROT:ROT + 9] = 1.0, rot
    return p
