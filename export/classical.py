"""Export a recipe run whose winner is a classical method (`RUN_DIR/classical.json`) to a model folder
with a `classical` card: no graphs, no torch.

    .venv/bin/orinet export RUN --out models/NAME --euroc ROOT --parity-sequence A

The card names the catalogue method and the recipe's gains (`orinet:NAME` runs that method with them);
its `imu` block is profiled from the training recordings (`card_imu_block`). Before the folder is put in
place, it is run through `service.workflows.model_runs` on a real recording and compared with the method run
directly (they must be the same numbers). numpy and `service` only: this module imports neither torch nor
`training` (tests/test_layers.py), so a classical card, today's default model, is exported on an install
without the `train` extra. The graphs of a network's run are `export.onnx_export` (torch), which
re-exports the names here.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service import paths
from service.core import catalogue, imu_profile
from service.core import models as mdl
from service.core.alignment import align_sequence
from service.core.gates import Gate
from service.core.imu_profile import IMU_BLOCK
from service.core.segment import BiasPrior, Protocol, calibrate
from service.errors import ModelError
from service.formats.euroc import load_sequence
from service.workflows import model_runs
from service.workflows.calibration import CalibrationMethod

CLASSICAL_RUN_FILE = "classical.json"
# What each learned candidate that exports as a `classical` card learned (the card's notes)
_LEARNED_PARTS = {
    "learned-filter": "a gyro matrix, an accelerometer alignment and gains (training.filters.learned)",
    "learned-vqf": "a gyro scale, a gyro offset and an output time shift around the library's VQF (training.filters.learned_vqf)",
    "learned-imu": ("this IMU's intrinsics (a 3×3 gyro matrix, a gyro bias, an accelerometer offset and an output time "
                    "shift) around the library's VQF without any calibration, the same under every protocol "
                    "(training.filters.recipe.learned_imu_candidate)"),
    "bias-prior": "this IMU's gyro bias and the weight its calibration's measured bias gets against it (training.filters.recipe)",
}


@dataclass
class ExportResult:
    """What an export produced. parity: max |torch − onnxruntime| per check; sizes in bytes."""

    out_dir: Path
    card: mdl.ModelCard
    checkpoint: Path
    parity: dict[str, float] = field(default_factory=dict)
    sizes: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def is_classical_run(run_dir: str | os.PathLike) -> bool:
    """Whether `run_dir` is a recipe run whose winner is a classical method (it holds `classical.json`)."""
    return Path(run_dir).is_dir() and (Path(run_dir) / CLASSICAL_RUN_FILE).is_file()


def code_version() -> str:
    """`git describe --always --dirty` of the repository, else the installed package version."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"], check=False, cwd=paths.repo_root(), capture_output=True,
            text=True, timeout=10,
        )
        if out.returncode == 0 and out.stdout.strip():
            return "git:" + out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        return "orinet-service " + importlib.metadata.version("orinet-service")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _install(tmp: Path, out: Path) -> None:
    """Put the checked folder `tmp` in place of `out` (a replace, so a reader never sees half a model)."""
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)


def card_imu_block(root: Path, recordings: list[str], sensor: str = "") -> dict | None:
    """The card's `imu` block (`service.core.imu_profile.profile`) of the training recordings under `root`,
    or None when one of them is not there (the card is then written without it)."""
    if not all((Path(root) / r).is_dir() for r in recordings):
        return None
    return imu_profile.profile([align_sequence(load_sequence(Path(root) / r)) for r in recordings], sensor)


def export_classical(run_dir, out_dir, name: str | None = None, metrics: dict | None = None, euroc_root=None,
                     parity_sequence: str | None = None, real_parity: bool = True,
                     force: bool = False) -> ExportResult:
    """`classical.json` (the recipe's classical winner) → a model folder with a `classical` card: no
    graphs; `orinet:NAME` runs the catalogue method with the recipe's gains. The "parity" check runs
    the folder through `service.workflows.model_runs` on the parity recording and compares it with the method run
    directly (they must be the same numbers), so the folder is known to work before it is installed."""
    t0 = time.perf_counter()
    src = Path(run_dir) / CLASSICAL_RUN_FILE
    doc = json.loads(src.read_text(encoding="utf-8"))
    out = Path(out_dir)
    name = name or out.name
    if (out / mdl.CARD_FILE).exists() and not force:
        raise ModelError(f"{out} already holds a model; pass --force to replace it")
    method, gains = doc["method"], dict(doc["gains"])
    bias_prior = doc.get("bias_prior")  # the `bias-prior` winner's learned constant and weight
    spec = catalogue.get(method)
    recipe = doc["recipe"]
    learned = bool(recipe["record"].get("learned", False))
    root = Path(euroc_root or doc.get("data_root") or paths.euroc_root())
    imu_block = card_imu_block(root, recipe["recordings"])
    card = mdl.ModelCard(
        name=name, preset="none", variant=mdl.Variant.CLASSICAL.value, window_n=1,
        inputs=mdl.variant_spec(mdl.Variant.CLASSICAL).inputs(spec.needs_accel),
        gate_default=Gate.AVERAGE.value, gate_weights={"w1": 1.0, "w2": 0.0}, scaling={},
        training={"sequences": recipe["recordings"], "recipe": recipe["record"],
                  "rest_bias_offset_rad_s": (recipe.get("rest_bias_offset") or {}).get("offset_rad_s"),
                  "calibration_method": CalibrationMethod.CLOSED_FORM.value, "calibration_seconds": recipe["calib_seconds"],
                  "sample_rate_hz": doc.get("sample_rate_hz"), "minutes": recipe["seconds"] / 60.0},
        code_version=code_version(), files={}, metrics=dict(metrics or {}),
        notes=(f"learned: {method!r} with {_LEARNED_PARTS.get(recipe['record'].get('winner'), 'parts')} learned on "
               f"these recordings ({'a mean bias and a weight chosen on held-out recordings' if bias_prior is not None else 'through whole rollouts'}); it won by leave-one-recording-out against the tuned "
               f"classical candidates (training.filters.recipe)" if learned else
               f"classical: the recipe's winner on these recordings was {method!r} with gains {gains}; no network "
               f"beat it on held-out recordings (training.filters.recipe)")
              + (f". Why: {recipe['record']['noise']['reason']}" if (recipe['record'].get('noise') or {}).get('reason')
                 else "")
              + (f". When nothing is measured (`none`) it runs {doc['none']['method']!r} instead: {doc['none']['reason']}"
                 if doc.get("none") else ""),
        extra={"classical": {"method": method, "gains": gains,
                             **({"bias_prior": bias_prior} if bias_prior is not None else {}),
                             **({"none": doc["none"]} if doc.get("none") else {})},
               "learned": learned, "source_run": str(src),
               "exported_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               **({IMU_BLOCK: imu_block} if imu_block is not None else {})},
    )
    parity: dict[str, float] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.export-", dir=out.parent))
    try:
        mdl.write_card(tmp, card)
        if real_parity:
            # default: the recordings the recipe ran on (the run notes their root) and the first of them
            parity_sequence = parity_sequence or recipe["recordings"][0]
            if not (root / parity_sequence).is_dir():
                raise ModelError(f"the check on real data needs the recording {root / parity_sequence} "
                                 "(--euroc ROOT --parity-sequence NAME, or --skip-real-parity)")
            aligned = align_sequence(load_sequence(root / parity_sequence))
            cs = float(recipe["calib_seconds"])
            # its own calibration, R_a included; with a bias prior, the `gt` bias blended as the card says
            cal = (None if bias_prior is None else calibrate(aligned, Protocol.GT, cs, card.accel_align_rotvec_rad(),
                                                            card.gyro_matrix()).with_bias_prior(BiasPrior.from_dict(bias_prior)))
            direct = catalogue.run_offline(spec, aligned, cs, gains, calibration=cal)
            via = model_runs.run_model_detailed(f"orinet:{tmp}", [aligned], cs).estimates[0]  # the folder itself
            parity["classical_vs_folder"] = float(np.max(np.abs(direct - via)))
            if parity["classical_vs_folder"] > 1e-12:
                raise ModelError(f"{tmp}: the folder's estimate differs from {method!r} run directly by "
                                 f"{parity['classical_vs_folder']:.2e}")
        _install(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportResult(out, card, src, parity, {}, time.perf_counter() - t0)


def set_none_method(run_dir, card_dir) -> mdl.ModelCard:
    """Write a recipe run's choice under `none` (its record's `none_choice`) into the existing `classical`
    card at `card_dir` as `classical.none`, and nothing else: the card keeps its own method for a bias
    measured or given (`orinet export RUN --out DIR --none-only`). The card's `training.recipe_none` says
    which run chose it, on which recordings, with the rule's table under `none`; its `notes` say what runs.
    When the run's `none` winner is the card's own method with the same gains, the block is removed."""
    src = Path(run_dir) / CLASSICAL_RUN_FILE
    if not src.is_file():
        raise ModelError(f"{run_dir}: not a recipe run with a classical.json (orinet train without --variant writes it)")
    try:
        doc = json.loads(src.read_text(encoding="utf-8"))
        recipe = doc["recipe"]
        record = recipe.get("record") or {}
        choice = record.get("none_choice")
        if not choice:
            raise ModelError(f"{src}: the run has no choice under none (a recipe run before the rule per protocol)")
        final = recipe["candidates"][choice["winner"]]["final"]
        recordings = list(recipe["recordings"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ModelError(f"{src}: not a recipe run's classical.json ({type(exc).__name__}: {exc})") from None
    card = mdl.read_card(card_dir)
    if card.classical is None:
        raise ModelError(f"{card_dir}: a `none` method goes on a classical card only (this one has graphs)")
    if not isinstance(final, dict) or "method" not in final:
        raise ModelError(f"{src}: the none winner {choice['winner']!r} is not a catalogue method with gains")
    block = dict(card.extra["classical"])
    notes = card.notes.split(" When nothing is measured (`none`)")[0].rstrip()
    if notes and not notes.endswith("."):
        notes += "."
    if (final["method"], dict(final["gains"])) == card.classical:
        block.pop("none", None)
    else:
        block["none"] = {"candidate": choice["winner"], "method": final["method"], "gains": final["gains"],
                         "reason": choice["reason"]}
        notes += (f" When nothing is measured (`none`) it runs {final['method']!r} instead, chosen by the recipe's "
                  f"rule under none on {', '.join(recordings)}: {choice['reason']}")
    training = dict(card.training)
    training["recipe_none"] = {"run": str(src), "recordings": recordings, "choice": choice,
                               "validation_none": record.get("validation_none")}
    new = dataclasses.replace(card, notes=notes, training=training, extra={**card.extra, "classical": block})
    # checked in a folder beside it, then put in place whole (a reader never sees half a card)
    tmp = Path(tempfile.mkdtemp(prefix=".none-", dir=Path(card_dir).parent))
    try:
        mdl.write_card(tmp, new)
        mdl.read_card(tmp)
        os.replace(tmp / mdl.CARD_FILE, Path(card_dir) / mdl.CARD_FILE)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return mdl.read_card(card_dir)
