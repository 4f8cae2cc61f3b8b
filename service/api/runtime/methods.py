"""Method names the service accepts, and how each becomes a `Streamer`.

Names (`catalogue.parse_method_name`): `orinet` (the default model: `Settings.model`, else the folder
named in `models/DEFAULT`), `orinet:NAME` (model folder `models/NAME`), and every classical record of
`service.core.catalogue` that streams (`MethodSpec.stream`; the others, such as RIANN, are refused with
the list of those that do). Tuned methods stream with the gains tuned on the training split
(`service/core/tuned_gains.json`), the same gains `orinet evaluate` uses, so a session and an offline
evaluation agree.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.core import catalogue
from service.core import models as model_store
from service.core.engine import Engine
from service.core.gates import Gate
from service.core.no_rest import NoRestStart, none_method_streamer
from service.core.streaming import Streamer
from service.errors import ConfigError, ModelError

ORINET = catalogue.MODEL_METHOD


@dataclass(frozen=True)
class ResolvedMethod:
    """A validated method name. `model_name` is the model folder for network methods, else None."""

    name: str
    model_name: str | None

    @property
    def is_network(self) -> bool:
        return self.model_name is not None


class MethodRegistry:
    """Resolves method names, loads each model once (thread-safe), builds streamers."""

    def __init__(self, default_model: str | None = None):
        self._default_model_override = default_model
        self._models: dict[str, Any] = {}
        self._cards: dict[str, Any] = {}  # model name → its card (model.json), read once
        self._engines: dict[tuple, Any] = {}
        self._registered: dict[str, Any] = {}  # in-memory models (embedding, tests): name → WindowModel
        self._lock = threading.Lock()

    # ---- model catalogue ----

    def register_model(self, name: str, model: Any) -> None:
        """Serve an in-memory `engine.WindowModel` as `orinet:NAME` (no model folder needed)."""
        with self._lock:
            self._registered[name] = model
            self._models[name] = model

    def model_names(self) -> list[str]:
        try:
            names = model_store.list_models()
        except Exception:  # noqa: BLE001 - a broken models/ folder must not take the listing down
            names = []
        return sorted({*(n if isinstance(n, str) else n.name for n in names), *self._registered})

    def model_cards(self) -> list[dict]:
        return [c.to_dict() for c in model_store.list_models()]

    def default_model_name(self) -> str | None:
        """The model `orinet` means, or None when there is none (no engine, no models/DEFAULT)."""
        if self._default_model_override:
            return self._default_model_override
        try:
            return model_store.default_model_name()
        except Exception:  # noqa: BLE001 - missing DEFAULT is reported by resolve()
            return None

    def valid_methods(self) -> list[str]:
        """Every name `resolve` accepts now, for error messages and GET /models."""
        out = [ORINET] if self.default_model_name() else []
        out += [f"{ORINET}:{n}" for n in self.model_names()]
        return out + catalogue.streamable_names()

    def _unknown(self, method: str) -> ConfigError:
        return ConfigError(f"unknown method {method!r}; valid methods: {', '.join(self.valid_methods())}")

    def needs_calibration(self, method: str) -> bool:
        """Whether `method` needs a calibration segment: a calibrated catalogue method, or a model folder that
        is one (a `classical` card: the learned filter is `sins-tilt` with learned gains). Network models run
        on the raw gyro without one."""
        parsed = catalogue.parse_method_name(method.strip())
        if not parsed.is_model:
            return parsed.spec.calibrated
        classical = self.classical_of(self.resolve(method).model_name)
        return classical is not None and catalogue.get(classical[0]).calibrated

    def offline_name(self, method: str) -> str:
        """The name an offline job runs `method` under, validated like `resolve`: with ORINET_MODEL set,
        `orinet` becomes `orinet:MODEL` (the offline code reads models/DEFAULT, not this override)."""
        resolved = self.resolve(method)
        if resolved.name == ORINET and self._default_model_override:
            return f"{ORINET}:{resolved.model_name}"
        return resolved.name

    def resolve(self, method: str) -> ResolvedMethod:
        """Validate a method name (ConfigError listing the valid ones; ModelError if its model is missing)."""
        method = method.strip()
        try:
            parsed = catalogue.parse_method_name(method)
        except ConfigError:
            raise self._unknown(method) from None
        if not parsed.is_model:
            if not parsed.spec.streams:
                raise ConfigError(
                    f"method {method!r} cannot stream in a session (run it offline with POST /evaluate); "
                    f"valid methods: {', '.join(self.valid_methods())}"
                )
            return ResolvedMethod(method, None)
        if parsed.model is None:
            name = self.default_model_name()
            if not name:
                raise ModelError(
                    "method 'orinet' needs the default model, and none is installed (no models/DEFAULT "
                    "or ORINET_MODEL); use one of: " + ", ".join(self.valid_methods())
                )
            return ResolvedMethod(method, name)
        if parsed.model not in self.model_names():
            raise self._unknown(method)
        return ResolvedMethod(method, parsed.model)

    def classical_of(self, name: str) -> tuple[str, dict] | None:
        """(method, gains) when the model folder `name` is a `classical` card (the recipe's winner was
        a classical method), else None. In-memory models are never classical."""
        card = self.card_of(name)
        return None if card is None else card.classical

    def card_of(self, name: str):
        """The model card of `name` (a folder's `model.json`, read once, then shared), or None for an
        in-memory model without one."""
        with self._lock:
            if name in self._registered:
                return getattr(self._registered[name], "card", None)
            if name in self._cards:
                return self._cards[name]
        card = model_store.read_card(model_store.resolve_model_path(name))
        with self._lock:
            return self._cards.setdefault(name, card)

    def no_rest_bias(self, resolved: ResolvedMethod) -> np.ndarray:
        """The bias a session of `resolved` starts with when none is given: its model's IMU bias (the card's
        `imu` block), else zero (a catalogue method, a model without a card or without that block)."""
        card = self.card_of(resolved.model_name) if resolved.model_name else None
        known = None if card is None else card.no_rest_bias_rad_s
        return np.zeros(3) if known is None else np.asarray(known, dtype=float).copy()

    def model(self, name: str):
        """The loaded model `name` (loaded on first use, then shared by every session)."""
        with self._lock:
            if name in self._models:
                return self._models[name]
        loaded = model_store.load_model(name)
        with self._lock:
            return self._models.setdefault(name, loaded)

    def engine(self, model_name: str, gate: Gate | None):
        """The shared `engine.Engine` for (model, gate): its sessions are advanced in one batched call."""
        model = self.model(model_name)
        gate_value = gate.value if gate is not None else getattr(model, "gate_default", None)
        key = (model_name, gate_value)  # the card's default gate and the same gate named share an engine
        with self._lock:
            if key in self._engines:
                return self._engines[key]
        eng = Engine(model, gate_value)
        with self._lock:
            return self._engines.setdefault(key, eng)

    # ---- streamers ----

    def make_streamer(
        self, resolved: ResolvedMethod, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray, gate: Gate | None,
        nothing_measured: bool = False,
    ) -> Streamer:
        """The session's estimator. `nothing_measured` (no bias given, no rest to take one from): a card
        with a `none` method gets both, chosen at the first sample or calibration (`core.no_rest`)."""
        if not resolved.is_network:
            if gate is not None:
                raise ConfigError(f"gate applies to the orinet methods only, not to {resolved.name!r}")
            return catalogue.make_streamer(resolved.name, q0_wxyz, gyro_bias_rad_s, **catalogue.tuned_gains(resolved.name))
        classical = self.classical_of(resolved.model_name)
        if classical is not None:
            if gate is not None:
                raise ConfigError(f"gate applies to network models only; {resolved.name!r} is the classical "
                                  f"method {classical[0]!r}")
            own = catalogue.make_streamer(classical[0], q0_wxyz, gyro_bias_rad_s, **classical[1])
            card = self.card_of(resolved.model_name)
            other = None if card is None or not nothing_measured else card.none_classical
            if other is None:
                return own
            none_method = none_method_streamer(other[0], other[1], q0_wxyz, gyro_bias_rad_s)
            return NoRestStart(own, none_method, classical[0], other[0], card.rest_bias_offset_rad_s)
        return self.engine(resolved.model_name, gate).open(q0_wxyz, gyro_bias_rad_s)

    @staticmethod
    def batch_key(streamer: Streamer):
        """Streamers with the same key advance together (the engine that opened them), else None."""
        return getattr(streamer, "engine", None)

    def batch_push(self, key: Any):
        """The batched push for streamers of one engine (one onnxruntime run per window step), or None."""
        if key is None:
            return None
        return lambda streamers, samples: key.step_batch(list(zip(streamers, samples, strict=True)))

    def window_size(self, streamer: Streamer) -> int:
        """Samples per window: N for the network (it lags N−1 samples), 1 for the classical methods."""
        return int(getattr(streamer, "lag_samples", 0)) + 1
