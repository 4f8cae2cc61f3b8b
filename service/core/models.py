"""Model folders (`models/NAME/`): the model card, checksums, and onnxruntime sessions. Torch-free.

A model folder holds `lstm.onnx`, `dqnet.onnx` and `model.json` (the card; schema in `ModelCard`,
contract in ARCHITECTURE.md). `models/DEFAULT` names the default model's folder. The models folder
is the repository's `models/` unless the environment variable `ORINET_MODELS_DIR` says otherwise.

`load_model` checks the card, the sha256 of every file the card lists, and that the graphs' inputs
and outputs are those of the contract, then opens one onnxruntime session per graph (CPU,
`intra_op_num_threads` threads, default 1: the service runs many small requests side by side).
The returned `LoadedModel` is the engine's `WindowModel`: float64 in, float32 to onnxruntime,
float64 out.

Model variants (`Variant`, `VARIANT_SPECS`): what this torch-free side knows of each variant a card
may name — the inputs its lstm.onnx takes, whether it needs the accelerometer or the world up, and which
fields the card's `model_config` must carry. The graphs themselves are built by the torch-side classes
of `training.variants`, one per variant, which point at these specs.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import MISSING, asdict, dataclass, field, fields
from enum import StrEnum
from pathlib import Path

import numpy as np

from service import paths
from service.core import catalogue
from service.core.gates import Gate
from service.core.imu_profile import IMU_BLOCK, ImuProfile
from service.errors import ModelError

CARD_FILE = "model.json"
DEFAULT_FILE = "DEFAULT"
LSTM_FILE = "lstm.onnx"
DQNET_FILE = "dqnet.onnx"
CARD_FORMAT = "orinet-model-card"
CARD_VERSION = 1
BASE_INPUTS = ("gyro_t", "gyro_prev", "dt_s", "q_prev")
ACCEL_INPUT = "accel"
GATES = tuple(g.value for g in Gate)
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class Variant(StrEnum):
    """How a model's lstm.onnx produces the increments (the card's `variant`)."""

    PAPER = "paper"  # the LSTM stack regresses ΔQ_t directly (the paper)
    RESIDUAL = "residual"  # exact gyro-integration increment + learned correction (zero at init)
    TILT = "tilt"  # integration with accelerometer tilt feedback (fitted alignment, gains) + LSTM correction (zero)
    CLASSICAL = "classical"  # no graphs: a catalogue method with gains tuned on the user's recordings (the recipe)


@dataclass(frozen=True)
class VariantSpec:
    """The torch-free description of a model variant (its graph: `training.variants`).

    requires_accel: lstm.onnx always takes `accel` (the other variants take it when built with it);
    physics_path: the increment is exact gyro integration (for `tilt` with the accelerometer feedback)
    plus the LSTM's correction, zero at init; takes_world_up: the graph takes +z of the state's frame as
    the world up, so a session says where its up is; model_config_fields: the fields the card's
    `model_config` must carry for this variant (checked when the card is read; the service reads
    `accel_align_rotvec_rad` to measure the world up). graphs: the folder holds lstm.onnx and dqnet.onnx
    (False for `classical`: the card's `classical` = {method, gains} names a `service.core.catalogue`
    method and the gains `orinet train`'s recipe chose; `orinet:NAME` then runs that method).
    """

    name: Variant
    graphs: bool = True
    requires_accel: bool = False
    physics_path: bool = False
    takes_world_up: bool = False
    model_config_fields: tuple[str, ...] = ()

    def inputs(self, use_accel: bool) -> list[str]:
        """The input names of this variant's lstm.onnx, in order (the card's `inputs`)."""
        return list(BASE_INPUTS) + ([ACCEL_INPUT] if use_accel or self.requires_accel else [])


VARIANT_SPECS: dict[Variant, VariantSpec] = {
    s.name: s
    for s in (
        VariantSpec(Variant.PAPER),
        VariantSpec(Variant.RESIDUAL, physics_path=True),
        VariantSpec(Variant.TILT, requires_accel=True, physics_path=True, takes_world_up=True,
                    model_config_fields=("accel_align_rotvec_rad", "tilt_gain_rad_s", "tilt_sigma_m_s2")),
        VariantSpec(Variant.CLASSICAL, graphs=False),
    )
}


def variant_spec(name: str) -> VariantSpec:
    """The spec of the variant `name`; ModelError listing the known ones otherwise."""
    try:
        return VARIANT_SPECS[Variant(name)]
    except ValueError:
        raise ModelError(f"unknown model variant {name!r}; known: {', '.join(VARIANT_SPECS)}") from None




def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class ModelCard:
    """The model card (`model.json`).

    name: folder name; preset: network sizes (training.config presets); variant: a `Variant`
    (paper | residual | tilt | classical); window_n: N; inputs: ONNX input names of lstm.onnx (`accel` only if
    used); gate_default: average | dq_net | weighting; gate_weights: {w1, w2} of the weighting gate;
    scaling: the constants applied inside the graph (for the record); training: {sequences,
    validation, epochs, minutes, seed, noise_density}; code_version: `git describe` or the package
    version; files: {file name: sha256 hex}; metrics: test-split results (filled by evaluation);
    notes: free text.
    """

    name: str
    preset: str
    variant: str
    window_n: int
    inputs: list[str]
    gate_default: str
    gate_weights: dict[str, float]
    scaling: dict
    training: dict
    code_version: str
    files: dict[str, str]
    metrics: dict = field(default_factory=dict)
    notes: str = ""
    format: str = CARD_FORMAT
    format_version: int = CARD_VERSION
    extra: dict = field(default_factory=dict)  # any further keys of the file (e.g. opset, table_iii)

    @property
    def spec(self) -> VariantSpec:
        """What the service knows of this card's variant (`VARIANT_SPECS`)."""
        return variant_spec(self.variant)

    @property
    def needs_accel(self) -> bool:
        return ACCEL_INPUT in self.inputs

    @property
    def takes_world_up(self) -> bool:
        """The graph takes +z as the world up (variant `tilt`): sessions say where their up is."""
        return self.spec.takes_world_up

    @property
    def rest_bias_offset_rad_s(self) -> np.ndarray | None:
        """The learned rest-to-flight gyro bias offset (rad/s, (3,)) from `training.rest_bias_offset_rad_s`:
        added to a bias measured at rest (the `rest` protocol, a session's calibration upload), never to
        the benchmark's in-flight bias. None when the card has none."""
        v = self.training.get("rest_bias_offset_rad_s")
        return None if v is None else np.asarray(v, dtype=float)

    @property
    def imu(self) -> ImuProfile | None:
        """What the model knows of its IMU (the card's `imu` block, `service.core.imu_profile`), or None
        for a card written without one."""
        block = self.extra.get(IMU_BLOCK)
        return None if block is None else ImuProfile.from_card_block(block)

    @property
    def no_rest_bias_rad_s(self) -> np.ndarray | None:
        """The bias this model uses when none is measured (the `none` protocol, a recording or a stream
        with no rest): its IMU's typical bias, `imu.gyro_bias_rad_s.mean`; None when the card has no `imu`
        block (the bias is then 0)."""
        imu = self.imu
        return None if imu is None else imu.gyro_bias_mean_rad_s

    @property
    def classical(self) -> tuple[str, dict] | None:
        """(method, gains) of a `classical` card (a catalogue method with tuned gains), else None."""
        if self.spec.graphs:
            return None
        c = self.extra["classical"]
        return str(c["method"]), dict(c.get("gains", {}))

    @property
    def learned(self) -> bool:
        """Whether what runs was learned from data: every variant with graphs; a `classical` card when it
        says `"learned": true` (the learned filter: a catalogue recursion with learned parameters)."""
        return bool(self.extra.get("learned", self.spec.graphs))

    def gyro_matrix(self) -> np.ndarray | None:
        """A `classical` card's gyro matrix M ((3, 3), the learned filter's `gyro_matrix` gain), else None.
        A bias along ground truth is measured with it (`segment.closed_form_bias`)."""
        classical = self.classical
        m = classical[1].get("gyro_matrix") if classical is not None else None
        return None if m is None else np.asarray(m, dtype=float).reshape(3, 3)

    def accel_align_rotvec_rad(self) -> np.ndarray | None:
        """The accelerometer alignment R_a (rotation vector, rad): the `tilt` variant's, from `model_config`;
        a `classical` card's (the learned filter, `training.learned`), from its gains' `accel_rotvec_rad`.
        None when the card has none. Calibrations measure the world up with it."""
        classical = self.classical
        if classical is not None:
            rv = classical[1].get("accel_rotvec_rad")
            return None if rv is None else np.asarray(rv, dtype=float)
        mc = self.extra.get("model_config")
        rv = mc.get("accel_align_rotvec_rad") if isinstance(mc, dict) else None
        return None if rv is None else np.asarray(rv, dtype=float)

    @property
    def calibration_method(self) -> str:
        """How a bias is found for this model: `ga` (the paper's GA; the default) or `closed-form`
        (mean of measured − true rate over the segment), from `training.calibration_method`."""
        return str(self.training.get("calibration_method", "ga"))

    def to_dict(self) -> dict:
        d = asdict(self)
        extra = d.pop("extra")
        d.update(extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = CARD_FILE) -> ModelCard:
        """Validate and build; `ModelError` names the file and the field."""
        if not isinstance(d, dict):
            raise ModelError(f"{source}: the model card must be a JSON object")
        known = {f.name for f in fields(cls)} - {"extra"}
        required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
        missing = [k for k in required if k not in d]
        if missing:
            raise ModelError(f"{source}: model card lacks {', '.join(missing)}")
        if d.get("format", CARD_FORMAT) != CARD_FORMAT:
            raise ModelError(f"{source}: format {d.get('format')!r} is not {CARD_FORMAT!r}")
        if d.get("format_version", CARD_VERSION) != CARD_VERSION:
            raise ModelError(f"{source}: card version {d.get('format_version')} is not supported (want {CARD_VERSION})")
        kw = {k: d[k] for k in known if k in d}
        kw["extra"] = {k: v for k, v in d.items() if k not in known}
        card = cls(**kw)
        card.validate(source)
        return card

    def validate(self, source: str = CARD_FILE) -> None:
        def bad(what: str) -> ModelError:
            return ModelError(f"{source}: {what}")

        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise bad(f"name {self.name!r} must be 1–64 letters, digits, '.', '_' or '-'")
        if not isinstance(self.window_n, int) or self.window_n < 1:
            raise bad(f"window_n must be a positive integer, got {self.window_n!r}")
        if not isinstance(self.variant, str) or self.variant not in VARIANT_SPECS:
            raise bad(f"variant {self.variant!r} is not one of {', '.join(VARIANT_SPECS)}")
        if not isinstance(self.inputs, list) or list(self.inputs[:4]) != list(BASE_INPUTS):
            raise bad(f"inputs must start with {list(BASE_INPUTS)}, got {self.inputs!r}")
        if set(self.inputs[4:]) - {ACCEL_INPUT} or len(self.inputs) > 5:
            raise bad(f"inputs may only add {ACCEL_INPUT!r}, got {self.inputs!r}")
        if self.spec.requires_accel and ACCEL_INPUT not in self.inputs:
            raise bad(f"variant {self.variant!r} needs the input {ACCEL_INPUT!r}, got {self.inputs!r}")
        mc = self.extra.get("model_config", {})
        lacking = [k for k in self.spec.model_config_fields if not isinstance(mc, dict) or k not in mc]
        if lacking:
            raise bad(f"variant {self.variant!r} needs model_config.{', model_config.'.join(lacking)}")
        if self.gate_default not in GATES:
            raise bad(f"gate_default {self.gate_default!r} is not one of {', '.join(GATES)}")
        gw = self.gate_weights
        if not isinstance(gw, dict) or set(gw) != {"w1", "w2"}:
            raise bad(f"gate_weights must be {{'w1': …, 'w2': …}}, got {gw!r}")
        try:
            w1, w2 = float(gw["w1"]), float(gw["w2"])
        except (TypeError, ValueError):
            raise bad(f"gate_weights must be numbers, got {gw!r}") from None
        if not (np.isfinite(w1) and np.isfinite(w2) and w1 >= 0 and w2 >= 0 and w1 + w2 > 0):
            raise bad(f"gate_weights must be ≥ 0 with a positive sum, got {gw!r}")
        if not self.spec.graphs:
            c = self.extra.get("classical")
            if not isinstance(c, dict) or c.get("method") not in catalogue.names() or not isinstance(
                    c.get("gains", {}), dict):
                raise bad(f"variant 'classical' needs classical = {{method: one of {', '.join(catalogue.names())}, "
                          f"gains: {{…}}}}, got {c!r}")
            if catalogue.get(c["method"]).attitude_only:
                raise bad(f"classical method {c['method']!r} is attitude-only; a model must estimate the full attitude")
        elif not isinstance(self.files, dict) or not {LSTM_FILE, DQNET_FILE} <= set(self.files):
            raise bad(f"files must list {LSTM_FILE} and {DQNET_FILE} with their sha256")
        for fname, digest in self.files.items():
            if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
                raise bad(f"files[{fname!r}] must be a 64-hex-digit sha256, got {digest!r}")
            if "/" in fname or "\\" in fname or fname.startswith("."):
                raise bad(f"files may only name files inside the folder, got {fname!r}")
        for name in ("scaling", "training", "metrics"):
            if not isinstance(getattr(self, name), dict):
                raise bad(f"{name} must be an object")
        rb = self.training.get("rest_bias_offset_rad_s")
        if rb is not None and not (isinstance(rb, list) and len(rb) == 3
                                   and all(isinstance(v, (int, float)) and np.isfinite(v) for v in rb)):
            raise bad(f"training.rest_bias_offset_rad_s must be 3 finite numbers (rad/s), got {rb!r}")
        if IMU_BLOCK in self.extra:
            ImuProfile.from_card_block(self.extra[IMU_BLOCK], source)
        if self.calibration_method not in ("ga", "closed-form"):
            raise bad(f"training.calibration_method must be 'ga' or 'closed-form', got {self.calibration_method!r}")


def read_card(folder: str | os.PathLike) -> ModelCard:
    """Read and validate `folder/model.json` (no checksum check)."""
    path = Path(folder) / CARD_FILE
    if not path.is_file():
        raise ModelError(f"{Path(folder)} is not a model folder: {CARD_FILE} is missing")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: cannot read the model card: {exc}") from None
    return ModelCard.from_dict(d, source=str(path))


def write_card(folder: str | os.PathLike, card: ModelCard) -> Path:
    card.validate()
    path = Path(folder) / CARD_FILE
    path.write_text(json.dumps(card.to_dict(), indent=2, sort_keys=False) + "\n", encoding="utf-8")
    return path


def default_model_name(directory: str | os.PathLike | None = None) -> str:
    """The folder name written in `models/DEFAULT`."""
    d = Path(directory) if directory is not None else paths.models_dir()
    path = d / DEFAULT_FILE
    if not path.is_file():
        raise ModelError(f"no default model: {path} is missing (write the default model's folder name there)")
    name = path.read_text(encoding="utf-8").strip()
    if not _NAME_RE.match(name):
        raise ModelError(f"{path} must hold a model folder name, got {name!r}")
    if not (d / name / CARD_FILE).is_file():
        raise ModelError(f"{path} names {name!r}, but {d / name} holds no {CARD_FILE}")
    return name


def list_models(directory: str | os.PathLike | None = None) -> list[ModelCard]:
    """Cards of every folder under `directory` that holds a model.json, sorted by name.

    A folder whose card is invalid raises `ModelError` (a broken shipped model should be seen)."""
    d = Path(directory) if directory is not None else paths.models_dir()
    if not d.is_dir():
        return []
    return [read_card(p) for p in sorted(d.iterdir()) if p.is_dir() and (p / CARD_FILE).is_file()]


def resolve_model_path(name_or_path: str | os.PathLike | None, directory: str | os.PathLike | None = None) -> Path:
    """A folder path from a model name (`models/NAME`), a path to a folder, or None (the default)."""
    d = Path(directory) if directory is not None else paths.models_dir()
    if name_or_path is None or str(name_or_path) in ("", "default"):
        return d / default_model_name(d)
    s = str(name_or_path)
    if _NAME_RE.match(s) and (d / s / CARD_FILE).is_file():
        return d / s  # a name under the models folder wins over a same-named folder elsewhere
    p = Path(s)
    if p.is_dir():
        return p
    if _NAME_RE.match(s):
        have = [q.name for q in sorted(d.iterdir()) if (q / CARD_FILE).is_file()] if d.is_dir() else []
        raise ModelError(f"model {s!r} not found in {d}; installed: {', '.join(have) or 'none'}")
    raise ModelError(f"model {s!r} not found (neither a folder nor a name under {d})")


class LoadedModel:
    """A checked model folder with its two onnxruntime sessions (a `WindowModel` for the engine)."""

    def __init__(self, path: Path, card: ModelCard, intra_op_num_threads: int = 1):
        import onnxruntime as ort  # imported here: listing cards needs no runtime

        self.path = path
        self.card = card
        self.window_n = card.window_n
        self.needs_accel = card.needs_accel
        self.gate_default = card.gate_default
        self.gate_weights = (float(card.gate_weights["w1"]), float(card.gate_weights["w2"]))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(intra_op_num_threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        try:
            self.lstm = ort.InferenceSession(str(path / LSTM_FILE), opts, providers=["CPUExecutionProvider"])
            self.dqnet = ort.InferenceSession(str(path / DQNET_FILE), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise ModelError(f"{path}: onnxruntime cannot open the graphs: {exc}") from None
        self._check_graphs()

    @property
    def name(self) -> str:
        return self.card.name

    def _check_graphs(self) -> None:
        n = self.window_n
        want = {"gyro_t": [n, 3], "gyro_prev": [n, 3], "dt_s": [n, 1], "q_prev": [4]}
        if self.needs_accel:
            want[ACCEL_INPUT] = [n, 3]
        got = {i.name: i.shape for i in self.lstm.get_inputs()}
        if set(got) != set(want):
            raise ModelError(f"{self.path / LSTM_FILE}: inputs {sorted(got)} do not match the card's {self.card.inputs}")
        for k, shape in want.items():
            if list(got[k][1:]) != shape:
                raise ModelError(f"{self.path / LSTM_FILE}: input {k} has shape {got[k]}, expected [B, {shape}]")
        outs = [o.name for o in self.lstm.get_outputs()]
        if outs != ["dq"]:
            raise ModelError(f"{self.path / LSTM_FILE}: outputs {outs}, expected ['dq']")
        dq_in = {i.name: i.shape for i in self.dqnet.get_inputs()}
        if list(dq_in) != ["dq_estimates"] or list(dq_in["dq_estimates"][1:]) != [n, 4]:
            raise ModelError(f"{self.path / DQNET_FILE}: inputs {dq_in}, expected dq_estimates [B, {n}, 4]")
        if [o.name for o in self.dqnet.get_outputs()] != ["dq"]:
            raise ModelError(f"{self.path / DQNET_FILE}: output must be named 'dq'")

    def run_windows(self, gyro_t, gyro_prev, dt_s, q_prev, accel=None) -> np.ndarray:
        """One onnxruntime call over B windows; float32 in, float64 (B, N, 4) out."""
        feeds = {
            "gyro_t": np.ascontiguousarray(gyro_t, dtype=np.float32),
            "gyro_prev": np.ascontiguousarray(gyro_prev, dtype=np.float32),
            "dt_s": np.ascontiguousarray(dt_s, dtype=np.float32),
            "q_prev": np.ascontiguousarray(q_prev, dtype=np.float32),
        }
        if self.needs_accel:
            if accel is None:
                raise ModelError(f"model {self.name} needs the accelerometer input")
            feeds[ACCEL_INPUT] = np.ascontiguousarray(accel, dtype=np.float32)
        return self.lstm.run(None, feeds)[0].astype(np.float64)

    def run_dqnet(self, dq_estimates) -> np.ndarray:
        """ΔQ_Net over B states: (B, N, 4) → (B, 4) float64."""
        x = np.ascontiguousarray(dq_estimates, dtype=np.float32)
        return self.dqnet.run(None, {"dq_estimates": x})[0].astype(np.float64)


def load_model(
    name_or_path: str | os.PathLike | None = None,
    directory: str | os.PathLike | None = None,
    intra_op_num_threads: int = 1,
) -> LoadedModel:
    """Open a model by name (`models/NAME`), folder path, or None for `models/DEFAULT`.

    Raises `ModelError` when the folder, the card, a file, a checksum or a graph is wrong."""
    if int(intra_op_num_threads) < 1:
        raise ModelError(f"intra_op_num_threads must be ≥ 1, got {intra_op_num_threads}")
    path = resolve_model_path(name_or_path, directory)
    card = read_card(path)
    if card.classical is not None:
        method, gains = card.classical
        raise ModelError(f"model {card.name!r} has no graphs: it is the classical method {method!r} with gains "
                         f"{gains} (run it as orinet:{card.name}; `service.model_eval` and sessions do)")
    for fname, digest in card.files.items():
        f = path / fname
        if not f.is_file():
            raise ModelError(f"{path}: {fname} listed in {CARD_FILE} is missing")
        actual = sha256_file(f)
        if actual != digest:
            raise ModelError(
                f"{f}: sha256 {actual[:12]}… does not match the card's {digest[:12]}… "
                "(the file changed after export; re-export the model)"
            )
    return LoadedModel(path, card, intra_op_num_threads)
