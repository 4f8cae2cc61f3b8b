"""`orinet export RUN_DIR --out models/NAME`: a training run → ONNX graphs + model card.

    .venv/bin/orinet export runs/compact-paper --out models/compact-paper

A network's run needs the `train` extra (torch, onnx): see `export.onnx_export` for the steps and checks.
A recipe run whose winner is a classical method (`classical.json`) is exported by `export.classical`,
without torch.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from service.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="training run folder (holding best.pt) or a checkpoint file")
    p.add_argument("--out", required=True, help="model folder to write, e.g. models/compact-paper")
    p.add_argument("--name", help="model name in the card (default: the --out folder's name)")
    p.add_argument("--metrics-json", help="JSON file whose object goes into the card's metrics")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (≥ 17; default 17)")
    p.add_argument("--euroc", metavar="ROOT",
                   help="root of ASL recordings for the real-data parity check (default: the root a classical "
                        "recipe run read, else $ORINET_EUROC or ../shared/data/euroc); any rate, no split.json or "
                        "sensor.yaml needed")
    p.add_argument("--parity-sequence", default=None,
                   help="recording under ROOT for the real-data parity check (default: MH_01_easy; for a recipe run "
                        "whose winner is classical, the first recording it trained on, under the root it read)")
    p.add_argument("--skip-real-parity", action="store_true", help="check parity on random windows only")
    p.add_argument("--force", action="store_true", help="replace an existing model folder")
    p.add_argument("--none-only", action="store_true",
                   help="write only the run's choice under none into the existing classical card at --out "
                        "(classical.none: what it runs when nothing is measured); the card keeps the rest")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="export a checkpoint whose ΔQ_Net stage has not run (for inspection only)")


def run(args: argparse.Namespace) -> int:
    from export.classical import export_classical, is_classical_run

    metrics = None
    if args.metrics_json:
        try:
            metrics = json.loads(Path(args.metrics_json).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"--metrics-json {args.metrics_json}: {exc}") from None
        if not isinstance(metrics, dict):
            raise ConfigError(f"--metrics-json {args.metrics_json} must hold a JSON object")
    if args.none_only:
        from export.classical import set_none_method

        card = set_none_method(args.run_dir, args.out)
        block = card.none_classical
        print(f"{args.out}: under none it runs {block[0]} with {block[1]}" if block is not None
              else f"{args.out}: under none it runs its own method (the run chose it there too)")
        return 0
    common = {"name": args.name, "metrics": metrics, "euroc_root": args.euroc,
              "parity_sequence": args.parity_sequence, "real_parity": not args.skip_real_parity, "force": args.force}
    if is_classical_run(args.run_dir):  # no graphs: torch is not imported
        res = export_classical(args.run_dir, args.out, **common)
    else:
        from export.onnx_export import export_run  # torch: only for a network's run

        res = export_run(args.run_dir, args.out, opset=args.opset, **common)
    print(f"exported {res.checkpoint} → {res.out_dir} in {res.seconds:.1f} s")
    if res.card.classical is not None:
        method, gains = res.card.classical
        print(f"  classical: {method} with gains {gains} (the recipe's winner; no graphs)")
        if res.parity:
            print(f"  the folder through service.workflows.model_runs equals {method} run directly: max |Δ| = "
                  f"{res.parity['classical_vs_folder']:.1e}")
        return 0
    for f, size in res.sizes.items():
        print(f"  {f}: {size / 1024:.0f} KiB, sha256 {res.card.files[f][:16]}…")
    worst = max(res.parity.values())
    print(f"  parity torch vs onnxruntime: max |Δ| = {worst:.2e} over {len(res.parity)} checks (limit 1e-5)")
    print(f"  gate {res.card.gate_default}, weights {res.card.gate_weights}, inputs {res.card.inputs}")
    return 0
