"""Loops compiled by numba on first use, once per process.

`Lazy(fn, **options)` holds a plain-Python loop. `get()` imports numba the first time it is called (a
process that never runs the loop never loads it) and wraps `fn` in one dispatcher, `njit(cache=True,
**options)`, under a lock, so threads asking at once share it; numba compiles the loop, or loads it from its
cache (`__pycache__`, or `NUMBA_CACHE_DIR`), on the dispatcher's first call for each set of argument types.
`deps` are other `Lazy` loops `fn` calls by name: numba resolves a global when it types `fn`, so each dep's
dispatcher is put first into `fn`'s globals under the dep's `__name__` (a dep gets its own options, not
`fn`'s).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any


class Lazy:
    def __init__(self, fn: Callable[..., Any], deps: Sequence[Lazy] = (), **options: Any):
        self.fn, self.deps, self.options = fn, tuple(deps), {**options, "cache": True}
        self._dispatcher: Callable[..., Any] | None = None
        self._lock = threading.Lock()

    def get(self) -> Callable[..., Any]:
        """The loop's numba dispatcher (made on the first call, with its deps in place)."""
        if self._dispatcher is None:
            with self._lock:
                if self._dispatcher is None:
                    for dep in self.deps:
                        self.fn.__globals__[dep.fn.__name__] = dep.get()
                    import numba

                    self._dispatcher = numba.njit(**self.options)(self.fn)
        return self._dispatcher
