"""`orinet calibrate SEGMENT.csv (--q0 w,x,y,z | --groundtruth GT.csv) [--method ga|closed-form]`: gyro bias.

    .venv/bin/orinet calibrate rest_imu.csv --q0 1,0,0,0 --seconds 5 --json bias.json --plot ga.png
    .venv/bin/orinet calibrate ../shared/data/euroc/V1_01_easy/mav0/imu0/data.csv \
        --groundtruth ../shared/data/euroc/V1_01_easy/mav0/state_groundtruth_estimate0/data.csv --seconds 2

SEGMENT.csv is an EuRoC `imu0/data.csv`. `--q0`: the segment is at rest with that orientation (the
known quaternion at every sample); `--groundtruth`: the orientation at every sample is interpolated
from an EuRoC ground-truth CSV. The first `--seconds` (default 5, the paper's) are used. The bias is
printed and, with `--json`, written as {bias [x, y, z] rad/s, generations, best_fitness,
best_fitness and mean_fitness (per generation), seconds, ...}; `--plot` draws best and mean fitness per generation
(the paper's Fig. 6). Sign: measured = true + bias.

`--method`: default what the model card says (`training.calibration_method`: `tilt-accel` and
`tilt-recipe` say `closed-form`, the others the GA). `closed-form` needs no model run: with `--q0`
(at rest) it is `service.core.segment.rest_bias` (the mean gyro) plus the card's
`training.rest_bias_offset_rad_s` when it has one, as the service's calibration job computes it
(the output names both, `bias_at_rest` and `rest_bias_offset`); with `--groundtruth` it is
`service.core.segment.closed_form_bias` (the mean of measured − true rate), with no offset.

A classical model folder (variant `classical`, e.g. `learned-recipe`: a catalogue method with tuned
gains, no ONNX graphs) has no network for the GA to run: it is calibrated with the closed form whatever
its card says (as a classical session's calibration is), and `--method ga` is refused for it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from service.core.alignment import AlignedSequence
from service.core.models import load_model, read_card, resolve_model_path
from service.core.segment import closed_form_bias, rest_bias
from service.errors import ConfigError, DataFormatError
from service.formats.euroc import read_groundtruth_csv, read_imu_csv
from service.workflows.calibration import (
    DEFAULT_SECONDS,
    CalibrationMethod,
    CalibrationSegment,
    calibrate_many,
    calibration_method,
    ga_config,
    method_calibration,
)


def _q0(text: str) -> np.ndarray:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"--q0 {text!r}: expected four numbers w,x,y,z") from None
    if len(vals) != 4 or not np.all(np.isfinite(vals)) or np.linalg.norm(vals) < 1e-6:
        raise ConfigError(f"--q0 {text!r}: expected four finite numbers w,x,y,z with a non-zero norm")
    return np.array(vals)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("segment", type=Path, metavar="SEGMENT.csv", help="EuRoC imu0/data.csv")
    known = p.add_mutually_exclusive_group(required=True)
    known.add_argument("--q0", help="segment at rest with this orientation w,x,y,z")
    known.add_argument("--groundtruth", type=Path, metavar="GT.csv", help="EuRoC ground-truth CSV of the segment")
    p.add_argument("--model", help="model folder name under models/ or a path (default: models/DEFAULT)")
    p.add_argument("--method", choices=[m.value for m in CalibrationMethod],
                   help="ga or closed-form (default: the model card's training.calibration_method; "
                        "closed-form for a classical model folder, which has no graphs for the GA)")
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                   help=f"use the first S seconds of the segment (default {DEFAULT_SECONDS:g})")
    p.add_argument("--narrow", action="store_true", help="initial population in [−0.005, 0.005] rad/s (default [−0.5, 0.5])")
    p.add_argument("--seed", type=int, default=0, help="GA seed (default 0)")
    p.add_argument("--generations", type=int, default=50, help="at most this many generations (default 50)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the result as JSON")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="draw best and mean fitness per generation")


def run(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        raise ConfigError(f"--seconds must be > 0, got {args.seconds}")
    if args.generations < 1:
        raise ConfigError(f"--generations must be ≥ 1, got {args.generations}")
    if not args.segment.is_file():
        raise DataFormatError("file not found (expected an EuRoC imu0/data.csv)", source=str(args.segment))
    imu, warnings = read_imu_csv(args.segment.read_bytes(), str(args.segment))
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.q0 is not None:
        seg = CalibrationSegment.at_rest(imu, _q0(args.q0), source=str(args.segment))
    else:
        if not args.groundtruth.is_file():
            raise DataFormatError("file not found (expected an EuRoC ground-truth CSV)", source=str(args.groundtruth))
        gt = read_groundtruth_csv(args.groundtruth.read_bytes(), str(args.groundtruth))
        seg = CalibrationSegment.from_groundtruth(imu, gt, source=str(args.segment))
    if seg.duration_s < args.seconds:
        print(f"note: the segment lasts {seg.duration_s:.2f} s, less than --seconds {args.seconds:g}; using all of it",
              file=sys.stderr)
    card = read_card(resolve_model_path(args.model))
    if card.classical is not None:  # no graphs: the closed form, as a classical session calibrates
        if args.method == CalibrationMethod.GA.value:
            raise ConfigError(f"--method ga: model {card.name!r} is the classical method {card.classical[0]!r} "
                              "(no ONNX graphs for the GA to run); use --method closed-form (its default)")
        return _closed_form(args, _CardOnly(card), seg)
    model = load_model(args.model, intra_op_num_threads=args.threads)
    how = CalibrationMethod(args.method) if args.method else calibration_method(model)
    if how is CalibrationMethod.CLOSED_FORM:
        return _closed_form(args, model, seg)
    cfg = ga_config(narrow=args.narrow, seed=args.seed, generations=args.generations)

    tty = sys.stderr.isatty()

    def progress(gen: int, best: list[float]) -> None:
        line = f"generation {gen:3d}/{cfg.generations}  best fitness {best[0]:.4e}"
        print("\r" + line if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)

    res = calibrate_many(model, [seg], args.seconds, cfg, progress=progress)[0]
    if tty:
        print(file=sys.stderr)
    out = {"method": how.value, **res.to_dict()}
    out["model"] = model.name
    out["segment"] = str(args.segment)
    b = res.gyro_bias_rad_s
    print(f"gyro bias [rad/s] (measured = true + b): {b[0]:+.6f} {b[1]:+.6f} {b[2]:+.6f}")
    print(f"generations {res.generations} ({'converged' if res.converged else 'limit reached'}), "
          f"best fitness {res.best_fitness:.4e}, {res.samples} samples ({res.segment_seconds:.2f} s), "
          f"{res.seconds:.1f} s, model {model.name}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    if args.plot is not None:
        from service.formats.plotting import plot_ga_fitness

        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_ga_fitness(res.best_fitness_history, res.mean_fitness_history, args.plot,
                        title=f"GA bias calibration, {model.name}, {args.segment.name}")
    return 0


class _CardOnly:
    """A model folder known by its card alone (a classical one: nothing to load), for `_closed_form`."""

    def __init__(self, card):
        self.card = card
        self.name = card.name


def _closed_form(args: argparse.Namespace, model, seg: CalibrationSegment) -> int:
    """The closed-form bias (module docstring): at rest as the service's calibration job, along
    ground truth `closed_form_bias`."""
    head = seg.head(args.seconds)
    out: dict = {"method": CalibrationMethod.CLOSED_FORM.value}
    if args.q0 is not None:
        at_rest = rest_bias(head.gyro_rad_s)
        rest = method_calibration(f"orinet:{model.name}", getattr(model, "card", None))
        bias = rest.bias_from_rest(at_rest)
        out.update(rest.offset_fields(at_rest))
    else:
        acc = head.accel_m_s2 if head.accel_m_s2 is not None else np.zeros_like(head.gyro_rad_s)
        aligned = AlignedSequence(seg.source, head.t_ns, head.gyro_rad_s, acc, head.quat_known_wxyz)
        bias = closed_form_bias(aligned, args.seconds)
    seconds = float(head.t_ns[-1] - head.t_ns[0]) * 1e-9 if len(head) else 0.0  # ns → s
    out.update(bias=[float(v) for v in bias], samples=len(head), segment_seconds=seconds,
               model=model.name, segment=str(args.segment))
    print(f"gyro bias [rad/s] (measured = true + b): {bias[0]:+.6f} {bias[1]:+.6f} {bias[2]:+.6f}")
    if "bias_at_rest" in out:
        r, o = out["bias_at_rest"], out["rest_bias_offset"]
        print(f"  = bias at rest (mean gyro) {r[0]:+.6f} {r[1]:+.6f} {r[2]:+.6f}"
              f" + the card's rest_bias_offset_rad_s {o[0]:+.6f} {o[1]:+.6f} {o[2]:+.6f}")
    print(f"closed-form ({'at rest' if args.q0 is not None else 'along ground truth'}), {len(head)} samples "
          f"({seconds:.2f} s), model {model.name}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0
