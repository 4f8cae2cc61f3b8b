"""service.core.jit.Lazy: compiled once on first use, whoever asks; the loops it calls compiled first."""

import threading

import numba

from service.core import jit


def _double(x):
    return 2 * x


def _quadruple(x):
    return _double(_double(x))


def test_threads_asking_at_once_get_one_compiled_loop_with_its_callee_compiled_in_place():
    original = _double
    lazy = jit.Lazy(_quadruple, deps=(jit.Lazy(_double),))
    got, start = [], threading.Barrier(4)

    def ask():
        start.wait()
        got.append(lazy.get())

    threads = [threading.Thread(target=ask) for _ in range(4)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(got) == 4 and all(f is got[0] for f in got)
        assert isinstance(got[0], numba.core.registry.CPUDispatcher)
        assert isinstance(globals()["_double"], numba.core.registry.CPUDispatcher)  # numba resolved it compiled
        assert got[0](3) == 12 and got[0](2.5) == 10.0
        assert lazy.get() is got[0]
    finally:
        globals()["_double"] = original
