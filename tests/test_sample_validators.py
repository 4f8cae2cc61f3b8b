"""The four checks of one IMU sample agree: the WebSocket frame parser (`ws_codec.parse_frame`) with its
fast batch path (`_parse_batch_fast`) and without it (the sample-by-sample checks), the calibration
upload's JSON body (`schemas.CalibrationSample`, as `routes.calibration.read_upload` uses it), and the
streamers' own check (`streaming.validate_samples`, on the arrays a Python caller would build).

Hypothesis builds batches of valid samples and breaks them with one fault or several (a missing field, a
wrong type, a wrong length, a non-finite value, a non-increasing t_ns, a bool for a number, a huge
integer, a magnitude no IMU measures, …). What must hold:

- the parser with and without its fast path: always the same, to the error message and the last bit;
- the other entry points: the same accept/reject decision; for accepted input the same arrays; for input
  with one fault, an error that names the same field and sample (where the entry point names one).

Where they differ, by design or by a bug, the difference is listed in `KNOWN` (by fault kind) and skipped
by the property test; the `test_each_known_difference_is_still_there_*` tests
keep that list true, so a fix shows; the int64 wrap-around of t_ns differences and lists no float
array holds are refused by every entry point (tests below).
"""

from __future__ import annotations

import asyncio
import json
import math
import re
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import pairwise
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi.exceptions import RequestValidationError
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from service.api.errors import FrameError
from service.api.routes.calibration import read_upload
from service.api.runtime import ws_codec
from service.api.schemas import MAX_ABS_ACCEL_M_S2, MAX_ABS_GYRO_RAD_S
from service.core.streaming import Samples, validate_samples
from service.errors import CalibrationError, DataFormatError, OriNetError, SessionError

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
MAX_SAMPLES = 1000
MAX_ABS = {"gyro": MAX_ABS_GYRO_RAD_S, "accel": MAX_ABS_ACCEL_M_S2}
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------------
# The entry points, each called as its callers call it; each gives an Outcome
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Outcome:
    """Accepted (t, gyro, accel arrays) or rejected (the error, and the sample index and field it names:
    None where that entry point names none)."""

    arrays: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
    error: BaseException | None = None
    index: int | None = None
    field: str | None = None

    @property
    def accepted(self) -> bool:
        return self.error is None


@contextmanager
def _without_fast_path():
    saved = ws_codec._parse_batch_fast
    ws_codec._parse_batch_fast = lambda *a: None
    try:
        yield
    finally:
        ws_codec._parse_batch_fast = saved


def wire(text: str, last_t_ns: int | None, needs_accel: bool, fast: bool = True) -> Outcome:
    """`parse_frame`, as the connection calls it; `fast=False`: the sample-by-sample checks alone."""
    try:
        if fast:
            kind, s = ws_codec.parse_frame(text, max_samples=MAX_SAMPLES, last_t_ns=last_t_ns,
                                           needs_accel=needs_accel, method="m")
        else:
            with _without_fast_path():
                kind, s = ws_codec.parse_frame(text, max_samples=MAX_SAMPLES, last_t_ns=last_t_ns,
                                               needs_accel=needs_accel, method="m")
    except FrameError as exc:
        return Outcome(error=exc, index=exc.sample_index, field=exc.field)
    assert kind in ("batch", "sample")
    return Outcome(arrays=(s.t_ns, s.gyro_rad_s, s.accel_m_s2))


class _Request:
    """What `read_upload` reads of a JSON upload's request."""

    def __init__(self, body: bytes):
        self.headers = {"content-type": "application/json"}
        self._body = body
        settings_ = SimpleNamespace(calibration_max_seconds=math.inf)  # the span is not a sample's check
        self.app = SimpleNamespace(state=SimpleNamespace(ctx=SimpleNamespace(settings=settings_)))

    async def body(self) -> bytes:
        return self._body


_SAMPLES_AT = re.compile(r"samples\[(\d+)\]\.(\w+)")


def calibration(text: str, needs_accel: bool) -> Outcome:
    """The calibration upload's JSON body (`CalibrationRequest` of `CalibrationSample`s, then the route's
    own checks), through `routes.calibration.read_upload`."""
    session = SimpleNamespace(needs_accel=needs_accel, initial_quaternion=np.array([1.0, 0, 0, 0]),
                              method=SimpleNamespace(name="m"))
    try:
        seg = asyncio.run(read_upload(_Request(text.encode()), session))
    except RequestValidationError as exc:
        loc = exc.errors()[0]["loc"]  # ("samples", i, field, element?) | ("samples", i)
        assert loc[0] == "samples", loc
        return Outcome(error=exc, index=loc[1] if len(loc) > 1 else None, field=loc[2] if len(loc) > 2 else None)
    except DataFormatError as exc:
        m = _SAMPLES_AT.search(str(exc))
        if m:  # "samples[k].t_ns … is not after samples[k-1].t_ns …"
            return Outcome(error=exc, index=int(m.group(1)), field=m.group(2))
        assert "either every sample has accel or none does" in str(exc), exc
        return Outcome(error=exc, field="accel")
    except CalibrationError as exc:
        assert "needs accel" in str(exc), exc
        return Outcome(error=exc, field="accel")
    return Outcome(arrays=(seg.t_ns, seg.gyro_rad_s, seg.accel_m_s2 if needs_accel else None))


def _plain_number(x) -> bool:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        float(x)
    except OverflowError:  # an int no float holds
        return False
    return True


def _array(vs: list, k: int) -> np.ndarray | None:
    """The (k, m) float array a caller would build from k lists of m plain numbers, or None (none can)."""
    if not all(isinstance(v, list) and all(_plain_number(x) for x in v) for v in vs) or len({len(v) for v in vs}) > 1:
        return None
    return np.array(vs, dtype=float).reshape(k, -1)


def streamer_arrays(samples: list, needs_accel: bool) -> Samples | None:
    """`Samples` of numpy arrays as a Python caller builds them from these samples, or None where no array
    can hold them (a sample that is not an object, a field missing or unknown, a t_ns that is not an int64,
    a value that is not a plain number, ragged lists): those faults are the array types' to refuse."""
    if not all(isinstance(s, dict) and {"t_ns", "gyro"} <= set(s) <= {"t_ns", "gyro", "accel"} for s in samples):
        return None
    ts = [s["t_ns"] for s in samples]
    if not all(type(t) is int and INT64_MIN <= t <= INT64_MAX for t in ts):
        return None
    k = len(samples)
    g = _array([s["gyro"] for s in samples], k)
    if g is None:
        return None
    accs = [s.get("accel") for s in samples]
    if not needs_accel or all(a is None for a in accs):
        a = None  # validate_samples reads accel only when the method needs it
    else:
        a = _array(accs, k) if all(a is not None for a in accs) else None
        if a is None:
            return None
    return Samples(np.array(ts, dtype=np.int64), g, a)


_AT_T_NS = re.compile(r"^(gyro|accel) sample at t_ns=(-?\d+) is (?:not finite$|\[.*\] \S+, outside ±)")
_NOT_INCREASING = re.compile(r"^t_ns must increase strictly: (-?\d+) after (-?\d+)$")


def streamer(samples: list, last_t_ns: int | None, needs_accel: bool) -> Outcome | None:
    """`validate_samples`, as a streamer's push calls it, on `streamer_arrays` (None: not representable)."""
    arrays = streamer_arrays(samples, needs_accel)
    if arrays is None:
        return None
    try:
        t, g, a = validate_samples(arrays, last_t_ns, needs_accel)
    except SessionError as exc:
        msg, ts = str(exc), arrays.t_ns.tolist()
        if m := _AT_T_NS.match(msg):
            return Outcome(error=exc, index=ts.index(int(m.group(2))), field=m.group(1))
        if m := _NOT_INCREASING.match(msg):
            i = next(i for i in range(1, len(ts)) if ts[i] <= ts[i - 1])
            assert (ts[i], ts[i - 1]) == (int(m.group(1)), int(m.group(2))), msg
            return Outcome(error=exc, index=i, field="t_ns")
        if msg.startswith(f"t_ns {ts[0]} is not after the previous sample's"):
            return Outcome(error=exc, index=0, field="t_ns")
        if msg.startswith(("gyro_rad_s must have shape", "accel_m_s2 must have shape")):
            return Outcome(error=exc, field=msg.split("_")[0])  # the whole array: no sample named
        assert "needs the accelerometer" in msg, msg
        return Outcome(error=exc, field="accel")
    return Outcome(arrays=(t, g, a))


# ---------------------------------------------------------------------------------------------
# Samples and faults
# ---------------------------------------------------------------------------------------------


def _elements(max_abs: float):
    return st.one_of(st.floats(-max_abs, max_abs, allow_nan=False), st.integers(-int(max_abs), int(max_abs)),
                     st.sampled_from([max_abs, -max_abs, 0.0, -0.0, 5e-324]))


@st.composite
def valid_batches(draw, max_n: int = 6):
    """(samples, needs_accel): 1…max_n valid samples, t_ns strictly increasing within int64 (boundaries too)."""
    n = draw(st.integers(1, max_n))
    steps = draw(st.lists(st.integers(1, 10**10), min_size=n - 1, max_size=n - 1))
    span = sum(steps)
    t0 = draw(st.one_of(st.integers(INT64_MIN, INT64_MAX - span), st.just(INT64_MIN), st.just(INT64_MAX - span),
                        st.integers(10**15, 2 * 10**18)))
    ts = [t0]
    for d in steps:
        ts.append(ts[-1] + d)
    needs_accel = draw(st.booleans())
    with_accel = needs_accel or draw(st.booleans())
    samples = []
    for t in ts:
        s = {"t_ns": t, "gyro": draw(st.lists(_elements(MAX_ABS_GYRO_RAD_S), min_size=3, max_size=3))}
        if with_accel:
            s["accel"] = draw(st.lists(_elements(MAX_ABS_ACCEL_M_S2), min_size=3, max_size=3))
        elif draw(st.integers(0, 5)) == 0:
            s["accel"] = None  # as good as absent, everywhere
        samples.append(s)
    return samples, needs_accel


# Each fault: what it does to sample i (a dict) of a list of samples, drawing what it needs; returns (kind,
# field), or None where it made no fault after all.
def _vector_field(draw, s: dict) -> str:
    return draw(st.sampled_from(["gyro", "accel"] if isinstance(s.get("accel"), list) else ["gyro"]))


def _missing(draw, samples, i):
    field = draw(st.sampled_from(["t_ns", "gyro", "accel"] if isinstance(samples[i].get("accel"), list)
                                 else ["t_ns", "gyro"]))
    del samples[i][field]
    return "missing", field


def _unknown_field(draw, samples, i):
    field = draw(st.sampled_from(["x", "gyro_rad_s", "T_ns", ""]))
    samples[i][field] = draw(st.sampled_from([1, None, [0, 0, 0]]))
    return "unknown_field", field


def _not_object(draw, samples, i):
    samples[i] = draw(st.sampled_from([[samples[i]["t_ns"], samples[i]["gyro"]], "sample", 5, None, True]))
    return "not_object", None


def _wrong_type(draw, samples, i):
    s = samples[i]
    if draw(st.booleans()):
        s["t_ns"] = draw(st.sampled_from(["abc", None, [1], {}, 0.5, -1.5, 1e300, "1.5"]))
        return "wrong_type", "t_ns"
    field = _vector_field(draw, s)
    if draw(st.booleans()):
        s[field] = draw(st.sampled_from(["abc", None, {"x": 1}, 1.0, 0, [[0, 0, 0]]]))
        if field == "accel" and s[field] is None:  # an accel of null is an accel not given, on every entry point
            return "missing", field
    else:
        s[field][draw(st.integers(0, 2))] = draw(st.sampled_from(["abc", None, [], {}, [0.0], "nan"]))
    return "wrong_type", field


def _lax(draw, samples, i):
    """What pydantic's lax mode coerces: an integral float or a numeric string for an int, a numeric string
    for a float, a bool for either."""
    s = samples[i]
    if draw(st.booleans()):
        t = s["t_ns"]
        s["t_ns"] = draw(st.sampled_from([float(t), str(t), True, False]))
        return ("lax_bool" if isinstance(s["t_ns"], bool) else "lax_number"), "t_ns"
    field = _vector_field(draw, s)
    j = draw(st.integers(0, 2))
    s[field][j] = draw(st.sampled_from([True, False, str(s[field][j]), "0.5", "1e2"]))
    return ("lax_bool" if isinstance(s[field][j], bool) else "lax_number"), field


def _wrong_length(draw, samples, i):
    s = samples[i]
    field = _vector_field(draw, s)
    s[field] = (s[field] * 2)[: draw(st.sampled_from([0, 1, 2, 4, 5]))]
    return "wrong_length", field


def _non_finite(draw, samples, i):
    s = samples[i]
    field = _vector_field(draw, s)
    s[field][draw(st.integers(0, 2))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    return "non_finite", field


def _t_ns(samples, i) -> int | None:
    """Sample i's t_ns where it is an int64."""
    s = samples[i] if 0 <= i < len(samples) else None
    t = s.get("t_ns") if isinstance(s, dict) else None
    return t if type(t) is int and INT64_MIN <= t <= INT64_MAX else None


def _non_increasing(draw, samples, i):
    prev = _t_ns(samples, i - 1) if i > 0 else None
    if prev is None:
        return None  # the first sample's check is against last_t_ns (`stale`)
    samples[i]["t_ns"] = draw(st.sampled_from([prev, prev - 1, max(INT64_MIN, prev - 10**9), INT64_MIN]))
    return "non_increasing", "t_ns"  # (lower than before: the next sample still comes after it)


def _huge_int(draw, samples, i):
    s = samples[i]
    if draw(st.booleans()):
        s["t_ns"] = draw(st.sampled_from([2**63, -(2**63) - 1, 2**64, 2**70, -(10**30), 10**400]))
        return "huge_int", "t_ns"
    field = _vector_field(draw, s)
    x = draw(st.sampled_from([10**30, -(2**64), 10**400, -(10**400)]))
    s[field][draw(st.integers(0, 2))] = x
    return ("huge_int" if abs(x) > 10**308 else "magnitude"), field  # past any float, or one too big for an IMU


def _magnitude(draw, samples, i):
    s = samples[i]
    field = _vector_field(draw, s)
    m = MAX_ABS[field]
    s[field][draw(st.integers(0, 2))] = draw(st.sampled_from([math.nextafter(m, math.inf), -m * 1.5, int(m) + 1,
                                                              1e300]))
    return "magnitude", field


FAULTS = [_missing, _unknown_field, _not_object, _wrong_type, _lax, _wrong_length, _non_finite, _non_increasing,
          _huge_int, _magnitude]


@st.composite
def frames(draw):
    """(samples, needs_accel, last_t_ns, faults): a valid batch with 0, 1 or a few faults applied, at most one
    per sample, as (kind, sample index, field); last_t_ns None, before the first t_ns, or not (`stale`)."""
    samples, needs_accel = draw(valid_batches())
    faults = []
    n_faults = min(len(samples), draw(st.sampled_from([1, 1, 1, 0, 2, 3])))  # mostly one: it is named
    for i in draw(st.lists(st.integers(0, len(samples) - 1), min_size=n_faults, max_size=n_faults, unique=True)):
        made = draw(st.sampled_from(FAULTS))(draw, samples, i)
        if made is not None:
            faults.append((made[0], i, made[1]))
    last = None
    first = _t_ns(samples, 0)
    if first is not None and first > INT64_MIN and draw(st.booleans()):
        if draw(st.booleans()):
            last = draw(st.integers(INT64_MIN, first - 1))
        else:
            last = draw(st.integers(first, INT64_MAX))
            faults.append(("stale", 0, "t_ns"))
    return samples, needs_accel, last, faults


# What an entry point does differently from the wire: faults of these kinds are not compared for it (and
# `test_each_known_difference_is_still_there` keeps this true).
KNOWN = {
    "calibration": {
        # A calibration segment has accel on every sample or on none ("either every sample has accel or none
        # does"), even for a method that does not read it; the wire takes samples without accel then (and
        # drops accel). With a method that needs accel both refuse, and the upload names no sample.
        "missing accel",
    },
    "streamer": {
        # validate_samples reads accel only when the method needs it: a bad accel passes then (it is dropped).
        "any accel, not needed",
    },
}


def _wraps(samples: list) -> bool:
    """Whether two neighbouring t_ns are 2**63 or more apart: their int64 difference wraps around."""
    ts = [_t_ns(samples, i) for i in range(len(samples))]
    return any(a is not None and b is not None and not INT64_MIN <= b - a <= INT64_MAX for a, b in pairwise(ts))


def _known(entry: str, samples: list, faults: list, needs_accel: bool) -> bool:
    """Whether this input has a fault of KNOWN[entry]."""
    known = KNOWN[entry]
    if "int64 wrap" in known and _wraps(samples):
        return True
    for kind, _, field in faults:
        if kind in known or (kind == "missing" and field == "accel" and "missing accel" in known):
            return True
        if field == "accel" and not needs_accel and "any accel, not needed" in known:
            return True
    return False


# ---------------------------------------------------------------------------------------------
# Comparisons
# ---------------------------------------------------------------------------------------------


def _same_arrays(a: Outcome, b: Outcome, needs_accel: bool) -> None:
    (ta, ga, aa), (tb, gb, ab) = a.arrays, b.arrays
    assert ta.dtype == tb.dtype == np.int64 and ta.tolist() == tb.tolist()
    assert ga.dtype == gb.dtype == np.float64 and ga.shape == gb.shape and ga.tobytes() == gb.tobytes()  # to the bit
    if needs_accel:
        assert aa is not None and ab is not None and aa.dtype == ab.dtype and aa.tobytes() == ab.tobytes()
    else:
        assert aa is None and ab is None


def _same_place(ref: Outcome, other: Outcome) -> None:
    """One fault: the other entry point names the field and the sample the wire names (where it names any)."""
    if other.field is not None:
        assert other.field == ref.field, (ref.error, other.error)
    if other.index is not None:
        assert other.index == ref.index, (ref.error, other.error)


def _same(ref: Outcome, other: Outcome, needs_accel: bool, one_fault: bool) -> None:
    assert ref.accepted == other.accepted, (ref.error, other.error)
    if ref.accepted:
        _same_arrays(ref, other, needs_accel)
    elif one_fault:
        _same_place(ref, other)


@SETTINGS
@given(frames())
def test_the_four_sample_checks_agree(case):
    samples, needs_accel, last, faults = case
    text = json.dumps({"samples": samples})  # NaN, Infinity as the standard library writes them
    ref = wire(text, last, needs_accel, fast=False)
    for kind, _, _ in faults:  # (pytest --hypothesis-show-statistics)
        event(f"fault {kind}" + (" (alone)" if len(faults) == 1 else ""))

    # the fast path gives what the checks give, to the message and the bit
    fast = wire(text, last, needs_accel)
    assert fast.accepted == ref.accepted
    if ref.accepted:
        _same_arrays(ref, fast, needs_accel)
    else:
        assert (type(fast.error), str(fast.error), fast.error.error_code, fast.index, fast.field) == (
            type(ref.error), str(ref.error), ref.error.error_code, ref.index, ref.field)
    direct = ws_codec._parse_batch_fast(text, MAX_SAMPLES, last, needs_accel)
    if direct is not None:
        assert ref.accepted
        _same_arrays(ref, Outcome(arrays=(direct.t_ns, direct.gyro_rad_s, direct.accel_m_s2)), needs_accel)

    # the faults made: a valid batch is accepted; one fault is refused (a missing accel only where it is
    # needed), naming the broken sample
    one_fault = len(faults) == 1
    if not faults:
        assert ref.accepted, ref.error
    elif one_fault:
        kind, i, field = faults[0]
        assert ref.accepted == (kind == "missing" and field == "accel" and not needs_accel), (faults, ref.error)
        if not ref.accepted:
            assert (ref.index, ref.field) == (i, field), (faults, ref.error)

    # a single sample as its own frame: the same checks, the frame is the sample
    if len(samples) == 1 and isinstance(samples[0], dict) and ("t_ns" in samples[0] or "gyro" in samples[0]):
        alone = wire(json.dumps(samples[0]), last, needs_accel)
        assert alone.accepted == ref.accepted and alone.index is None
        if ref.accepted:
            _same_arrays(ref, alone, needs_accel)
        else:
            assert (alone.field, type(alone.error)) == (ref.field, type(ref.error))

    # the calibration upload: no last_t_ns, and a segment of two samples or more
    if last is None and len(samples) >= 2 and not _known("calibration", samples, faults, needs_accel):
        _same(ref, calibration(text, needs_accel), needs_accel, one_fault)
        event("compared: calibration upload, " + ("accepted" if ref.accepted else "refused"))

    # the streamers' check, where arrays can hold the samples
    if not _known("streamer", samples, faults, needs_accel):
        got = streamer(samples, last, needs_accel)
        if got is not None:
            _same(ref, got, needs_accel, one_fault)
            event("compared: validate_samples, " + ("accepted" if ref.accepted else "refused"))


# ---------------------------------------------------------------------------------------------
# The known differences, one example each: still there (else remove it from KNOWN)
# ---------------------------------------------------------------------------------------------


def _batch(*extra: dict, accel: bool = False) -> list[dict]:
    base = [{"t_ns": 10, "gyro": [0.1, 0.2, 0.3]}, {"t_ns": 20, "gyro": [0.1, 0.2, 0.3]}]
    if accel:
        for s in base:
            s["accel"] = [0.0, 0.0, 9.81]
    return base + list(extra)


@pytest.mark.parametrize("kind, sample", [
    ("lax_number", {"t_ns": 30.0, "gyro": [0, 0, 0]}),
    ("lax_number", {"t_ns": "30", "gyro": [0, 0, 0]}),
    ("lax_number", {"t_ns": 30, "gyro": ["0.5", 0, 0]}),
    ("lax_bool", {"t_ns": 30, "gyro": [True, 0, 0]}),
    ("lax_bool", {"t_ns": True, "gyro": [0, 0, 0]}),  # 1 ns: first, before the others
])
def test_a_number_in_a_string_or_a_bool_is_refused_by_the_wire_and_the_upload_alike(kind, sample):
    """The upload's schema is strict where the wire is: 30.0, "30" or true for t_ns and "0.5" or true for a
    gyro value are refused by both, naming the same field."""
    assert kind not in KNOWN["calibration"]
    samples = [sample, *_batch()] if sample["t_ns"] is True else _batch(sample)
    text = json.dumps({"samples": samples})
    got, up = wire(text, None, False), calibration(text, False)
    assert not got.accepted and not up.accepted and got.field == up.field


def test_each_known_difference_is_still_there_calibration_partial_accel():
    assert "missing accel" in KNOWN["calibration"]
    text = json.dumps({"samples": _batch({"t_ns": 30, "gyro": [0, 0, 0]}, accel=True)})
    assert wire(text, None, False).accepted
    got = calibration(text, False)
    assert not got.accepted and got.field == "accel", "fixed? remove it from KNOWN['calibration']"
    needed = calibration(text, True)
    assert not wire(text, None, True).accepted and not needed.accepted and needed.index is None


@pytest.mark.parametrize("field, value", [("gyro", 1e300), ("gyro", MAX_ABS_GYRO_RAD_S * 2), ("accel", 1e9),
                                          ("gyro", 10**30)])
def test_a_magnitude_no_imu_measures_is_refused_by_the_wire_and_the_streamer_alike(field, value):
    assert "magnitude" not in KNOWN["streamer"]
    samples = _batch(accel=True)
    samples[1][field][0] = value
    got, own = wire(json.dumps({"samples": samples}), None, True), streamer(samples, None, True)
    assert not got.accepted and not own.accepted and got.index == own.index == 1


def test_each_known_difference_is_still_there_streamer_ignores_accel_it_does_not_need():
    assert "any accel, not needed" in KNOWN["streamer"]
    samples = _batch(accel=True)
    samples[1]["accel"] = [math.nan, 0, 0]
    assert not wire(json.dumps({"samples": samples}), None, False).accepted
    assert streamer(samples, None, False).accepted
    assert not streamer(samples, None, True).accepted  # needed: checked


# back by 2**64 ns less 1 s: their int64 difference wraps around to +1 s (a segment's span passes its limit too)
_WRAPPING = [{"t_ns": INT64_MAX - 10, "gyro": [0, 0, 0]}, {"t_ns": INT64_MIN + 10**9 - 11, "gyro": [0, 0, 0]}]


def test_the_wire_refuses_t_ns_that_go_back_past_the_int64_wrap():
    assert _wraps(_WRAPPING)
    for fast in (True, False):
        got = wire(json.dumps({"samples": _WRAPPING}), None, False, fast=fast)
        assert (got.accepted, got.index, got.field) == (False, 1, "t_ns")


def test_calibration_refuses_t_ns_that_go_back_past_the_int64_wrap():
    text = json.dumps({"samples": _WRAPPING})
    got = calibration(text, False)
    assert (got.accepted, got.index, got.field) == (False, 1, "t_ns")


def test_validate_samples_refuses_t_ns_that_go_back_past_the_int64_wrap():
    got = streamer(_WRAPPING, None, False)
    assert (got.accepted, got.index, got.field) == (False, 1, "t_ns")


# ---------------------------------------------------------------------------------------------
# Outside what arrays can hold: validate_samples is handed lists by a Python caller
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gyro", [[[0, 0, 0], [0, 0]], [[0, 0, 10**400], [0, 0, 0]]])
def test_validate_samples_refuses_ragged_or_overflowing_lists_with_a_session_error(gyro):
    with pytest.raises(SessionError):
        validate_samples(Samples([10, 20], gyro, None), None, False)


def test_an_empty_batch_is_accepted_by_both_wire_paths_and_gives_empty_arrays():
    for fast in (True, False):
        got = wire('{"samples": []}', None, True, fast=fast)
        t, g, a = got.arrays
        assert (t.shape, g.shape, a.shape) == ((0,), (0, 3), (0, 3)) and t.dtype == np.int64


def test_outcome_errors_are_the_entry_points_own():
    """The adapters above see each entry point's own error types (not a crash of the adapter)."""
    bad = json.dumps({"samples": _batch({"t_ns": 30, "gyro": [0, math.nan, 0]})})
    for got in (wire(bad, None, False), wire(bad, None, False, fast=False), calibration(bad, False),
                streamer(json.loads(bad)["samples"], None, False)):
        assert isinstance(got.error, (OriNetError, RequestValidationError)) and got.field == "gyro" and got.index == 2
