"""The OriNet sliding-window engine: a torch-free state machine over a window model, with a batch API.

Indices. Samples are numbered k = 0, 1, 2, … in arrival order. Step k (k ≥ 1) carries the state
from sample k−1 to sample k: ŵ_k (`gyro_t`), ŵ_{k−1} (`gyro_prev`), T_k = t_k − t_{k−1} (`dt_s`,
ns → s), and ΔQ_k = Q_k − Q_{k−1}. Q_0 is the session's initial quaternion, the orientation at
sample 0's t_ns; sample 0's gyro only serves as ŵ_{k−1} of step 1.

Schedule (the paper's Sec. III-A, with the dependency made explicit). A window of N steps ending at
step t covers steps t−N+1 … t and takes Q_{t−N} as `q_prev`. A step k lies in the N windows ending at
k … k+N−1; in the window ending at t it sits at position p = k − (t−N+1) + 1 and its estimate goes to
slot i = N+1−p (the model contract's "estimate i", stored at index i−1). When sample t arrives (t ≥ N):

1. run the window ending at t with q_prev = Q_{t−N};
2. store its N estimates; step t−N+1 now has its last one (its window ending at t was the last
   window containing it): fuse its estimates into ΔQ_{t−N+1};
3. Q_{t−N+1} = normalise(Q_{t−N} + ΔQ_{t−N+1}) and emit (t_{t−N+1}, Q_{t−N+1}).

So the window ending at t+1 needs Q_{t−N+1}, finalised in step 3 just before: the dependency holds, and
every output lags its input by N−1 samples (`lag_samples`). The first window runs when sample N
arrives (steps 1 … N, q_prev = Q_0). Q_0 itself is emitted by the first push.

Normalisation. The paper sums the increment onto the previous state (Q_{s−1} = ΔQ_{s−1} + Q_{s−2}) and
says nothing about the norm; we renormalise after every step so that the state stays a rotation
(the model was trained on unit states). With exact increments this changes nothing (see
`ExactIntegrationModel`).

Fewer than N estimates. Step k < N lies only in the windows ending at N … k+N−1 (a window ending
earlier would start before step 1), so it collects k estimates, in slots i = N+1−k … N. The steps
still pending at `flush()` (the last N−1) only have the slots of the windows that ran (step k of a
stream whose last sample is K−1 has slots 1 … K−k). A fusion uses the estimates present: the
averaging gate is their mean; for the ΔQ_Net gate the missing slots are filled with that mean before
`dqnet` runs. A stream of 2 … N samples (fewer than N steps) never fills a window: `flush()` runs one
window over its steps padded to N by repeating the last step (same ŵ, same T), keeps the estimates
of the real steps (one each) and drops the padding's.

Gates (the paper's eqs. 6–7): `average` = mean of the estimates; `dq_net` = dqnet.onnx on them;
`weighting` = (w1·average + w2·dq_net) / (w1 + w2). Default from the model card, overridable.

Gyro bias b (measured = true + b): `set_bias` applies to the samples pushed after the call; each
sample's gyro is corrected (ŵ − b) once, when it arrives.

World up. The models were trained in gravity-aligned frames (+z up), and the `tilt` variant's graph
takes +z as the world up. A session whose frame has its up elsewhere says so with `set_world_up(u)`
(before its first sample): the engine then runs the model in the frame turned by r, the shortest arc
with r ⊗ u ⊗ r* = +z (state Q' = r ⊗ Q), and emits r* ⊗ Q' in the session's own frame. Without it,
the session's frame is the model's.

Numbers: the state, the estimates and the fusion are float64; the model adapter casts its inputs to
float32 for onnxruntime. The batch API (`Engine.step_batch`, `advance_many`) advances many sessions
with one model call per window-step across them; a session fed sample by sample, in chunks or at
once goes through the same computations and gives identical output.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.core import quaternion as quat
from service.core.gates import Gate
from service.core.geometry import WORLD_UP, rotation_between
from service.core.streaming import Emitted, Samples, validate_bias, validate_samples, validate_world_up
from service.errors import ConfigError, ModelError, SessionError


class WindowModel(Protocol):
    """What the engine needs from a model (the ONNX pair of `service.core.models`, or a reference).

    run_windows: gyro_t, gyro_prev (B, N, 3) rad/s, dt_s (B, N, 1) s, q_prev (B, 4) wxyz,
    accel (B, N, 3) m/s² or None → dq (B, N, 4) float64, the increments of the N steps.
    run_dqnet: dq_estimates (B, N, 4) (slot i−1 = estimate i) → (B, 4) float64.
    """

    window_n: int
    needs_accel: bool
    gate_default: str
    gate_weights: tuple[float, float]

    def run_windows(
        self,
        gyro_t: np.ndarray,
        gyro_prev: np.ndarray,
        dt_s: np.ndarray,
        q_prev: np.ndarray,
        accel: np.ndarray | None,
    ) -> np.ndarray: ...

    def run_dqnet(self, dq_estimates: np.ndarray) -> np.ndarray: ...


@dataclass
class ExactIntegrationModel:
    """Reference window model: the exact physics increments a perfect network would output.

    Inside a window, Q_p = Q_{p−1} ⊗ exp(ŵ_{p−1}·T_p) from Q_0 = q_prev, and ΔQ_p = Q_p − Q_{p−1}, in
    float64, with `gyro_prev` = ŵ_{p−1} held over the step (the `sins` baseline's and the residual
    variant's convention). Its "dqnet" is the mean of the estimates. With it the engine reproduces
    `quaternion.integrate_gyro(q0, gyro[:-1], dt)`: every window starts from an exact
    state, so a step's N estimates are equal, their fusion is the same increment, and the sum
    Q_{k−1} + ΔQ_k is already unit. It checks the schedule, and gives the GA a meaningful landscape
    in tests.
    """

    window_n: int = 11
    needs_accel: bool = False
    gate_default: str = "average"
    gate_weights: tuple[float, float] = (1.0, 1.0)

    def run_windows(self, gyro_t, gyro_prev, dt_s, q_prev, accel):
        inc = quat.exp_rotvec(np.asarray(gyro_prev, dtype=float) * np.asarray(dt_s, dtype=float))
        out = np.empty(inc.shape)
        w, x, y, z = np.array(q_prev, dtype=float).T  # component-wise Hamilton product: fast for small B
        for p in range(inc.shape[1]):
            a, b, c, d = inc[:, p].T
            nw, nx, ny, nz = (
                w * a - x * b - y * c - z * d,
                w * b + x * a + y * d - z * c,
                w * c - x * d + y * a + z * b,
                w * d + x * c - y * b + z * a,
            )
            out[:, p, 0], out[:, p, 1], out[:, p, 2], out[:, p, 3] = nw - w, nx - x, ny - y, nz - z
            w, x, y, z = nw, nx, ny, nz
        return out

    def run_dqnet(self, dq_estimates):
        return np.asarray(dq_estimates, dtype=float).mean(axis=1)


class EngineSession:
    """One stream's state (implements `service.core.streaming.Streamer`).

    Holds the last N samples (bias-corrected gyro), the last finalised state Q and its sample index,
    and, for each step still inside the window, its estimates so far: `_est` (N, N, 4) with row
    k mod N for step k and column i−1 for estimate i, `_mask` (N, N) which of them exist.
    """

    def __init__(self, engine: Engine, q0_wxyz: np.ndarray):
        q0 = np.asarray(q0_wxyz, dtype=float)
        if q0.shape != (4,) or not np.all(np.isfinite(q0)) or np.linalg.norm(q0) < 1e-6:
            raise SessionError(f"initial quaternion must be 4 finite numbers [w, x, y, z], got {q0_wxyz!r}")
        n = engine.window_n
        self.engine = engine
        self.needs_accel = engine.model.needs_accel
        self.lag_samples = n - 1
        self._q = quat.normalize(q0)
        self._q0 = self._q.copy()
        self._frame: np.ndarray | None = None  # r of `set_world_up`, None: the session's frame is the model's
        self._n_seen = 0
        self._n_final = -1  # index of the last finalised sample
        self._tail_t = np.zeros(0, dtype=np.int64)
        self._tail_gyro = np.zeros((0, 3))
        self._tail_accel = np.zeros((0, 3))
        self._est = np.zeros((n, n, 4))
        self._mask = np.zeros((n, n), dtype=bool)
        self._bias = np.zeros(3)
        self._flushed = False

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._bias.copy()

    def push(self, samples: Samples) -> Emitted:
        return self.engine.step_batch([(self, samples)])[0]

    def flush(self) -> Emitted:
        return self.engine.flush_batch([self])[0]

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        self._bias = validate_bias(gyro_bias_rad_s)

    @property
    def world_up(self) -> np.ndarray:
        """The session frame's up (unit (3,)); +z unless `set_world_up` said otherwise."""
        z = np.array([0.0, 0.0, 1.0])
        return z if self._frame is None else quat.rotate(quat.conjugate(self._frame), z)

    def set_world_up(self, up: np.ndarray) -> None:
        """Where the session frame's up is (3 finite numbers, any norm > 0); before the first sample."""
        u = validate_world_up(up, self._n_seen > 0)
        self._frame = rotation_between(u, WORLD_UP)
        self._q = quat.normalize(quat.multiply(self._frame, self._q0))

    def _to_session_frame(self, q_wxyz: np.ndarray) -> np.ndarray:
        return q_wxyz if self._frame is None else quat.multiply(quat.conjugate(self._frame)[None], q_wxyz)

    # -- checks --------------------------------------------------------------------------------
    def _check(self, samples: Samples) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        if self._flushed:
            raise SessionError("the session was flushed (end of stream); open a new one to continue")
        last = int(self._tail_t[-1]) if len(self._tail_t) else None
        return validate_samples(samples, last, self.needs_accel)

class Engine:
    """Runs sessions of one window model with one gate. Sessions are opened with `open(q0)`."""

    def __init__(self, model: WindowModel, gate: Gate | str | None = None):
        self.model = model
        self.window_n = int(model.window_n)
        if self.window_n < 1:
            raise ModelError(f"window_n must be ≥ 1, got {self.window_n}")
        self.gate = Gate.parse(gate if gate is not None else model.gate_default)
        w1, w2 = (float(w) for w in model.gate_weights)
        if self.gate is Gate.WEIGHTING and not (np.isfinite(w1 + w2) and w1 + w2 != 0):
            raise ModelError(f"weighting gate needs w1 + w2 ≠ 0, got w1={w1}, w2={w2}")
        self._w = (w1, w2)

    def open(
        self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None, world_up: np.ndarray | None = None
    ) -> EngineSession:
        """A new session starting from q0 (the orientation at its first sample's t_ns)."""
        s = EngineSession(self, q0_wxyz)
        if gyro_bias_rad_s is not None:
            s.set_bias(gyro_bias_rad_s)
        if world_up is not None:
            s.set_world_up(world_up)
        return s

    # -- fusion --------------------------------------------------------------------------------
    def _fuse(self, est: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """est (M, N, 4), mask (M, N) → ΔQ (M, 4) by the engine's gate (missing slots: see module doc)."""
        cnt = mask.sum(axis=1)
        if np.any(cnt == 0):
            raise ModelError("internal: a step reached fusion without any estimate")
        avg = (est * mask[..., None]).sum(axis=1) / cnt[:, None]
        if self.gate is Gate.AVERAGE:
            return avg
        filled = np.where(mask[..., None], est, avg[:, None, :])
        net = np.asarray(self.model.run_dqnet(filled), dtype=float)
        if self.gate is Gate.DQ_NET:
            return net
        w1, w2 = self._w
        return (w1 * avg + w2 * net) / (w1 + w2)

    @staticmethod
    def _accumulate(q: np.ndarray, dq: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
        """normalise(q + dq) row-wise, (M, 4); a zero or non-finite sum is a model failure."""
        s = q + dq
        n = np.sqrt(np.einsum("ij,ij->i", s, s))
        bad = ~(np.isfinite(n) & (n > 1e-12))
        if np.any(bad):
            k = int(np.nonzero(bad)[0][0])
            raise ModelError(f"the model's increment left no valid quaternion at t_ns={int(t_ns[k])} (norm {n[k]})")
        return s / n[:, None]

    def _run(self, gyro_t, gyro_prev, dt_s, q_prev, accel) -> np.ndarray:
        dq = np.asarray(self.model.run_windows(gyro_t, gyro_prev, dt_s, q_prev, accel), dtype=float)
        if dq.shape != gyro_t.shape[:2] + (4,):
            raise ModelError(f"the window model returned shape {dq.shape}, expected {gyro_t.shape[:2] + (4,)}")
        return dq

    # -- batch API -----------------------------------------------------------------------------
    def step_batch(self, pairs: Sequence[tuple[EngineSession, Samples]]) -> list[Emitted]:
        """Push samples into many sessions at once; one model call per window-step across them.

        Returns, per pair, what got finalised (as `push` would)."""
        n = self.window_n
        if not pairs:
            return []
        seen: set[int] = set()
        checked = []
        for s, smp in pairs:
            if s.engine is not self:
                raise SessionError("a session was given to an engine that did not open it")
            if id(s) in seen:
                raise SessionError("the same session appears twice in one batch; concatenate its samples")
            seen.add(id(s))
            checked.append(s._check(smp))
        b = len(pairs)
        sessions = [s for s, _ in pairs]
        needs_accel = self.model.needs_accel
        # local sample arrays: each session's tail (≤ N samples) followed by its new samples
        lt, lg, la, offset, first_end, rounds = [], [], [], [], [], []
        for s, (t, g, a) in zip(sessions, checked):
            lt.append(np.concatenate([s._tail_t, t]))
            lg.append(np.concatenate([s._tail_gyro, g - s._bias]))
            if needs_accel:
                la.append(np.concatenate([s._tail_accel, a]))
            offset.append(s._n_seen - len(s._tail_t))  # global index of local index 0
            start = max(n, s._n_seen)  # global end of the first window this call runs
            first_end.append(start)
            rounds.append(max(0, s._n_seen + len(t) - start))
        rounds_a = np.array(rounds)
        offset_a = np.array(offset, dtype=np.int64)
        first_a = np.array(first_end, dtype=np.int64)
        out_t = [[] for _ in range(b)]
        out_q = [[] for _ in range(b)]
        for j, s in enumerate(sessions):
            if s._n_seen == 0 and len(lt[j]):
                out_t[j].append(lt[j][:1])
                out_q[j].append(s._q[None, :].copy())
        max_r = int(rounds_a.max()) if b else 0
        if max_r:
            lmax = max(len(x) for x in lt)
            t_pad = np.zeros((b, lmax), dtype=np.int64)
            g_pad = np.zeros((b, lmax, 3))
            a_pad = np.zeros((b, lmax, 3)) if needs_accel else None
            dt_pad = np.zeros((b, lmax))
            for j in range(b):
                m = len(lt[j])
                t_pad[j, :m] = lt[j]
                g_pad[j, :m] = lg[j]
                if needs_accel:
                    a_pad[j, :m] = la[j]
                dt_pad[j, 1:m] = np.diff(lt[j]).astype(float) * 1e-9  # ns → s
            q = np.stack([s._q for s in sessions])
            est = np.stack([s._est for s in sessions])
            mask = np.stack([s._mask for s in sessions])
            pos = np.arange(1, n + 1)  # positions p = 1..N inside a window
            slots = n - pos  # index of estimate i = N+1−p
            win = np.arange(-n + 1, 1)  # local offsets of a window's steps from its end
            emit_t = np.zeros((max_r, b), dtype=np.int64)
            emit_q = np.zeros((max_r, b, 4))
            for r in range(max_r):
                act = np.nonzero(rounds_a > r)[0]
                end_g = first_a[act] + r  # global index of each window's last step
                end_l = end_g - offset_a[act]
                idx = end_l[:, None] + win[None, :]
                rows = act[:, None]
                gt = g_pad[rows, idx]
                gp = g_pad[rows, idx - 1]
                dts = dt_pad[rows, idx][..., None]
                acc = a_pad[rows, idx] if needs_accel else None
                dq = self._run(gt, gp, dts, q[act], acc)
                ring = (end_g[:, None] - n + pos[None, :]) % n
                est[rows, ring, slots[None, :]] = dq
                mask[rows, ring, slots[None, :]] = True
                r0 = (end_g - n + 1) % n  # the step leaving the window
                fused = self._fuse(est[act, r0], mask[act, r0])
                t_emit = t_pad[act, end_l - n + 1]
                q[act] = self._accumulate(q[act], fused, t_emit)
                mask[act, r0] = False
                emit_t[r, act] = t_emit
                emit_q[r, act] = q[act]
            for j, s in enumerate(sessions):
                s._q = q[j].copy()
                s._est = est[j].copy()
                s._mask = mask[j].copy()
                if rounds[j]:
                    out_t[j].append(emit_t[: rounds[j], j])
                    out_q[j].append(emit_q[: rounds[j], j])
                    s._n_final = first_end[j] + rounds[j] - n
        results = []
        for j, s in enumerate(sessions):
            added = len(checked[j][0])
            if s._n_seen == 0 and added:
                s._n_final = max(s._n_final, 0)
            s._n_seen += added
            s._tail_t = lt[j][-n:].copy()
            s._tail_gyro = lg[j][-n:].copy()
            if needs_accel:
                s._tail_accel = la[j][-n:].copy()
            if out_t[j]:
                results.append(Emitted(np.concatenate(out_t[j]).astype(np.int64),
                                       s._to_session_frame(np.concatenate(out_q[j]))))
            else:
                results.append(Emitted.empty())
        return results

    def flush_batch(self, sessions: Sequence[EngineSession]) -> list[Emitted]:
        """Finalise every pending step of each session with the estimates it has (end of stream).

        A session flushed once answers an empty result to a second flush and refuses further pushes."""
        n = self.window_n
        for s in sessions:
            if s.engine is not self:
                raise SessionError("a session was given to an engine that did not open it")
        live = [s for s in sessions if not s._flushed and s._n_seen >= 2 and s._n_final < s._n_seen - 1]
        # streams that never filled a window: one window over their steps, padded to N
        short = [s for s in live if s._n_seen <= n]
        if short:
            gt = np.zeros((len(short), n, 3))
            gp = np.zeros((len(short), n, 3))
            dts = np.zeros((len(short), n, 1))
            acc = np.zeros((len(short), n, 3)) if self.model.needs_accel else None
            for j, s in enumerate(short):
                m = s._n_seen  # samples 0..m−1, all in the tail; real steps 1..m−1
                k = np.minimum(np.arange(1, n + 1), m - 1)  # sample of each position (padding repeats the last)
                kp = np.where(np.arange(1, n + 1) <= m - 1, k - 1, m - 1)
                gt[j] = s._tail_gyro[k]
                gp[j] = s._tail_gyro[kp]
                dts[j, :, 0] = (s._tail_t[k] - s._tail_t[k - 1]).astype(float) * 1e-9  # ns → s
                if acc is not None:
                    acc[j] = s._tail_accel[k]
            dq = self._run(gt, gp, dts, np.stack([s._q for s in short]), acc)
            for j, s in enumerate(short):
                for p in range(1, s._n_seen):  # step p at position p, estimate slot N−p
                    s._est[p % n, n - p] = dq[j, p - 1]
                    s._mask[p % n, n - p] = True
        # pending steps of all sessions, fused in one go, then summed in order
        steps, est_rows, mask_rows = [], [], []
        for s in live:
            ks = np.arange(s._n_final + 1, s._n_seen)
            steps.append(ks)
            est_rows.append(s._est[ks % n])
            mask_rows.append(s._mask[ks % n])
        fused_all = self._fuse(np.concatenate(est_rows), np.concatenate(mask_rows)) if live else np.zeros((0, 4))
        out: dict[int, Emitted] = {}
        at = 0
        for s, ks in zip(live, steps):
            fused = fused_all[at : at + len(ks)]
            at += len(ks)
            offset = s._n_seen - len(s._tail_t)
            t_ks = s._tail_t[ks - offset]
            qs = np.empty((len(ks), 4))
            q = s._q[None, :]
            for i in range(len(ks)):
                q = self._accumulate(q, fused[i : i + 1], t_ks[i : i + 1])
                qs[i] = q[0]
            s._q = q[0].copy()
            s._n_final = s._n_seen - 1
            s._mask[:] = False
            out[id(s)] = Emitted(t_ks.astype(np.int64), s._to_session_frame(qs))
        for s in sessions:
            s._flushed = True
        return [out.get(id(s), Emitted.empty()) for s in sessions]

    def run(
        self,
        q0_wxyz: Sequence[np.ndarray],
        samples: Sequence[Samples],
        gyro_bias_rad_s: Sequence[np.ndarray | None] | None = None,
        world_ups: Sequence[np.ndarray | None] | None = None,
    ) -> list[Emitted]:
        """Offline: open one session per stream, push everything, flush. Returns every sample's state."""
        if len(q0_wxyz) != len(samples):
            raise ConfigError(f"{len(q0_wxyz)} initial quaternions for {len(samples)} streams")
        biases = gyro_bias_rad_s if gyro_bias_rad_s is not None else [None] * len(samples)
        ups = world_ups if world_ups is not None else [None] * len(samples)
        sessions = [self.open(q0, b, u) for q0, b, u in zip(q0_wxyz, biases, ups, strict=True)]
        first = self.step_batch(list(zip(sessions, samples)))
        last = self.flush_batch(sessions)
        return [Emitted.concat([a, z]) for a, z in zip(first, last)]


def advance_many(pairs: Sequence[tuple[EngineSession, Samples]]) -> list[Emitted]:
    """`Engine.step_batch` over sessions of possibly several engines (grouped by engine, order kept)."""
    results: list[Emitted | None] = [None] * len(pairs)
    groups: dict[int, list[int]] = {}
    engines: dict[int, Engine] = {}
    for j, (s, _) in enumerate(pairs):
        groups.setdefault(id(s.engine), []).append(j)
        engines[id(s.engine)] = s.engine
    for key, idxs in groups.items():
        for j, em in zip(idxs, engines[key].step_batch([pairs[j] for j in idxs])):
            results[j] = em
    return results  # type: ignore[return-value]
