"""Which method is most accurate, from a measured results file — so the service can say so.

`models/RESULTS.json` is written by `python -m service.workflows.leaderboard write` from real `orinet evaluate`
runs on the EuRoC test split (docs/results.md's tables and the README's summary come from it). It holds the
mean rows (`sequence == "mean"`) of every method. Nothing here is hard-coded: with no file there is
no advice.

The service uses it in two places: `GET /models` returns `recommendation` (the best streamable
classical method and the default model, with their figures), and `POST /sessions` for a network method
whose model is beaten returns an `advisory` naming the better method.

Each mean row carries the calibration protocol it was measured under (`protocol`: `gt` or `rest`, from
the rows' `calibration`; older files without it are `gt`). The advice uses the `rest` rows when the file
has them: a session is calibrated by uploading a segment at rest, so the `rest` protocol is what a
session gets; the `gt` figures are the benchmark's.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from service.core import catalogue
from service.core.segment import Protocol
from service.errors import ConfigError

RESULTS_NAME = "RESULTS.json"


@dataclass(frozen=True)
class Recommendation:
    best_classical_method: str
    best_classical_theta_d_mean_deg: float
    model_method: str | None
    model_theta_d_mean_deg: float | None
    model_is_better: bool | None
    split: str
    source: str
    protocol: str = "gt"
    # the figures hold for this IMU only (the recordings they were measured on); for another IMU they
    # are unmeasured, and `orinet estimate --method auto` checks a recording against the model's IMU
    measured_on: str = "EuRoC MAV's ADIS16448; unmeasured for other IMUs"

    def to_dict(self) -> dict:
        return asdict(self)


PROTOCOL_SPLITS = {
    Protocol.GT.value: "EuRoC test split (Table I), mean θ_D over 5 sequences",
    Protocol.REST.value: "EuRoC test split (Table I), mean θ_D over 5 sequences, bias from a rest (as a session calibrated at rest)",
}


def _mean_rows_by_protocol(models_dir: Path) -> dict[str, dict[str, dict]] | None:
    """{protocol: {method: mean row}} from `models_dir/RESULTS.json`, or None when there is no file."""
    path = Path(models_dir) / RESULTS_NAME
    if not path.is_file():
        return None
    try:
        out: dict[str, dict[str, dict]] = {}
        for r in json.loads(path.read_text())["rows"]:
            if r.get("sequence") == "mean":
                out.setdefault(r.get("protocol", Protocol.GT.value), {})[r["method"]] = r
        return out
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"{path} is not a valid results file ({exc}); rewrite it: python -m service.workflows.leaderboard write") from None


def load_mean_rows(models_dir: Path, protocol: str = Protocol.GT.value) -> dict[str, dict] | None:
    """{method: mean row} of `protocol` from `models_dir/RESULTS.json`, or None when there is no file."""
    by_protocol = _mean_rows_by_protocol(models_dir)
    return None if by_protocol is None else by_protocol.get(protocol, {})


def recommend(models_dir: Path, model_name: str | None, protocol: str | None = None) -> Recommendation | None:
    """The best streamable classical method vs `orinet:<model_name>` on the results file's split, under
    `protocol` (default: `rest` when the file has it, else `gt`; see the module docstring)."""
    by_protocol = _mean_rows_by_protocol(models_dir)
    if by_protocol is None:
        return None
    protocol = protocol or (Protocol.REST.value if Protocol.REST.value in by_protocol else Protocol.GT.value)
    rows = by_protocol.get(protocol)
    if not rows:
        return None
    streamable = set(catalogue.streamable_names())
    classical = {m: r for m, r in rows.items() if m in streamable and r.get("theta_d_mean_deg") is not None}
    if not classical:
        return None
    best = min(classical, key=lambda m: classical[m]["theta_d_mean_deg"])
    best_deg = float(classical[best]["theta_d_mean_deg"])
    model_key = f"orinet:{model_name}" if model_name else None
    model_deg = float(rows[model_key]["theta_d_mean_deg"]) if model_key in rows else None
    return Recommendation(
        best_classical_method=best,
        best_classical_theta_d_mean_deg=best_deg,
        model_method=model_key,
        model_theta_d_mean_deg=model_deg,
        model_is_better=None if model_deg is None else model_deg < best_deg,
        split=PROTOCOL_SPLITS[protocol],
        source=f"models/{RESULTS_NAME}",
        protocol=protocol,
    )


def advisory(models_dir: Path, model_name: str) -> str | None:
    """A sentence for a session of `orinet:<model_name>` when a classical method measured better."""
    rec = recommend(models_dir, model_name)
    if rec is None or rec.model_is_better is not False:
        return None
    needs = " (it needs accel in every sample)" if catalogue.get(rec.best_classical_method).needs_accel else ""
    return (
        f"model {model_name!r} scores {rec.model_theta_d_mean_deg:.2f}° mean θ_D on the {rec.split}; "
        f"the classical method {rec.best_classical_method!r} scores {rec.best_classical_theta_d_mean_deg:.2f}°: "
        f"create the session with method {rec.best_classical_method!r} for better accuracy{needs} "
        f"(measured on {rec.measured_on})"
    )


def write(results: list[Path], out: Path, merge: bool = False) -> dict:
    """Merge the mean rows of several `orinet evaluate --json` files into `out` (later files win), each
    with the `protocol` its file was measured under. `merge`: keep the rows already in `out` that the
    files do not measure again (to add one method without rerunning every other). A file measured under
    another protocol (`none`) is refused with ConfigError, before anything is written."""
    rows: dict[tuple[str, str], dict] = {}
    sources = []
    if merge and Path(out).is_file():
        old = json.loads(Path(out).read_text())
        rows = {(r["method"], r["protocol"]): r for r in old.get("rows", [])}
        sources = list(old.get("from", []))
    for p in results:
        doc = json.loads(Path(p).read_text())
        sources.append(str(p))
        other = sorted({r["calibration"] for r in doc["rows"]
                        if r.get("calibration") is not None and r["calibration"] not in PROTOCOL_SPLITS})
        if other:  # it would be filed under `gt` and replace the benchmark's figures
            raise ConfigError(f"{p}: measured under {', '.join(other)}; {RESULTS_NAME} holds only "
                              f"{', '.join(PROTOCOL_SPLITS)}")
        protocol = next((r["calibration"] for r in doc["rows"] if r.get("calibration") in PROTOCOL_SPLITS), "gt")
        for r in doc["rows"]:
            if r.get("sequence") == "mean":
                rows[(r["method"], protocol)] = {**r, "protocol": protocol}
    # Attitude-only methods (no θ_D) sort last.
    by_theta = sorted(rows.values(), key=lambda r: (r["protocol"], r["theta_d_mean_deg"] is None,
                                                    r["theta_d_mean_deg"] or 0.0))
    doc = {"split": "test", "from": sources, "rows": by_theta}
    Path(out).write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def markdown_table(results: list[Path], breakdown: bool = False) -> str:
    """Per-sequence θ_D mean and the mean of each method, from `orinet evaluate --json` files, best first.

    breakdown: each cell is θ_D / tilt / heading (means, degrees; '–' where a figure does not apply,
    e.g. an attitude-only method's θ_D and heading). Attitude-only methods sort last, by tilt."""
    per: dict[str, dict[str, dict]] = {}
    seqs: list[str] = []
    for p in results:
        for r in json.loads(Path(p).read_text())["rows"]:
            per.setdefault(r["method"], {})[r["sequence"]] = r
            if r["sequence"] != "mean" and r["sequence"] not in seqs:
                seqs.append(r["sequence"])

    def key(m: str) -> tuple:
        mean = per[m].get("mean", {})
        theta = mean.get("theta_d_mean_deg")
        return (theta is None, theta if theta is not None else mean.get("theta_tilt_mean_deg") or float("inf"))

    def f(v, digits: int) -> str:
        return "–" if v is None else f"{v:.{digits}f}"

    def cell(r: dict | None, bold: bool = False) -> str:
        if r is None:
            return "–"
        theta = f(r.get("theta_d_mean_deg"), 2)
        theta = f"**{theta}**" if bold else theta
        if not breakdown:
            return theta
        return f"{theta} / {f(r.get('theta_tilt_mean_deg'), 2)} / {f(r.get('theta_heading_mean_deg'), 2)}"

    lines = ["| method | " + " | ".join(seqs) + " | mean |", "|---" * (len(seqs) + 2) + "|"]
    for m in sorted(per, key=key):
        cells = [cell(per[m].get(s)) for s in seqs]
        lines.append(f"| `{m}` | " + " | ".join(cells) + f" | {cell(per[m].get('mean'), bold=True)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="merge `orinet evaluate --json` results into models/RESULTS.json, "
                                 "or print them as docs/results.md's markdown table")
    ap.add_argument("cmd", choices=["write", "table"])
    ap.add_argument("results", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="default: the models folder's RESULTS.json (`paths.models_dir`)")
    ap.add_argument("--breakdown", action="store_true", help="cells θ_D / tilt / heading")
    ap.add_argument("--merge", action="store_true", help="write: keep the rows of --out that the files do not replace")
    a = ap.parse_args()
    if a.cmd == "table":
        print(markdown_table(a.results, breakdown=a.breakdown))
    else:
        from service import paths

        try:
            d = write(a.results, a.out or paths.models_dir() / RESULTS_NAME, merge=a.merge)
        except ConfigError as exc:
            raise SystemExit(f"error: {exc}") from None
        for r in d["rows"]:
            theta = r['theta_d_mean_deg']
            print(f"{r['protocol']:4s} {r['method']:28s} {'–' if theta is None else f'{theta:8.3f}'}")
