"""Run report of a training: `RUN_DIR/report.json` and `RUN_DIR/report.png` (matplotlib, Agg).

The figure: Loss1 (train and validation, log scale) per epoch with the dropout on a second axis and
a vertical line at every dropout step; ΔQ_Net's Loss2 per epoch beside it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _clean(x):
    """JSON-safe (inf/nan → None, tuples → lists)."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_report(run_dir: str | Path, report: dict) -> tuple[Path, Path]:
    """Write report.json and report.png into run_dir; returns both paths."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    jpath = run_dir / "report.json"
    jpath.write_text(json.dumps(_clean(report), indent=2))
    ppath = run_dir / "report.png"
    hist = report.get("history", [])
    dq_hist = report.get("dqnet_history", [])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    mk = "." if len(hist) < 30 else None  # a short run still shows its points
    if hist:
        ep = [h["epoch"] for h in hist]
        ax.semilogy(ep, [h["train_loss"] for h in hist], label="train Loss1 (dropout, noise on)", lw=1, marker=mk)
        ax.semilogy(ep, [h["val_loss"] for h in hist], label="validation Loss1", lw=1.2, marker=mk)
        axd = ax.twinx()
        axd.step(ep, [h["dropout"] for h in hist], where="post", color="gray", ls="--", lw=1, label="dropout")
        axd.set_ylabel("dropout")
        axd.set_ylim(-0.01, max(0.3, max(h["dropout"] for h in hist) + 0.02))
        for e, _p in report.get("dropout_steps", []):
            ax.axvline(e, color="gray", alpha=0.3, lw=0.8)
        be = report.get("best_epoch")
        if be is not None and be > 0:
            ax.axvline(be, color="green", alpha=0.6, lw=1, label=f"best epoch {be}")
        ax.set_xlabel("epoch")
        ax.set_ylabel("MSE of ΔQ / dq_scale")
        ax.legend(loc="upper right", fontsize=8)
    title = f"{report.get('preset', '?')} / {report.get('variant', '?')} / {report.get('table_iii', '?')}"
    ax.set_title(f"LSTM stage: {title}")
    if dq_hist:
        e2 = [h["epoch"] for h in dq_hist]
        mk2 = "." if len(dq_hist) < 30 else None
        ax2.semilogy(e2, [h["train_loss"] for h in dq_hist], label="train Loss2", marker=mk2)
        ax2.semilogy(e2, [h["val_loss"] for h in dq_hist], label="validation Loss2", marker=mk2)
        ax2.legend(fontsize=8)
    ax2.set_xlabel("epoch")
    ax2.set_title("ΔQ_Net stage")
    fig.tight_layout()
    fig.savefig(ppath, dpi=110)
    plt.close(fig)
    return jpath, ppath
