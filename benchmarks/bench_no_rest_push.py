"""The cost of a session's push with nothing measured against one with a bias, for a model card.

A session of the default model created with no bias runs its card's `none` method (`core.no_rest`), one
created with a bias its own method. Times one push of 10 samples (a WebSocket frame of 10 at 200 Hz)
into each, in this process, `--pushes` times after `--warmup`; prints the median and p99 in µs.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_no_rest_push.py
    PYTHONPATH=. .venv/bin/python benchmarks/bench_no_rest_push.py --method orinet:learned-recipe --pushes 5000

A script, not a test.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from service.api.runtime.methods import MethodRegistry
from service.core.streaming import Samples

PERIOD_NS = 5_000_000


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="orinet", help="a model method (default: orinet, models/DEFAULT)")
    ap.add_argument("--samples", type=int, default=10, help="samples per push")
    ap.add_argument("--pushes", type=int, default=3000)
    ap.add_argument("--warmup", type=int, default=200)
    args = ap.parse_args(argv)
    reg = MethodRegistry()
    resolved = reg.resolve(args.method)
    card = reg.card_of(resolved.model_name)
    bias = reg.no_rest_bias(resolved)
    rng = np.random.default_rng(0)
    n = args.samples
    for label, unmeasured in (("nothing measured", True), ("with a bias", False)):
        st = reg.make_streamer(resolved, np.array([1.0, 0.0, 0.0, 0.0]), bias, None, nothing_measured=unmeasured)
        times = []
        for i in range(args.warmup + args.pushes):
            t = 10**9 + (i * n + np.arange(n, dtype=np.int64)) * PERIOD_NS
            s = Samples(t, rng.normal(0, 0.01, (n, 3)), np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.01, (n, 3)))
            t0 = time.perf_counter()
            st.push(s)
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
        running = getattr(st, "running_method", None) or (card.classical[0] if card and card.classical else args.method)
        print(f"{label:17s} ({running}): median {np.median(times) * 1e6:.1f} µs, p99 "
              f"{np.percentile(times, 99) * 1e6:.1f} µs per push of {n}")


if __name__ == "__main__":
    main()
