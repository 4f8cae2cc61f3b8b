"""Engine benchmarks: window latency, throughput by batch size, GA time, evaluation throughput.

    .venv/bin/python benchmarks/bench_engine.py                       # every model under models/
    .venv/bin/python benchmarks/bench_engine.py --model compact-paper --eval-seconds 60
    .venv/bin/python benchmarks/bench_engine.py --random-compact      # a random compact model (needs torch)

Per model, on this machine's CPU through onnxruntime (`intra_op_num_threads` = --threads, default 1):
- per-window latency at batch 1: one `lstm.onnx` call (p50, p99 over --repeats calls), and one full
  engine step (a sample pushed into a session in steady state: window + fusion + ΔQ_Net + update);
- windows/s of `lstm.onnx` at batch 1, 8, 32, 128;
- GA calibration wall time on a 2 s segment (V1_01_easy's first 2 s with ground truth; target ≤ 30 s);
- evaluation throughput: samples/s of the engine over the 5 test sequences at once (batch API), their
  first --eval-seconds each (0 = whole sequences).
Prints a markdown table. For scale: the paper reports 3 ms per window on a GPU (cuDNN LSTM).
A script, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service import paths
from service.core.alignment import align_sequence
from service.core.engine import Engine
from service.core.models import LoadedModel, list_models, load_model
from service.core.streaming import Samples
from service.formats.euroc import load_sequence
from service.workflows.calibration import CalibrationSegment, ga_calibrate

TEST_SEQUENCES = ("MH_02_easy", "MH_04_difficult", "V1_03_difficult", "V2_02_medium", "V1_01_easy")


def euroc_root() -> Path:
    return paths.euroc_root()


def _windows(m: LoadedModel, b: int, rng: np.random.Generator) -> dict:
    n = m.window_n
    g = rng.normal(0.0, 0.5, size=(b, n + 1, 3))
    out = {
        "gyro_t": g[:, 1:],
        "gyro_prev": g[:, :-1],
        "dt_s": np.full((b, n, 1), 0.005),
        "q_prev": np.tile([1.0, 0.0, 0.0, 0.0], (b, 1)),
        "accel": np.tile([0.0, 0.0, 9.81], (b, n, 1)) if m.needs_accel else None,
    }
    return out


def window_latency_ms(m: LoadedModel, repeats: int) -> tuple[float, float]:
    w = _windows(m, 1, np.random.default_rng(0))
    for _ in range(20):
        m.run_windows(**w)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        m.run_windows(**w)
        ts.append(time.perf_counter() - t0)
    return float(np.percentile(ts, 50) * 1e3), float(np.percentile(ts, 99) * 1e3)


def engine_step_latency_ms(m: LoadedModel, repeats: int) -> tuple[float, float]:
    eng = Engine(m)
    k = repeats + m.window_n + 20
    t = 1_000_000_000 + 5_000_000 * np.arange(k, dtype=np.int64)
    g = np.random.default_rng(1).normal(0.0, 0.5, size=(k, 3))
    a = np.tile([0.0, 0.0, 9.81], (k, 1)) if m.needs_accel else None
    s = eng.open(np.array([1.0, 0.0, 0.0, 0.0]))
    warm = m.window_n + 20
    s.push(Samples(t[:warm], g[:warm], None if a is None else a[:warm]))
    ts = []
    for i in range(warm, k):
        smp = Samples(t[i : i + 1], g[i : i + 1], None if a is None else a[i : i + 1])
        t0 = time.perf_counter()
        s.push(smp)
        ts.append(time.perf_counter() - t0)
    return float(np.percentile(ts, 50) * 1e3), float(np.percentile(ts, 99) * 1e3)


def windows_per_s(m: LoadedModel, b: int, seconds: float = 1.5) -> float:
    w = _windows(m, b, np.random.default_rng(2))
    m.run_windows(**w)
    n_calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        m.run_windows(**w)
        n_calls += 1
    return n_calls * b / (time.perf_counter() - t0)


def ga_seconds(m: LoadedModel, aligned) -> tuple[float, int, np.ndarray]:
    seg = CalibrationSegment.from_aligned(aligned, 2.0)
    t0 = time.perf_counter()
    res = ga_calibrate(m, seg, seconds=None, seed=0)
    return time.perf_counter() - t0, res.generations, res.gyro_bias_rad_s


def eval_samples_per_s(m: LoadedModel, seqs, seconds: float) -> tuple[float, int]:
    parts = [s.head(seconds) if seconds > 0 else s for s in seqs]
    eng = Engine(m)
    streams = [Samples(p.t_ns, p.gyro_rad_s, p.accel_m_s2 if m.needs_accel else None) for p in parts]
    t0 = time.perf_counter()
    eng.run([p.quat_gt_wxyz[0] for p in parts], streams)
    el = time.perf_counter() - t0
    total = sum(len(p) for p in parts)
    return total / el, total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", help="model name or folder (repeatable); default: all in models/")
    ap.add_argument("--random-compact", action="store_true", help="benchmark a randomly initialised compact model")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    ap.add_argument("--repeats", type=int, default=500, help="calls per latency measurement")
    ap.add_argument("--eval-seconds", type=float, default=30.0, help="seconds of each test sequence (0 = all)")
    ap.add_argument("--skip-ga", action="store_true")
    ap.add_argument("--json", type=Path, help="also write the numbers as JSON")
    args = ap.parse_args(argv)

    folders: list[str] = list(args.model or [])
    if args.random_compact:
        from export.onnx_export import export_random_model

        tmp = Path(tempfile.mkdtemp(prefix="bench-models-"))
        export_random_model(tmp / "random-compact", preset="compact", seed=0)
        folders.append(str(tmp / "random-compact"))
    if not folders:
        folders = [c.name for c in list_models()]
    if not folders:
        print("no model under models/; pass --model or --random-compact", file=sys.stderr)
        return 2
    root = euroc_root()
    seqs = [align_sequence(load_sequence(root / name)) for name in TEST_SEQUENCES]
    v101 = seqs[TEST_SEQUENCES.index("V1_01_easy")]
    rows = []
    for f in folders:
        m = load_model(f, intra_op_num_threads=args.threads)
        r = {"model": m.name, "threads": args.threads}
        r["window_p50_ms"], r["window_p99_ms"] = window_latency_ms(m, args.repeats)
        r["step_p50_ms"], r["step_p99_ms"] = engine_step_latency_ms(m, args.repeats)
        for b in (1, 8, 32, 128):
            r[f"windows_per_s_b{b}"] = windows_per_s(m, b)
        if not args.skip_ga:
            r["ga_2s_seconds"], r["ga_generations"], bias = ga_seconds(m, v101)
            r["ga_bias_rad_s"] = [float(x) for x in bias]
        r["eval_samples_per_s"], r["eval_samples"] = eval_samples_per_s(m, seqs, args.eval_seconds)
        rows.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)

    print(f"\nonnxruntime on CPU, {args.threads} intra-op thread(s); the paper: 3 ms per window on a GPU\n")
    print("| model | window p50 / p99 [ms] | engine step p50 / p99 [ms] | windows/s b=1 | b=8 | b=32 | b=128 "
          "| GA 2 s [s] (gens) | eval [samples/s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ga = f"{r['ga_2s_seconds']:.1f} ({r['ga_generations']})" if "ga_2s_seconds" in r else "–"
        print(f"| {r['model']} | {r['window_p50_ms']:.3f} / {r['window_p99_ms']:.3f} "
              f"| {r['step_p50_ms']:.3f} / {r['step_p99_ms']:.3f} "
              f"| {r['windows_per_s_b1']:.0f} | {r['windows_per_s_b8']:.0f} | {r['windows_per_s_b32']:.0f} "
              f"| {r['windows_per_s_b128']:.0f} | {ga} | {r['eval_samples_per_s']:.0f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
