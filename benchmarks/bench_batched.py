"""Per-sample cost of a model batched across many live sessions, and its offline samples/s.

    .venv/bin/python benchmarks/bench_batched.py --model tilt-recipe --sessions 100 --rounds 1000

Live: `--sessions` engine sessions of the model, each fed real EuRoC samples (V1_01_easy) one per round,
all advanced in one `Engine.step_batch` call per round (what the service's inference worker does across
sessions), on one thread (onnxruntime intra-op threads = 1). Cost = wall time / (sessions × rounds).
Offline: `service.workflows.model_runs.run_model_detailed` over one whole sequence (calibration excluded).
Also the same two figures for `madgwick-calibrated` and `vqf-calibrated` offline, from the catalogue.
A script, not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service import paths
from service.api.runtime.methods import MethodRegistry
from service.core import catalogue
from service.core.alignment import align_sequence
from service.core.engine import Engine
from service.core.models import load_model
from service.core.streaming import Samples
from service.formats.euroc import load_sequence
from service.workflows import model_runs

WARM_ROUNDS = 20


def _us_per_sample(aligned, rounds: int, sessions: int, push_round, frame: int = 1) -> float:
    """µs per sample of `push_round(samples)`, which gives `frame` real samples to each of `sessions`
    sessions; timed over `rounds` rounds after WARM_ROUNDS."""
    t0 = 0.0
    for r in range(WARM_ROUNDS + rounds):
        if r == WARM_ROUNDS:
            t0 = time.perf_counter()
        k = 1 + r * frame
        push_round(Samples(aligned.t_ns[k:k + frame], aligned.gyro_rad_s[k:k + frame], aligned.accel_m_s2[k:k + frame]))
    return (time.perf_counter() - t0) / (sessions * rounds * frame) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="tilt-recipe")
    ap.add_argument("--sessions", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--sequence", default="V1_01_easy")
    ap.add_argument("--frame", type=int, default=1, help="samples per session per round (a classical card only; "
                    "1: one sample per session per round, 10: the service's frames of 10)")
    a = ap.parse_args(argv)
    aligned = align_sequence(load_sequence(paths.euroc_root() / a.sequence))
    reg = MethodRegistry()
    if reg.classical_of(a.model) is not None:
        return _classical_card(a, reg, aligned)
    lm = load_model(a.model, intra_op_num_threads=1)
    eng = Engine(lm)
    sessions = [eng.open(aligned.quat_gt_wxyz[0], np.zeros(3)) for _ in range(a.sessions)]
    live_us = _us_per_sample(aligned, a.rounds, a.sessions, lambda s: eng.step_batch([(sess, s) for sess in sessions]))
    print(f"{a.model}: {live_us:.1f} µs per sample, {a.sessions} sessions batched, one thread "
          f"({a.rounds} rounds after {WARM_ROUNDS} warm-up)")
    run = model_runs.run_model_detailed(f"orinet:{a.model}", [aligned], 2.0, model=lm)
    print(f"{a.model}: offline {run.samples_per_s:,.0f} samples/s on {a.sequence} ({run.samples} samples, "
          f"engine {run.engine_seconds_wall:.2f} s)")
    gains = catalogue.load_tuned_gains()
    for m in ("madgwick-calibrated", "vqf-calibrated"):
        t1 = time.perf_counter()
        catalogue.run_offline(m, aligned, 2.0, catalogue.gains_for(catalogue.get(m), gains))
        dt = time.perf_counter() - t1
        print(f"{m}: offline {len(aligned) / dt:,.0f} samples/s on {a.sequence}")
    return 0


def _classical_card(a, reg: MethodRegistry, aligned) -> int:
    """A `classical` card (the learned filter, or a classical recipe winner): no graphs, so no batching
    to gain from; each session's streamer takes its sample in turn, as the service's worker pushes them."""
    resolved = reg.resolve(f"orinet:{a.model}")
    sessions = [reg.make_streamer(resolved, aligned.quat_gt_wxyz[0], np.zeros(3), None) for _ in range(a.sessions)]
    for st in sessions:
        if hasattr(st, "set_world_up"):  # a calibrated method (an uncalibrated one, e.g. `vqf`, takes no up)
            st.set_world_up(np.array([0.0, 0.0, 1.0]))
    live_us = _us_per_sample(aligned, a.rounds, a.sessions, lambda s: [st.push(s) for st in sessions], a.frame)
    method, _gains = reg.classical_of(a.model)
    print(f"{a.model} ({method} with the card's gains): {live_us:.1f} µs per sample, {a.sessions} sessions "
          f"{a.frame} sample(s) each per round, one thread ({a.rounds} rounds after {WARM_ROUNDS} warm-up)")
    run = model_runs.run_model_detailed(f"orinet:{a.model}", [aligned], 2.0)
    print(f"{a.model}: offline {run.samples_per_s:,.0f} samples/s on {a.sequence} ({run.samples} samples, "
          f"{run.engine_seconds_wall:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
