"""Streaming sessions: what one session holds between frames, and the session table.

A session's counters are updated on the event loop; its streamer only ever by the inference worker
(`runtime.worker`), so a streamer needs no lock of its own. The table is guarded by a lock.

Admission: `Settings.max_sessions` counts the *active* sessions only (`Session.active`): not flushed,
and connected or used within `Settings.session_inactive_s`. A finished (flushed) session, or one whose
client left a minute ago, stays in the table (its backlog, `GET /sessions/ID`, a resume) until it
idles out, but does not keep a new one out. The table itself is bounded by `max_sessions_kept`:
when it is full, the inactive session idle longest (flushed ones first) is deleted to make room.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from service.api.errors import AlreadyConnected, SessionLimit, UnknownSession
from service.api.runtime.methods import MethodRegistry, ResolvedMethod
from service.api.runtime.metrics import Metrics
from service.api.runtime.worker import Target
from service.api.settings import Settings
from service.core import quaternion as quat
from service.core.autostart import LEVEL_SECONDS, AutoStart, Chooser, StartChoice
from service.core.gates import Gate
from service.core.streaming import Streamer
from service.core.timeline import OnGap, Timeline, card_rate_hz
from service.core.types import ImuData
from service.workflows.calibration import method_calibration
from service.workflows.estimation import FALLBACK_WITH_REST, FALLBACK_WITHOUT_REST, METHOD_AUTO, choose_method


def _now() -> datetime:
    return datetime.now(UTC)


@dataclass
class Session:
    """One streaming session. Counters are updated on the event loop; the streamer by the worker."""

    session_id: str
    method: ResolvedMethod
    gate: Gate | None
    streamer: Streamer
    target: Target
    window_size: int
    initial_quaternion: np.ndarray | None  # None while a session that levels itself has not started
    gyro_bias_rad_s: np.ndarray
    timeline: Timeline = field(default_factory=Timeline)
    auto_calibrate_s: float | None = None
    warnings: list[str] = field(default_factory=list)  # rate, gaps bridged, auto-calibration notes, in order
    created_at: datetime = field(default_factory=_now)
    samples_in: int = 0
    samples_out: int = 0
    last_t_ns: int | None = None  # last sample accepted
    last_emitted_t_ns: int | None = None
    last_quaternion: np.ndarray | None = None
    flushed: bool = False
    calibration: dict = field(default_factory=lambda: {"status": "none", "job_id": None, "gyro_bias": None, "error": None})
    undelivered: list[str] = field(default_factory=list)  # reply frames a dropped connection did not take
    last_activity_s: float = field(default_factory=time.monotonic)
    _connection: Any = None  # the live connection's close callback (async fn(code, reason)) or None
    spec: dict = field(default_factory=dict)  # what create() was given: rebuilds the session (runtime.durable)
    durable: dict = field(default_factory=dict)  # the durable layer's bookkeeping (seq, replies kept)
    resolved_method: str | None = None  # what runs: for `auto`, None until the start chose

    @property
    def needs_accel(self) -> bool:
        return bool(getattr(self.streamer, "needs_accel", False))

    @property
    def started(self) -> bool:
        """False while an `AutoStart` session still buffers its first samples."""
        return bool(getattr(self.streamer, "started", True))

    @property
    def running_method(self) -> str | None:
        """The catalogue method a model session that could run either of its card's methods runs (its own,
        or its `none` method: `core.no_rest`); None before that choice or for any other session."""
        return getattr(self.streamer, "running_method", None)

    @property
    def training_rate_hz(self) -> float | None:
        return self.timeline.expected_rate_hz

    def adopt_started(self, batch_key: Callable[[Streamer], Any]) -> list[str]:
        """Once an `AutoStart` streamer has started: its start quaternion and bias become the session's, its
        estimator the worker's target (so that network sessions batch again). Returns its warnings."""
        auto = self.streamer
        if not isinstance(auto, AutoStart) or not auto.started:
            return []
        self.initial_quaternion = auto.start_quaternion.copy()
        self.gyro_bias_rad_s = auto.bias_rad_s
        self.resolved_method = auto.method_name
        self.window_size = int(getattr(auto.inner, "lag_samples", 0)) + 1
        self.streamer = auto.inner
        self.target = Target(auto.inner, batch_key(auto.inner))
        return list(auto.warnings)

    @property
    def effective_gate(self) -> str | None:
        """The gate in use (the model card's default unless one was asked); None for classical methods."""
        eng_gate = getattr(getattr(self.streamer, "engine", None), "gate", None)
        return None if eng_gate is None else str(getattr(eng_gate, "value", eng_gate))

    @property
    def connected(self) -> bool:
        return self._connection is not None

    def touch(self) -> None:
        self.last_activity_s = time.monotonic()

    def idle_s(self) -> float:
        return time.monotonic() - self.last_activity_s

    def active(self, inactive_after_s: float) -> bool:
        """Whether the session counts against `max_sessions`: not flushed, and connected or used lately."""
        return not self.flushed and (self._connection is not None or self.idle_s() <= inactive_after_s)


# `auto` without a rest: the seconds a session buffers before its first output, for the IMU check
# (`imu_check`'s innovation ratio over 10 s: EuRoC's eleven flights 0.01–0.52 against the default's card,
# TUM-VI's six rooms, calibrated and raw, 0.90–1.38; over 5 s a raw room gives 0.70, under the 0.75 line)
AUTO_CHECK_SECONDS = 10.0


def _resolved(registry: MethodRegistry, name: str, asked: ResolvedMethod) -> ResolvedMethod:
    """The method `name` (a start's choice), or `asked` itself when it is the one asked."""
    return asked if name == asked.name else registry.resolve(name)


def _make_chosen(registry: MethodRegistry, chosen: ResolvedMethod, q0: np.ndarray, bias: np.ndarray,
                 gate: Gate | None, unmeasured: bool = False) -> Streamer:
    """The start's streamer; a gate asked for the model does not go to a generic filter chosen instead.
    `unmeasured`: the session was created with no bias and no rest (`MethodRegistry.make_streamer`)."""
    return registry.make_streamer(chosen, q0, bias, gate if chosen.is_network else None, unmeasured)


# The shortest stretch the IMU check is made on: a flush before `AUTO_CHECK_SECONDS` starts from what was
# buffered, and under this there is too little to tell one IMU from another (the model runs, with a note).
MIN_CHECK_SECONDS = 2.0


UNKNOWN_SESSION = (
    "unknown or expired session (it was never created, was deleted or expired; with ORINET_STATE_BACKEND=memory "
    "also when the service restarted)"
)


class SessionStore:
    """The session table. Ids are `secrets.token_urlsafe(24)` (192 random bits)."""

    def __init__(self, settings: Settings, registry: MethodRegistry, metrics: Metrics):
        self._settings = settings
        self._registry = registry
        self._metrics = metrics
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self.durable: Any = None  # runtime.durable.Durability, set by the app context; None: memory only

    @property
    def registry(self) -> MethodRegistry:
        return self._registry

    def __len__(self) -> int:
        return len(self._sessions)

    def create(
        self, method: str, initial_quaternion: np.ndarray | None, gyro_bias_rad_s: np.ndarray | None, gate: Gate | None,
        auto_calibrate_s: float | None = None, on_gap: OnGap | str = OnGap.ERROR,
    ) -> Session:
        """Build a session (loads the model on first use: call from a thread, not the event loop).

        Without `initial_quaternion`, or with `auto_calibrate_s`, the streamer is an `AutoStart` that
        buffers the first samples (0.5 s to level, or the rest) and then builds the method's estimator
        from the start it found (`service.core.autostart`)."""
        with self._lock:
            self._admit()
        session = self.build(method, initial_quaternion, gyro_bias_rad_s, gate, auto_calibrate_s, on_gap)
        with self._lock:
            self._admit()
            self._sessions[session.session_id] = session
            self._metrics.sessions.set(len(self._sessions))
        if self.durable is not None:
            self.durable.save(session)
        return session

    def build(
        self, method: str, initial_quaternion: np.ndarray | None, gyro_bias_rad_s: np.ndarray | None, gate: Gate | None,
        auto_calibrate_s: float | None = None, on_gap: OnGap | str = OnGap.ERROR, session_id: str | None = None,
    ) -> Session:
        """A session as `create` makes it, not in the table (a restore builds one with its stored id)."""
        spec = {"method": method, "initial_quaternion": initial_quaternion, "gyro_bias_rad_s": gyro_bias_rad_s,
                "gate": gate, "auto_calibrate_s": auto_calibrate_s, "on_gap": str(OnGap(on_gap))}
        auto = method.strip() == METHOD_AUTO
        resolved = self._resolve_auto(auto_calibrate_s is not None) if auto else self._registry.resolve(method)
        q0 = None if initial_quaternion is None else quat.normalize(np.asarray(initial_quaternion, dtype=float))
        bias = np.zeros(3) if gyro_bias_rad_s is None else np.asarray(gyro_bias_rad_s, dtype=float)
        if gyro_bias_rad_s is None and resolved.model_name:  # no bias given: the model's IMU bias, if it knows one
            bias = self._registry.no_rest_bias(resolved)
        # nothing measured (no bias given, no rest to take one from): a card's `none` method may run (`core.no_rest`)
        unmeasured = gyro_bias_rad_s is None and auto_calibrate_s is None
        # built at once even when the start is not known: checks the method and gate, gives lag and accel
        streamer = self._registry.make_streamer(resolved, np.array([1.0, 0.0, 0.0, 0.0]) if q0 is None else q0, bias,
                                                gate, unmeasured)
        card = self._registry.card_of(resolved.model_name) if resolved.is_network else None
        # `auto` with a model: the start decides between it and a generic filter (`_chooser`); an explicit
        # model with a rest: the start's rest bias is checked against its IMU (a warning, the model runs)
        # (only a card with an `imu` block can tell another IMU from its own)
        checkable = card is not None and card.imu is not None
        choose = (self._chooser(resolved, gate, auto, unmeasured) if checkable and (auto or auto_calibrate_s is not None)
                  else None)
        if q0 is None or auto_calibrate_s is not None or (auto and choose is not None):
            registry = self._registry
            seconds = auto_calibrate_s or (AUTO_CHECK_SECONDS if auto and choose is not None else LEVEL_SECONDS)
            streamer = AutoStart(
                lambda q, b, name: _make_chosen(registry, _resolved(registry, name, resolved), q, b, gate, unmeasured),
                q0_wxyz=q0, seconds=seconds, calibrate=auto_calibrate_s is not None,
                rest=method_calibration(resolved.name, card), gyro_bias_rad_s=bias,
                inner_needs_accel=bool(streamer.needs_accel), lag_samples=int(streamer.lag_samples),
                method=resolved.name, choose=choose, bias_given=gyro_bias_rad_s is not None,
            )
        key = self._registry.batch_key(streamer)
        return Session(
            session_id=session_id or secrets.token_urlsafe(24),
            method=resolved,
            gate=gate,
            streamer=streamer,
            target=Target(streamer, key),
            window_size=self._registry.window_size(streamer),
            initial_quaternion=q0,
            gyro_bias_rad_s=bias,
            # `auto`: the rate is checked by the start's choice (a note when the model runs), not against the
            # model's rate before the method is known
            timeline=Timeline(OnGap(on_gap), self._settings.max_gap_periods,
                              None if auto and choose is not None else card_rate_hz(card)),
            auto_calibrate_s=auto_calibrate_s,
            spec=spec,
            resolved_method=None if auto and isinstance(streamer, AutoStart) and choose is not None else resolved.name,
        )

    def _resolve_auto(self, has_rest: bool) -> ResolvedMethod:
        """`auto` before its start: the default model, or the generic filter when none is installed."""
        if self._registry.default_model_name():
            return ResolvedMethod(METHOD_AUTO, self._registry.default_model_name())
        return ResolvedMethod(FALLBACK_WITH_REST if has_rest else FALLBACK_WITHOUT_REST, None)

    def _chooser(self, resolved: ResolvedMethod, gate: Gate | None, auto: bool, unmeasured: bool = False) -> Chooser:
        """The start's choice (`estimation.choose_method`, as `orinet estimate` makes it on a file): for
        `auto`, the model on its own IMU and a generic filter on another; for a model named, the model
        with a warning when the stretch does not look like its IMU."""
        registry = self._registry

        def choose(stretch: ImuData, bias_at_rest: np.ndarray | None) -> StartChoice:
            warnings: list[str] = []
            asked = METHOD_AUTO if auto else resolved.name
            span_s = float(stretch.t_ns[-1] - stretch.t_ns[0]) * 1e-9 if len(stretch.t_ns) > 1 else 0.0
            if bias_at_rest is None and span_s < MIN_CHECK_SECONDS:  # flushed early: nothing to tell IMUs apart
                name = resolved.name if not auto else f"orinet:{registry.default_model_name()}"
                warnings.append(f"the stream ended {span_s:.2f} s in, before the IMU could be checked against the "
                                f"model's (it takes {MIN_CHECK_SECONDS:g} s); the model runs")
            else:
                name, _ = choose_method(asked, stretch, bias_at_rest, bias_at_rest is not None, warnings,
                                        registry.default_model_name())
            chosen = _resolved(registry, name, resolved)
            card = registry.card_of(chosen.model_name) if chosen.is_network else None
            # what the factory will build (with nothing measured: both of a card's methods, `core.no_rest`)
            probe = registry.make_streamer(chosen, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
                                           gate if chosen.is_network else None, unmeasured)
            return StartChoice(chosen.name, method_calibration(chosen.name, card), registry.no_rest_bias(chosen),
                               bool(probe.needs_accel), int(probe.lag_samples), warnings)

        return choose

    def active_count(self) -> int:
        limit = self._settings.session_inactive_s
        return sum(1 for s in self._sessions.values() if s.active(limit))

    def _admit(self) -> None:
        """Room for one more session, or SessionLimit (call with the lock held). Evicts one inactive session
        when the table is at `max_sessions_kept`."""
        st = self._settings
        if self.active_count() >= st.max_sessions:
            raise self._limit_error()
        if len(self._sessions) >= st.max_sessions_kept:
            idle = [s for s in self._sessions.values() if not s.active(st.session_inactive_s) and s._connection is None]
            if not idle:
                raise self._limit_error()
            gone = max(idle, key=lambda s: (s.flushed, s.idle_s()))
            del self._sessions[gone.session_id]
            self._metrics.sessions.set(len(self._sessions))
            # an eviction is a delete: out of the durable store too, which the cap keeps bounded
            if self.durable is not None:
                self.durable.forget(gone.session_id, gone)

    def _limit_error(self) -> SessionLimit:
        st = self._settings
        return SessionLimit(
            f"session limit reached ({st.max_sessions} active sessions); delete one (DELETE /sessions/ID) or flush a "
            f"finished stream, or wait: a session without a connection stops counting after {st.session_inactive_s:g} s "
            f"and expires after {st.session_idle_expiry_s:g} s without use"
        )

    def get(self, session_id: str, fresh: bool = False) -> Session:
        """The session; one this process does not hold is read from the durable store (`fresh`: also
        when the shared store has a newer save than the copy held, as a stream's connect asks)."""
        s = self._sessions.get(session_id)
        if s is not None and not (fresh and self.durable is not None and s._connection is None
                                  and self.durable.stale(s)):
            return s
        if self.durable is not None:
            got = self.durable.restore(session_id, self)
            if got is not None:
                with self._lock:
                    if s is None and session_id in self._sessions:  # restored at the same time elsewhere
                        return self._sessions[session_id]
                    self._sessions[session_id] = got
                    self._metrics.sessions.set(len(self._sessions))
                return got
        if s is not None:
            return s
        raise UnknownSession(UNKNOWN_SESSION)

    def remove(self, session_id: str) -> Session:
        with self._lock:
            s = self._sessions.pop(session_id, None)
            self._metrics.sessions.set(len(self._sessions))
        if self.durable is not None:
            self.durable.forget(session_id, s)
        if s is None:
            raise UnknownSession(UNKNOWN_SESSION)
        return s

    def attach(self, session: Session, closer: Callable) -> None:
        with self._lock:
            if session.session_id not in self._sessions:
                raise UnknownSession(UNKNOWN_SESSION)
            if session._connection is not None:
                raise AlreadyConnected(
                    "this session already has a live connection; close it first (one connection per session)"
                )
            session._connection = closer
            session.touch()

    def detach(self, session: Session, closer: Callable) -> None:
        with self._lock:
            if session._connection == closer:  # bound methods: equal, not identical
                session._connection = None
            session.touch()

    def idle_expired(self) -> list[Session]:
        """Remove and return the sessions with no connection idle for longer than the expiry."""
        limit = self._settings.session_idle_expiry_s
        with self._lock:
            gone = [s for s in self._sessions.values() if s._connection is None and s.idle_s() > limit]
            for s in gone:
                del self._sessions[s.session_id]
            self._metrics.sessions.set(len(self._sessions))
        if self.durable is not None:
            for s in gone:
                self.durable.forget(s.session_id, s)
        return gone

    def summary(self) -> dict:
        with self._lock:
            sessions = list(self._sessions.values())
        by_method: dict[str, int] = {}
        for s in sessions:
            by_method[s.method.name] = by_method.get(s.method.name, 0) + 1
        return {
            "sessions": len(sessions),
            "connected": sum(1 for s in sessions if s.connected),
            "active": sum(1 for s in sessions if s.active(self._settings.session_inactive_s)),
            "max_sessions": self._settings.max_sessions,
            "by_method": by_method,
        }

    def all(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())
