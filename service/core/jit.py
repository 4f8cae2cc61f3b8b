"""Functions compiled by numba on first use, once per process.

`Lazy(fn, **options)` holds a plain-Python loop; `get()` imports numba the first time it is called (a
process that never runs the loop never loads it), compiles `fn` with `njit(cache=True, **options)` (the
machine code kept in `__pycache__`, or where `NUMBA_CACHE_DIR` points, for the next process) and returns
the same dispatcher from then on. Two threads asking at once compile it once. `deps` are other `Lazy`
loops `fn` calls by their module-level name: numba resolves a global when it compiles, so each is compiled
first and put in place under that name in `fn`'s module.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any


class Lazy:
    def __init__(self, fn: Callable[..., Any], deps: Sequence[Lazy] = (), **options: Any):
        self.fn, self.deps, self.options = fn, tuple(deps), options
        self._compiled: Callable[..., Any] | None = None
        self._lock = threading.Lock()

    def get(self) -> Callable[..., Any]:
        """The compiled function (compiled, or loaded from numba's cache, on the first call)."""
        if self._compiled is None:
            with self._lock:
                if self._compiled is None:
                    module = vars(sys.modules[self.fn.__module__])
                    for dep in self.deps:
                        module[dep.fn.__name__] = dep.get()
                    import numba

                    self._compiled = numba.njit(cache=True, **self.options)(self.fn)
        return self._compiled
