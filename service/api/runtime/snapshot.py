"""Snapshot and restore of a streaming session: a versioned, JSON-able dict of everything a session
holds between frames (counters, `last_t_ns`, the timeline, the streamer's state), and the way back.

    snap = capture(session)                      # on the event loop, between two worker calls
    text = dumps(snap)                           # JSON; float64 exact (repr floats, arrays as base64 bytes)
    session = restore(loads(text), sessions)     # a fresh session built from the snapshot's spec, state overlaid

How a streamer is restored: the session is built again from its creation spec (method, gate, start,
bias, auto-calibration, on_gap) exactly as `POST /sessions` built it, and the plain state of every
stateful object under it (the streamer, a wrapper's inner streamer, the engine session, the timeline:
numbers, strings, numpy arrays, lists, enums) is written over the fresh one's, attribute by attribute.
References to shared or configured objects (the engine and its ONNX sessions, a library filter's
stateless instance, gains, factories) are not stored: the fresh build has them. Bit-exact: arrays are
stored as their bytes, floats as `repr` (shortest round-trip), so the restored stream continues with
the very same numbers.

A class whose state layout changed has an `upgrade_state(attrs)` that turns the attributes of an older
snapshot into its own (`TiltCorrectedIntegrator`'s lists became two arrays); overlay calls it.

A streamer whose state lives in C but can be read as plain values (VQF's `state` dict: `VqfStreamer`)
has a `sync_state()` that copies it into its attributes; capture calls it first.

A streamer holding state that Python cannot read (imufusion's C `Ahrs` and `Bias`: `fusion`,
`fusion-calibrated`) is marked `replay`: its snapshot has no streamer state, and the durable layer
(`runtime.durable`) keeps the samples it was pushed instead and replays them into a fresh build on
restore (deterministic, so equal to the bit; the cost grows with the stream's length).

Trust boundary: a snapshot is data, never code (no pickle). `loads` builds only numpy arrays, numbers,
enums and `Samples` of the classes named in `_VALUE_CLASSES`/`service.*` enums; a snapshot naming
anything else is refused. Still, the store is the service's own: whoever can write it can change
sessions' state, so it must not be writable by clients (a file next to the service, a Redis that
only the replicas reach).
"""

from __future__ import annotations

import base64
import enum
import importlib
import json
import math
from datetime import datetime
from typing import Any

import numpy as np
import orjson

from service.core.bias_observer import BiasObserver
from service.core.streaming import Samples
from service.core.timeline import OnGap, Timeline
from service.errors import SessionError

VERSION = 1

# Objects whose attributes are state: walked on capture, overlaid on restore.
_STATEFUL_BASES: tuple[type, ...] = (Timeline, BiasObserver)
# Value objects rebuilt from their fields.
_VALUE_CLASSES = {"service.core.streaming:Samples": Samples}
# Objects whose state lives in C and cannot be read: the session is restored by replay.
_OPAQUE_MODULES = ("imufusion",)
# Streamers that come to hold such objects (made lazily, so a fresh one holds none yet).
_REPLAY_CLASSES = frozenset({"service.core.peers:FusionStreamer"})
# Attributes never stored (the fresh build's are kept): references and configuration.
_SKIP_ATTRS = frozenset({"engine", "_factory", "_rest", "_make", "_filter", "params", "_options", "_kernel"})


class SnapshotError(SessionError):
    """A stored session could not be restored (a snapshot of another version, or of another build)."""


def _name(obj: Any) -> str:
    cls = type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def _is_stateful(v: Any) -> bool:
    return isinstance(v, _STATEFUL_BASES) or (hasattr(v, "push") and hasattr(v, "flush") and hasattr(v, "__dict__"))


def _is_opaque(v: Any) -> bool:
    return type(v).__module__.split(".")[0] in _OPAQUE_MODULES


class _Capture:
    def __init__(self) -> None:
        self.replay = False

    def value(self, v: Any) -> Any:
        t = type(v)
        if t is float:  # the most common value first (a streamer's state is mostly floats)
            return v if math.isfinite(v) else {"__f": repr(v)}
        if t is list:
            return [self.value(x) for x in v]
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, enum.Enum):
            return {"__enum": _name(v), "v": v.value}
        if isinstance(v, int):
            return v
        if isinstance(v, float):
            return v if math.isfinite(v) else {"__f": repr(v)}
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            return {"__nd": a.dtype.str, "s": list(a.shape), "b": base64.b64encode(a.tobytes()).decode("ascii")}
        if isinstance(v, np.generic):
            return {"__np": v.dtype.str, "b": base64.b64encode(v.tobytes()).decode("ascii")}
        if isinstance(v, list):
            return [self.value(x) for x in v]
        if isinstance(v, tuple):
            return {"__tup": [self.value(x) for x in v]}
        if isinstance(v, dict):
            return {"__map": [[self.value(k), self.value(x)] for k, x in v.items()]}
        if isinstance(v, datetime):
            return {"__dt": v.isoformat()}
        if isinstance(v, Samples):
            return {"__val": "service.core.streaming:Samples",
                    "f": {"t_ns": self.value(v.t_ns), "gyro_rad_s": self.value(v.gyro_rad_s),
                          "accel_m_s2": self.value(v.accel_m_s2)}}
        if _is_opaque(v):
            self.replay = True
            return {"__skip": _name(v)}
        if _is_stateful(v):
            return self.obj(v)
        return {"__skip": _name(v)}  # a reference or configuration: the fresh build has it

    def obj(self, o: Any) -> dict:
        if _name(o) in _REPLAY_CLASSES:
            self.replay = True
        sync = getattr(o, "sync_state", None)
        if sync is not None:  # state kept in C (VQF's) copied into plain attributes first
            sync()
        attrs = {k: self.value(x) for k, x in vars(o).items() if k not in _SKIP_ATTRS}
        return {"__obj": _name(o), "a": attrs}


def encode_state(obj: Any) -> tuple[dict, bool]:
    """(the state of a stateful object, whether it needs a replay instead)."""
    c = _Capture()
    state = c.obj(obj)
    return state, c.replay


def decode_value(v: Any) -> Any:
    if v is None or isinstance(v, (bool, str, int, float)):
        return v
    if isinstance(v, list):
        return [decode_value(x) for x in v]
    if not isinstance(v, dict):
        raise SnapshotError(f"unexpected value in a snapshot: {type(v).__name__}")
    if "__nd" in v:
        return np.frombuffer(base64.b64decode(v["b"]), dtype=np.dtype(v["__nd"])).reshape(v["s"]).copy()
    if "__np" in v:
        return np.frombuffer(base64.b64decode(v["b"]), dtype=np.dtype(v["__np"]))[0]
    if "__f" in v:
        return float(v["__f"])
    if "__tup" in v:
        return tuple(decode_value(x) for x in v["__tup"])
    if "__map" in v:
        return {decode_value(k): decode_value(x) for k, x in v["__map"]}
    if "__dt" in v:
        return datetime.fromisoformat(v["__dt"])
    if "__enum" in v:
        mod, _, qual = v["__enum"].partition(":")
        if not mod.startswith("service."):
            raise SnapshotError(f"a snapshot names the enum {v['__enum']!r}, outside the service")
        cls = getattr(importlib.import_module(mod), qual)
        if not (isinstance(cls, type) and issubclass(cls, enum.Enum)):
            raise SnapshotError(f"{v['__enum']!r} is not an enum")
        return cls(v["v"])
    if "__val" in v:
        cls = _VALUE_CLASSES.get(v["__val"])
        if cls is None:
            raise SnapshotError(f"a snapshot names the value class {v['__val']!r}, which is not restorable")
        return cls(**{k: decode_value(x) for k, x in v["f"].items()})
    raise SnapshotError(f"unexpected object in a snapshot: keys {sorted(v)[:3]}")


def overlay(fresh: Any, state: dict, build=None) -> Any:
    """Write a captured state over `fresh` (an object of the same class, freshly built); returns it.

    `build(owner, attr, class_name)` makes a missing stateful object (e.g. an `AutoStart`'s inner
    estimator, None in a fresh build); without it a missing one is an error."""
    if _name(fresh) != state["__obj"]:
        raise SnapshotError(f"the stored state is of {state['__obj']}, the fresh build is {_name(fresh)}")
    objects, plain = [], {}
    for k, v in state["a"].items():  # plain values first: a missing object's builder may read them
        if isinstance(v, dict) and "__skip" in v:
            continue
        if isinstance(v, dict) and "__obj" in v:
            objects.append((k, v))
            continue
        plain[k] = decode_value(v)
    upgrade = getattr(fresh, "upgrade_state", None)  # a class whose state layout changed reads the older one
    for k, v in (plain if upgrade is None else upgrade(plain)).items():
        setattr(fresh, k, v)
    for k, v in objects:
        cur = getattr(fresh, k, None)
        if cur is None or _name(cur) != v["__obj"]:
            if build is None:
                raise SnapshotError(f"{_name(fresh)}.{k}: no fresh {v['__obj']} to restore into")
            cur = build(fresh, k, v["__obj"])
        setattr(fresh, k, overlay(cur, v, build))
    return fresh


def dumps(snap: dict) -> str:
    """JSON text of a snapshot. orjson writes every float in a shortest form that reads back to the same
    double (as `json` does, 5–10× faster: a save is on the event loop); the standard library takes over for
    what orjson refuses (an integer beyond 64 bits). NaN and ±inf were encoded by `_Capture` already."""
    try:
        return orjson.dumps(snap).decode()
    except TypeError:
        return json.dumps(snap, separators=(",", ":"), allow_nan=False)


def loads(text: str | bytes) -> dict:
    snap = json.loads(text)
    if not isinstance(snap, dict) or snap.get("version") != VERSION:
        raise SnapshotError(f"stored session snapshot of version {snap.get('version') if isinstance(snap, dict) else '?'}"
                            f", this service reads version {VERSION}")
    return snap


__all__ = ["VERSION", "OnGap", "SnapshotError", "decode_value", "dumps", "encode_state", "loads", "overlay"]
