"""service.core.jit.Lazy: one dispatcher whoever asks, its options passed on, the loops it calls resolved by
numba as compiled functions."""

import threading
import time

import numba
import pytest

from service.core import jit


def _double(x):
    return 2 * x


def _quadruple(x):
    return _double(_double(x))


@pytest.fixture
def njit_calls(monkeypatch):
    """numba.njit counted, slowed (so that a missing lock would let a second thread in) and without the cache
    (so that numba really types `_quadruple` and the `_double` it calls)."""
    calls, real = [], numba.njit

    def counted(*args, **options):
        if args:  # numba's own use of njit while it compiles
            return real(*args, **options)

        def wrap(fn):
            if fn in (_double, _quadruple):
                calls.append((fn.__name__, dict(options)))
                time.sleep(0.05)
                options["cache"] = False
            return real(**options)(fn)

        return wrap

    monkeypatch.setattr(numba, "njit", counted)
    monkeypatch.setitem(globals(), "_double", _double)  # put back after the test
    return calls


def test_threads_asking_at_once_share_one_dispatcher_whose_callee_numba_compiled(njit_calls):
    lazy = jit.Lazy(_quadruple, deps=(jit.Lazy(_double, error_model="numpy"),), nogil=True)
    got, start = [], threading.Barrier(4)

    def ask():
        start.wait()
        got.append(lazy.get())

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
        assert not t.is_alive()
    assert len(got) == 4 and all(f is got[0] for f in got)
    assert njit_calls == [("_double", {"error_model": "numpy", "cache": True}),
                          ("_quadruple", {"nogil": True, "cache": True})]
    assert got[0](3) == 12 and got[0](2.5) == 10.0
    callee = globals()["_double"]
    assert isinstance(callee, numba.core.registry.CPUDispatcher) and callee.signatures  # typed as compiled
    assert lazy.get() is got[0]
