"""Export a training run to a model folder: `lstm.onnx`, `dqnet.onnx` and `model.json` (the card).

    .venv/bin/orinet export runs/compact-paper --out models/compact-paper

Steps: load the run's best checkpoint (`best.pt`; the networks are rebuilt from the config it
carries), export both networks with the TorchScript-based exporter (opset ≥ 17, batch axis dynamic,
names of the model contract in ARCHITECTURE.md, `accel` only when the model uses it), then check
parity torch vs onnxruntime on random windows and on real EuRoC windows (max |Δ| ≤ 1e-5 for both
graphs) and that each file is ≤ 20 MB, write the card with the files' sha256, reopen the folder
through the torch-free loader (`service.core.models.load_model`) and check parity once more through
it. Everything is written to a temporary folder first and moved into place only when every check
passed, so a failed export leaves nothing half-written. Any failure raises `ModelError`.

A recipe run whose winner is a classical method (`RUN_DIR/classical.json`) has no graphs: it is
`export.classical`, torch-free (`export_run` hands such a run to it; its names are re-exported here).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from export.classical import (  # noqa: F401 - re-exported: the classical export's names lived here
    CLASSICAL_RUN_FILE,
    ExportResult,
    _install,
    card_imu_block,
    code_version,
    export_classical,
    is_classical_run,
)
from service import paths
from service.core import models as mdl
from service.core import quaternion as quat
from service.core.alignment import align_sequence
from service.core.gates import Gate
from service.core.imu_profile import IMU_BLOCK
from service.errors import DataFormatError, ModelError
from service.formats.euroc import load_sequence
from training.networks.model import DQNet, OriNet, load_checkpoint
from training.networks.variants import ModelVariant

OPSET = 17
PARITY_TOL = 1e-5
MAX_FILE_BYTES = 20 * 1024 * 1024
CHECKPOINT_NAMES = ("best.pt",)
DEFAULT_PARITY_SEQUENCE = "MH_01_easy"


def card_notes(training: dict, variant: ModelVariant) -> str:
    """The variant's notes (`training.networks.variants`) plus what the model was trained on, from the checkpoint's
    training info (rate from the timestamps, gyro noise density and its source), never an assumed
    EuRoC/ADIS16448 200 Hz."""
    seqs = list(training.get("sequences") or [])
    rate = training.get("sample_rate_hz")
    density = training.get("noise_density")
    what = f"Trained on {', '.join(seqs)}" if seqs else "Trained on unrecorded data"
    what += f" at {float(rate):.4g} Hz" if rate else " at an unrecorded rate"
    if density is not None:
        what += f", gyro noise density {float(density):.4g} rad/s/√Hz"
        if training.get("noise_density_source"):
            what += f" ({training['noise_density_source']})"
    notes = f"{variant.notes} {what}: another IMU, rate or noise model is outside what it has seen."
    offset = training.get("rest_bias_offset_rad_s")
    if offset is not None:
        mrad = ", ".join(f"{1e3 * float(v):+.3f}" for v in offset)
        notes += (f" Learned rest-to-flight gyro bias offset ({mrad}) mrad/s: added to a bias measured at rest "
                  "(a session's calibration upload, `orinet evaluate --calibration rest`), not to the benchmark's "
                  "in-flight bias.")
    recipe = training.get("recipe")
    if isinstance(recipe, dict) and recipe.get("winner"):
        notes += (f" Chosen by the own-IMU recipe (training.filters.recipe): {recipe['winner']} won by leave-one-recording-out "
                  f"against the tuned classical candidates.")
        if (recipe.get("noise") or {}).get("reason"):
            notes += f" Why: {recipe['noise']['reason']}."
    return notes


def find_checkpoint(run_dir: str | os.PathLike) -> Path:
    """The best checkpoint of a run folder (or the file itself when given a file)."""
    p = Path(run_dir)
    if p.is_file():
        return p
    if not p.is_dir():
        raise ModelError(f"run folder {p} does not exist")
    for name in CHECKPOINT_NAMES:
        if (p / name).is_file():
            return p / name
    raise ModelError(f"{p} holds no best checkpoint ({', '.join(CHECKPOINT_NAMES)}); has the training finished?")


# -- windows for the parity checks ------------------------------------------------------------------


def random_windows(model: OriNet, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random inputs around the model's scaling constants (float32), unit q_prev."""
    cfg = model.cfg
    n = cfg.window_n
    rng = np.random.default_rng(seed)
    g_mean = np.asarray(cfg.gyro_mean_rad_s)
    g_std = np.asarray(cfg.gyro_std_rad_s)
    gyro = g_mean + g_std * rng.normal(size=(batch, n + 1, 3))
    out = {
        "gyro_t": gyro[:, 1:],
        "gyro_prev": gyro[:, :-1],
        "dt_s": cfg.dt_mean_s * (1.0 + 0.01 * rng.normal(size=(batch, n, 1))),
        "q_prev": quat.normalize(rng.normal(size=(batch, 4))),
    }
    if cfg.use_accel:
        a_mean = np.asarray(cfg.accel_mean_m_s2)
        a_std = np.asarray(cfg.accel_std_m_s2)
        out["accel"] = a_mean + a_std * rng.normal(size=(batch, n, 3))
    return {k: v.astype(np.float32) for k, v in out.items()}


def euroc_windows(root: Path, sequence: str, n: int, batch: int, use_accel: bool) -> dict[str, np.ndarray]:
    """`batch` windows spread over a real EuRoC sequence, the training convention (training.networks.windows):
    steps s..s+N−1, gyro_t = gyro[t], gyro_prev = gyro[t−1], T_t from t_ns (ns → s), q_prev = q_gt[s−1]."""
    try:
        aligned = align_sequence(load_sequence(root / sequence))
    except DataFormatError as exc:
        raise ModelError(f"cannot read the parity sequence {root / sequence}: {exc}") from None
    k = len(aligned)
    starts = np.linspace(1, k - n, batch).astype(int)
    t = starts[:, None] + np.arange(n)[None, :]
    dt = np.zeros(k)
    dt[1:] = np.diff(aligned.t_ns).astype(float) * 1e-9  # ns → s
    out = {
        "gyro_t": aligned.gyro_rad_s[t],
        "gyro_prev": aligned.gyro_rad_s[t - 1],
        "dt_s": dt[t][..., None],
        "q_prev": aligned.quat_gt_wxyz[starts - 1],
    }
    if use_accel:
        out["accel"] = aligned.accel_m_s2[t]
    return {k: v.astype(np.float32) for k, v in out.items()}


def _torch_lstm(model: OriNet, feeds: dict[str, np.ndarray]) -> np.ndarray:
    with torch.no_grad():
        args = [torch.from_numpy(feeds[k]) for k in model.variant.export_inputs(model.cfg)]
        return model(*args).numpy().astype(np.float64)


def _torch_dqnet(dqnet: DQNet, est: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return dqnet(torch.from_numpy(est.astype(np.float32))).numpy().astype(np.float64)


# -- the export itself ----------------------------------------------------------------------------------


def export_graphs(model: OriNet, dqnet: DQNet, folder: Path, opset: int = OPSET) -> None:
    """Write folder/lstm.onnx and folder/dqnet.onnx (TorchScript exporter, dynamic batch axis)."""
    if opset < 17:
        raise ModelError(f"opset must be ≥ 17, got {opset}")
    model.eval()
    dqnet.eval()
    names = model.variant.export_inputs(model.cfg)
    ex = random_windows(model, 2)
    args = tuple(torch.from_numpy(ex[k]) for k in names)
    est = torch.zeros(2, model.window_n, 4)
    with warnings.catch_warnings():
        # the exporter warns about LSTM batch sizes and its own deprecation; the parity checks decide
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                model,
                args,
                str(folder / mdl.LSTM_FILE),
                input_names=names,
                output_names=["dq"],
                dynamic_axes={**{k: {0: "batch"} for k in names}, "dq": {0: "batch"}},
                opset_version=opset,
                dynamo=False,
                do_constant_folding=True,
            )
            torch.onnx.export(
                dqnet,
                (est,),
                str(folder / mdl.DQNET_FILE),
                input_names=["dq_estimates"],
                output_names=["dq"],
                dynamic_axes={"dq_estimates": {0: "batch"}, "dq": {0: "batch"}},
                opset_version=opset,
                dynamo=False,
                do_constant_folding=True,
            )
        except Exception as exc:  # noqa: BLE001 - the exporter raises many types
            raise ModelError(f"torch.onnx.export failed: {exc}") from None


def check_parity(
    model: OriNet,
    dqnet: DQNet,
    run_windows,
    run_dqnet,
    windows: dict[str, dict[str, np.ndarray]],
    tol: float = PARITY_TOL,
    where: str = "",
) -> dict[str, float]:
    """max |torch − onnx| of both graphs on each named window batch; raises ModelError above `tol`.

    run_windows(feeds) / run_dqnet(est) are the onnx side. The dqnet input is the torch LSTM's own
    estimates of those windows (N windows' outputs regrouped as one state's N estimates)."""
    out: dict[str, float] = {}
    for label, feeds in windows.items():
        ref = _torch_lstm(model, feeds)
        got = run_windows(feeds)
        d = float(np.max(np.abs(ref - got)))
        out[f"lstm_{label}"] = d
        est = ref.astype(np.float32)
        d2 = float(np.max(np.abs(_torch_dqnet(dqnet, est) - run_dqnet(est))))
        out[f"dqnet_{label}"] = d2
        for name, diff in ((f"lstm.onnx on {label} windows", d), (f"dqnet.onnx on {label} estimates", d2)):
            if not np.isfinite(diff) or diff > tol:
                raise ModelError(
                    f"parity check failed{where}: {name}: max |torch − onnxruntime| = {diff:.3e} > {tol:.0e}"
                )
    return out


def validation_curve(history: list[dict]) -> dict:
    """The training's validation curve for the card, from a checkpoint's per-epoch `history`: epoch, the
    validation Loss1 and the dropout rate of each epoch (parallel lists; an epoch without a finite
    validation loss is left out, a dropout not recorded is None; {} without a history)."""
    rows = [h for h in history if h.get("val_loss") is not None and np.isfinite(float(h["val_loss"]))]
    if not rows:
        return {}
    return {
        "epoch": [int(h["epoch"]) for h in rows],
        "val_loss1": [float(f"{float(h['val_loss']):.6g}") for h in rows],
        "dropout": [None if h.get("dropout") is None else float(h["dropout"]) for h in rows],
    }


def _card(
    name: str, model: OriNet, cfg, train_cfg: dict, state: dict, files: dict[str, str], metrics: dict, extra: dict
) -> mdl.ModelCard:
    training = dict(state.get("training", {}))
    gw = state.get("gate_weights", {"w1": 1.0, "w2": 1.0})
    if not isinstance(gw, dict):  # tolerate a (w1, w2) pair
        gw = {"w1": float(gw[0]), "w2": float(gw[1])}
    card_training = {
        "sequences": list(training.get("sequences", train_cfg.get("sequences", []))),
        "validation": training.get("validation", train_cfg.get("validation_fraction")),
        "epochs": training.get("epochs", state.get("epoch")),
        "minutes": training.get("minutes", state.get("minutes")),
        "seed": training.get("seed", train_cfg.get("seed")),
        "noise_density": training.get("noise_density", train_cfg.get("noise_density")),
    }
    for k, v in training.items():
        if k != IMU_BLOCK:  # the IMU's profile goes into the card's own `imu` block (`export_run`)
            card_training.setdefault(k, v)
    curve = validation_curve(state.get("history") or [])
    if curve:
        card_training["validation_curve"] = curve
    return mdl.ModelCard(
        name=name,
        preset=str(train_cfg.get("preset", "custom")),
        window_n=int(cfg.window_n),
        **model.variant.card_fields(cfg),
        gate_default=str(state.get("gate_default", Gate.WEIGHTING.value)),
        gate_weights={"w1": float(gw["w1"]), "w2": float(gw["w2"])},
        scaling=cfg.scaling(),
        training=json.loads(json.dumps(card_training, default=str)),
        code_version=code_version(),
        files=files,
        metrics=metrics,
        notes=card_notes(card_training, model.variant),
        extra=json.loads(json.dumps(extra, default=str)),
    )


def export_run(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    name: str | None = None,
    metrics: dict | None = None,
    opset: int = OPSET,
    euroc_root: str | os.PathLike | None = None,
    parity_sequence: str | None = None,
    real_parity: bool = True,
    force: bool = False,
    allow_incomplete: bool = False,
) -> ExportResult:
    """Export the best checkpoint of `run_dir` to `out_dir` (see the module docstring). A recipe run whose
    winner is a classical method (`RUN_DIR/classical.json`) becomes a `classical` model folder."""
    t0 = time.perf_counter()
    if is_classical_run(run_dir):
        return export_classical(run_dir, out_dir, name, metrics, euroc_root, parity_sequence, real_parity, force)
    parity_sequence = parity_sequence or DEFAULT_PARITY_SEQUENCE
    ckpt = find_checkpoint(run_dir)
    out = Path(out_dir)
    name = name or out.name
    if (out / mdl.CARD_FILE).exists() and not force:
        raise ModelError(f"{out} already holds a model; pass --force to replace it")
    model, dqnet, cfg, train_cfg, state = load_checkpoint(ckpt)
    if state.get("stage", "done") != "done" and not allow_incomplete:
        raise ModelError(
            f"{ckpt} is from training stage {state.get('stage')!r}: ΔQ_Net and the gate weights are not "
            "trained yet (wait for the run to finish, or pass --allow-incomplete)"
        )
    windows = {"random": random_windows(model, 64, seed=1)}
    if real_parity:
        root = Path(euroc_root) if euroc_root else paths.euroc_root()
        if not (root / parity_sequence).is_dir():
            raise ModelError(
                f"parity on real data needs EuRoC sequence {root / parity_sequence} "
                "(set ORINET_EUROC or --euroc, or pass --skip-real-parity)"
            )
        windows["euroc"] = euroc_windows(root, parity_sequence, cfg.window_n, 64, cfg.use_accel)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.export-", dir=out.parent))
    try:
        export_graphs(model, dqnet, tmp, opset)
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.log_severity_level = 3
        lstm = ort.InferenceSession(str(tmp / mdl.LSTM_FILE), so, providers=["CPUExecutionProvider"])
        dqs = ort.InferenceSession(str(tmp / mdl.DQNET_FILE), so, providers=["CPUExecutionProvider"])
        names = model.variant.export_inputs(cfg)
        parity = check_parity(
            model,
            dqnet,
            lambda f: lstm.run(None, {k: f[k] for k in names})[0].astype(np.float64),
            lambda e: dqs.run(None, {"dq_estimates": e})[0].astype(np.float64),
            windows,
        )
        sizes = {f: (tmp / f).stat().st_size for f in (mdl.LSTM_FILE, mdl.DQNET_FILE)}
        for f, size in sizes.items():
            if size > MAX_FILE_BYTES:
                raise ModelError(f"{f} is {size / 1e6:.1f} MB, over the {MAX_FILE_BYTES / 2**20:.0f} MB limit")
        files = {f: mdl.sha256_file(tmp / f) for f in (mdl.LSTM_FILE, mdl.DQNET_FILE)}
        card_metrics = dict(state.get("metrics", {}))
        card_metrics.update(metrics or {})
        extra = {
            "opset": opset,
            "table_iii": train_cfg.get("table_iii"),
            "model_config": cfg.to_dict(),
            "parity_max_abs_diff": parity,
            "parity_sequence": parity_sequence if real_parity else None,
            "source_checkpoint": str(ckpt),
            "best_epoch": state.get("best_epoch"),
            "val_gates": state.get("val_gates"),
            "exported_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        imu_block = (state.get("training") or {}).get(IMU_BLOCK)  # a recipe run's tilt winner carries its IMU
        if imu_block is not None:
            extra[IMU_BLOCK] = imu_block
        card = _card(name, model, cfg, train_cfg, state, files, card_metrics, extra)
        mdl.write_card(tmp, card)
        # the torch-free path, as the service will open it
        loaded = mdl.load_model(tmp)
        parity_loaded = check_parity(
            model,
            dqnet,
            lambda f: loaded.run_windows(f["gyro_t"], f["gyro_prev"], f["dt_s"], f["q_prev"], f.get("accel")),
            loaded.run_dqnet,
            windows,
            where=" (through service.core.models.load_model)",
        )
        parity.update({k + "_loaded": v for k, v in parity_loaded.items()})
        _install(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportResult(out, card, ckpt, parity, sizes, time.perf_counter() - t0)


def export_random_model(
    out_dir: str | os.PathLike,
    preset: str = "tiny",
    seed: int = 0,
    gate_default: Gate | str = Gate.WEIGHTING,
    gate_weights: tuple[float, float] = (0.4, 0.6),
    real_parity: bool = False,
    **overrides,
) -> ExportResult:
    """A randomly initialised model of `preset` (training.config presets), exported like a trained one.

    For tests and benchmarks: the numbers it produces mean nothing, the plumbing (graphs, card,
    engine, timings) is the real one. The checkpoint goes to `out_dir`'s sibling `<name>.run/`."""
    from training.config import model_config
    from training.networks.model import build_model, save_checkpoint

    out = Path(out_dir)
    torch.manual_seed(seed)
    cfg = model_config(preset, **overrides)
    model, dqnet = build_model(cfg)
    model.variant.randomize_correction(model, dqnet)  # else a zero-initialised learned part would vanish
    run = out.parent / f"{out.name}.run"
    state = {
        "gate_weights": {"w1": float(gate_weights[0]), "w2": float(gate_weights[1])},
        "gate_default": str(gate_default),
        "training": {"sequences": [], "validation": None, "epochs": 0, "minutes": 0.0, "seed": seed,
                     "noise_density": None, "note": "random weights, not trained"},
        "stage": "done",
    }
    save_checkpoint(run / "best.pt", model, dqnet, cfg, {"preset": preset, "seed": seed}, state)
    return export_run(run, out, real_parity=real_parity, force=True)
