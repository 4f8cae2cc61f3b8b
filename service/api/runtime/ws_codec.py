"""The wire format of `WS /sessions/{session_id}/stream` (the protocol is described in
`service.api.routes.stream`): a client frame read and checked, and the reply frames written. Pure: no
session, no socket.

- `parse_frame` checks a whole client frame before anything of it is applied (raises `FrameError`, which
  names the protocol's error code, the sample index and the field).
- `reply_frames` writes the replies to an applied frame: one frame per quaternion for a sample frame, one
  `{"quaternions": [...]}` frame for a batch or a flush, with the warnings that wait for a reply frame.
- Speed: a well-formed batch frame is parsed by orjson and checked in one pass over plain lists
  (`_parse_batch_fast`); anything it does not accept is parsed again by the standard library and goes
  through the sample-by-sample checks, which name the error. A batch reply is written by orjson
  (`_batch_reply`): the numbers `json.dumps` writes, each read back to the same double.
"""

from __future__ import annotations

import json
import math
from itertools import chain

import numpy as np
import orjson

from service.api.errors import ErrorCode, FrameError
from service.api.schemas import MAX_ABS_ACCEL_M_S2, MAX_ABS_GYRO_RAD_S
from service.core.streaming import Emitted, Samples

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
_SAMPLE_FIELDS = frozenset({"t_ns", "gyro", "accel"})


def dumps(obj) -> str:
    """A frame's JSON text, compact."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)  # NaN is not JSON: fail loudly instead


# ----------------------------------------------------------------------------------------------
# Frame parsing (pure; raises FrameError)
# ----------------------------------------------------------------------------------------------


def _short(x: float) -> str:
    """A number for an error message: huge JSON integers (which no float can hold) by their length."""
    if isinstance(x, int) and abs(x) >= 10**16:
        return f"an integer of {len(str(abs(x)))} digits"
    return f"{x:g}"


def _vector3(v, where: str, field: str, unit: str, index: int | None, tail: str, max_abs: float) -> list[float]:
    if not isinstance(v, list) or len(v) != 3:
        got = f"{len(v)} elements" if isinstance(v, list) else f"a {type(v).__name__}"
        raise FrameError(
            ErrorCode.BAD_SAMPLE, f"{where}{field}: expected 3 numbers [x, y, z] in {unit}, got {got}{tail}",
            sample_index=index, field=field,
        )
    for j, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{field}[{j}]: {x!r} is not a number{tail}", sample_index=index, field=field
            )
        if not (isinstance(x, int) or math.isfinite(x)):  # ints are finite (and may be too big for a float)
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{field}[{j}]: {x!r} is not finite{tail}", sample_index=index, field=field
            )
        if abs(x) > max_abs:
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{field}[{j}]: {_short(x)} is outside ±{max_abs:g} {unit} (no IMU measures "
                f"that; check the units){tail}", sample_index=index, field=field,
            )
    return v


def parse_frame(
    text: str, *, max_samples: int, last_t_ns: int | None, needs_accel: bool, method: str
) -> tuple[str, Samples | None]:
    """Parse one client frame → ("sample" | "batch", Samples) or ("flush", None).

    Checks everything before anything is applied: JSON, shape, finiteness, magnitude (|gyro| ≤
    `MAX_ABS_GYRO_RAD_S`, |accel| ≤ `MAX_ABS_ACCEL_M_S2`), t_ns strictly after
    `last_t_ns` and increasing within a batch, accel present when `needs_accel`.
    """
    # only a batch frame can take the fast path: a sample or a flush frame is not parsed twice
    fast = _parse_batch_fast(text, max_samples, last_t_ns, needs_accel) if '"samples"' in text else None
    if fast is not None:
        return "batch", fast
    kind, items = _frame_items(_json(text), max_samples)
    if kind == "flush":
        return "flush", None
    return kind, _checked_samples(items, kind, last_t_ns, needs_accel, method)


def _json(text: str):
    """The frame's JSON value, by the standard library (whose errors say where)."""
    try:
        return json.loads(text)
    except RecursionError:
        raise FrameError(ErrorCode.BAD_JSON, "the frame is nested too deeply to parse") from None
    except ValueError as exc:
        msg = getattr(exc, "msg", str(exc))
        where = f" at line {exc.lineno} column {exc.colno}" if hasattr(exc, "lineno") else ""
        raise FrameError(ErrorCode.BAD_JSON, f"the frame is not valid JSON: {msg}{where}") from None


def _frame_items(obj, max_samples: int) -> tuple[str, list | None]:
    """A frame's kind and its samples, unchecked: ("batch" | "sample", the sample objects) or ("flush", None)."""
    if not isinstance(obj, dict):
        raise FrameError(
            ErrorCode.BAD_MESSAGE,
            f"expected a JSON object (a sample, {{\"samples\": [...]}} or {{\"flush\": true}}), got a {type(obj).__name__}",
        )
    if "flush" in obj:
        if len(obj) != 1 or obj["flush"] is not True:
            raise FrameError(ErrorCode.BAD_MESSAGE, 'a flush frame is exactly {"flush": true}', field="flush")
        return "flush", None
    if "samples" in obj:
        extra = sorted(set(obj) - {"samples"})
        if extra:
            raise FrameError(ErrorCode.BAD_MESSAGE, f"unknown field(s) {extra} next to 'samples'", field=extra[0])
        items = obj["samples"]
        if not isinstance(items, list):
            raise FrameError(
                ErrorCode.BAD_MESSAGE, f"'samples' must be a list of samples, got a {type(items).__name__}", field="samples"
            )
        if len(items) > max_samples:
            raise FrameError(
                ErrorCode.TOO_MANY_SAMPLES,
                f"{len(items)} samples in one frame, over the limit of {max_samples} (ORINET_MAX_SAMPLES_PER_FRAME); "
                "the batch was rejected whole, none of its samples was applied; split it",
                field="samples",
            )
        return "batch", items
    if "t_ns" in obj or "gyro" in obj:
        return "sample", [obj]
    raise FrameError(
        ErrorCode.BAD_MESSAGE,
        f"unknown frame with field(s) {sorted(obj)}; send a sample {{t_ns, gyro, accel?}}, "
        '{"samples": [...]} or {"flush": true}',
    )


def _checked_samples(items: list, kind: str, last_t_ns: int | None, needs_accel: bool, method: str) -> Samples:
    """The samples of a frame of kind `kind` ("batch" | "sample"), checked one by one; the first fault raises,
    naming the sample (in a batch) and the field."""
    if kind == "batch":
        tail = "; the batch was rejected whole, none of its samples was applied"
    else:
        tail = "; the sample was not applied"
    n = len(items)
    t = np.empty(n, dtype=np.int64)
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    have_accel = True
    prev = last_t_ns
    for i, s in enumerate(items):
        index = i if kind == "batch" else None
        where = f"samples[{i}]." if kind == "batch" else ""
        if not isinstance(s, dict):
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"samples[{i}]: expected an object {{t_ns, gyro, accel?}}, got a "
                f"{type(s).__name__}{tail}", sample_index=index,
            )
        unknown = sorted(set(s) - _SAMPLE_FIELDS)
        if unknown:
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{unknown[0]}: unknown field (a sample has t_ns, gyro, accel){tail}",
                sample_index=index, field=unknown[0],
            )
        for req in ("t_ns", "gyro"):
            if req not in s:
                raise FrameError(
                    ErrorCode.BAD_SAMPLE, f"{where}{req}: missing{tail}", sample_index=index, field=req
                )
        ti = s["t_ns"]
        if isinstance(ti, bool) or not isinstance(ti, int):
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}t_ns: {ti!r} is not an integer number of nanoseconds{tail}",
                sample_index=index, field="t_ns",
            )
        if not INT64_MIN <= ti <= INT64_MAX:
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}t_ns: {ti} is outside the int64 range{tail}", sample_index=index, field="t_ns"
            )
        if prev is not None and ti <= prev:
            which = "the previous sample's" if (kind == "batch" and i > 0) else "the last accepted sample's"
            raise FrameError(
                ErrorCode.NON_INCREASING_T_NS,
                f"{where}t_ns: {ti} is not after {which} t_ns {prev}; t_ns must increase strictly{tail}",
                sample_index=index, field="t_ns",
            )
        prev = ti
        t[i] = ti
        g[i] = _vector3(s["gyro"], where, "gyro", "rad/s", index, tail, MAX_ABS_GYRO_RAD_S)
        acc = s.get("accel")
        if acc is None:
            if needs_accel:
                raise FrameError(
                    ErrorCode.MISSING_ACCEL,
                    f"{where}accel: method {method!r} needs accel [x, y, z] in m/s² in every sample{tail}",
                    sample_index=index, field="accel",
                )
            have_accel = False
        else:
            a[i] = _vector3(acc, where, "accel", "m/s²", index, tail, MAX_ABS_ACCEL_M_S2)
    accel = a if (needs_accel and have_accel) else None
    return Samples(t, g, accel)


_NUMBER_TYPES = frozenset({int, float})


def _parse_batch_fast(text: str, max_samples: int, last_t_ns: int | None, needs_accel: bool) -> Samples | None:
    """The samples of a well-formed batch frame `{"samples": [...]}`, parsed by orjson and checked in one
    pass over plain lists, or None: then `parse_frame` parses the text again with the standard library and
    runs the sample-by-sample checks, which name what is wrong. So this accepts exactly what those checks
    accept and gives the same arrays (orjson parses every float to the same double as `json`; where the two
    differ, as for integers beyond 64 bits, which orjson reads as floats, this path gives up)."""
    try:
        obj = orjson.loads(text)
    except orjson.JSONDecodeError:
        return None
    if type(obj) is not dict or len(obj) != 1:
        return None
    items = obj.get("samples")
    if type(items) is not list or not 0 < len(items) <= max_samples:
        return None
    try:
        ts = [s["t_ns"] for s in items]
        gs = [s["gyro"] for s in items]
        accs = [s.get("accel") for s in items]
    except (KeyError, TypeError, AttributeError):  # not an object, or a field missing
        return None
    n_acc = len(accs) - accs.count(None)
    # objects only, and no field but these: each has t_ns and gyro (read above), and accel where it is not None
    if set(map(type, items)) != _DICT_ONLY or sum(map(len, items)) != 2 * len(items) + n_acc:
        return None
    if set(map(type, ts)) != _INT_ONLY or ts[0] < INT64_MIN or ts[-1] > INT64_MAX:
        return None
    if last_t_ns is not None and ts[0] <= last_t_ns:
        return None
    prev = ts[0]
    for ti in ts[1:]:  # strictly increasing (so ts[0] and ts[-1] bound them all)
        if ti <= prev:
            return None
        prev = ti
    g = _vectors_fast(gs, MAX_ABS_GYRO_RAD_S)
    if g is None:
        return None
    if n_acc == 0:
        return None if needs_accel else Samples(np.array(ts, dtype=np.int64), g, None)
    if n_acc != len(accs):
        return None
    a = _vectors_fast(accs, MAX_ABS_ACCEL_M_S2)
    if a is None:
        return None
    return Samples(np.array(ts, dtype=np.int64), g, a if needs_accel else None)


def _vectors_fast(vs: list, max_abs: float) -> np.ndarray | None:
    """(n, 3) float64 from n lists of 3 plain numbers, finite and within ±max_abs; None if any is not."""
    if set(map(type, vs)) != _LIST_ONLY or set(map(len, vs)) != _THREE:
        return None
    flat = list(chain.from_iterable(vs))
    if not set(map(type, flat)) <= _NUMBER_TYPES:  # bool, str, None, … → the checks name it
        return None
    lo = -max_abs
    for x in flat:  # False for NaN and ±inf too
        if not lo <= x <= max_abs:
            return None
    return np.array(flat, dtype=np.float64).reshape(-1, 3)


_LIST_ONLY = {list}
_THREE = {3}
_INT_ONLY = {int}
_DICT_ONLY = {dict}


# ----------------------------------------------------------------------------------------------
# Reply frames
# ----------------------------------------------------------------------------------------------


def _batch_reply(emitted: Emitted) -> str:
    """`{"quaternions": [{"t_ns", "q"}, ...]}` by orjson: the same numbers as `dumps` of `_quat_items` (every
    float written in a shortest form that reads back to the same double; the text may differ, e.g. `1e-5`
    for `1e-05`), in a tenth of the time. NaN raises as in `dumps` (orjson would write null)."""
    q = emitted.quat_wxyz
    if not np.isfinite(q).all():
        raise ValueError("Out of range float values are not JSON compliant")
    items = [{"t_ns": t, "q": v} for t, v in zip(emitted.t_ns.tolist(), q.tolist(), strict=True)]
    return orjson.dumps({"quaternions": items}).decode()


def _quat_items(emitted: Emitted) -> list[dict]:
    ts = emitted.t_ns.tolist()
    qs = emitted.quat_wxyz.tolist()
    return [{"t_ns": t, "q": q} for t, q in zip(ts, qs, strict=True)]


def reply_frames(what: str, emitted: Emitted, warnings: list[str]) -> tuple[list[str], list[str]]:
    """The reply frames to an applied frame of kind `what` ("sample", "batch" or "flush") that emitted
    `emitted` (on the client's t_ns axis), carrying `warnings` (each sent once, with the next reply frame:
    a batch reply, or the first quaternion frame of a sample); and the warnings still waiting (a sample
    frame that emitted nothing carries none)."""
    if what == "batch" and not warnings:
        return [_batch_reply(emitted)], warnings
    items = _quat_items(emitted)
    if what == "sample":
        if items and warnings:
            items[0]["warnings"], warnings = warnings, []
        return [dumps(it) for it in items], warnings
    reply: dict = {"quaternions": items}
    if warnings:
        reply["warnings"], warnings = warnings, []
    return [dumps(reply)], warnings
