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
of `training.networks.variants`, one per variant, which point at these specs.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictInt,
    StrictStr,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from service import paths
from service.core import catalogue
from service.core.card import Says, check_card, refuse
from service.core.gates import Gate
from service.core.imu_profile import IMU_BLOCK, ImuProfile
from service.core.segment import BiasPrior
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
    """The torch-free description of a model variant (its graph: `training.networks.variants`).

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


# -- the card's schema ------------------------------------------------------------------------------------
# What a model.json must hold, as pydantic models (`service.core.card`: each field carries its message).
# `ModelCard` below is the card's public shape; `CardSchema` is only asked whether a card is right.

_FINITE = Annotated[float, Strict(), Field(allow_inf_nan=False)]
_VECTOR3 = Annotated[list[_FINITE], Field(min_length=3, max_length=3)]
_WEIGHT = Annotated[float, Field(ge=0, allow_inf_nan=False)]  # not strict: "0.5" is a number, as float() says
_SHA256_RE = re.compile(r"[0-9a-f]{64}")


_VARIANT_NAMES = tuple(v.value for v in VARIANT_SPECS)


def _classical_needs(value: object) -> str:
    return (f"variant 'classical' needs classical = {{method: one of {', '.join(catalogue.names())}, "
            f"gains: {{…}}, optional bias_prior: {{weight: 0–1, bias_rad_s: 3 numbers}}, optional none: "
            f"{{method, gains}}}}, got {value!r}")


def _variant_of(info: ValidationInfo) -> VariantSpec | None:
    """The spec of the card's variant, in a check of a field after it; None when the variant failed
    (its error is the one reported)."""
    variant = info.data.get("variant")
    return None if variant is None else VARIANT_SPECS[Variant(variant)]


class GateWeights(BaseModel):
    """The card's `gate_weights`: {w1, w2} of the weighting gate, finite, ≥ 0, with a positive sum."""

    model_config = ConfigDict(extra="forbid")

    w1: _WEIGHT
    w2: _WEIGHT

    @model_validator(mode="after")
    def _positive_sum(self) -> GateWeights:
        if not self.w1 + self.w2 > 0:
            raise PydanticCustomError("positive_sum", "w1 + w2 must be positive")
        return self


_GW_NUMBERS = "gate_weights must be numbers, got {value!r}"
_GW_RANGE = "gate_weights must be ≥ 0 with a positive sum, got {value!r}"
_GATE_WEIGHTS_SAYS = Says("gate_weights must be {{'w1': …, 'w2': …}}, got {value!r}",  # not {w1, w2}
                          float_parsing=_GW_NUMBERS, float_type=_GW_NUMBERS,
                          finite_number=_GW_RANGE, greater_than_equal=_GW_RANGE, positive_sum=_GW_RANGE)


class TrainingBlock(BaseModel):
    """The card's `training`: the run's record (free keys), of which the service reads these."""

    model_config = ConfigDict(extra="allow")

    rest_bias_offset_rad_s: Annotated[_VECTOR3 | None, Says(
        "training.rest_bias_offset_rad_s must be 3 finite numbers (rad/s), got {value!r}")] = None
    calibration_method: Annotated[Literal["ga", "closed-form"], Says(
        "training.calibration_method must be 'ga' or 'closed-form', got {value!r}")] = "ga"


class BiasPriorBlock(BaseModel):
    """A `classical` block's `bias_prior` (`service.core.segment.BiasPrior`): {weight: 0–1, bias_rad_s: [x, y, z]}."""

    weight: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]  # not strict: JSON's 1 is a weight
    bias_rad_s: _VECTOR3


def _catalogue_method(method: str) -> str:
    """`method` when the catalogue has it (a block's `method` field), else ValueError."""
    if method not in catalogue.names():
        raise ValueError("not a catalogue method")
    return method


class NoneBlock(BaseModel):
    """A `classical` block's `none`: what runs when nothing is measured (the `none` protocol, a recording or
    a stream with no rest), when the recipe's rule chose another method there: {method: a catalogue
    method, gains: {…}, reason: why}."""

    model_config = ConfigDict(extra="allow")

    method: StrictStr
    gains: dict = {}
    reason: StrictStr | None = None

    @field_validator("method")
    @classmethod
    def _in_catalogue(cls, method: str) -> str:
        spec = catalogue.get(_catalogue_method(method))
        if spec.attitude_only:
            raise ValueError("an attitude-only method cannot run a model's orientation")
        if not spec.streams:
            raise ValueError("a method that cannot run sample by sample cannot run every path (estimate, the API)")
        return method


class ClassicalBlock(BaseModel):
    """The card's `classical` (variant `classical`): {method: a catalogue method, gains: {…}, and
    optionally bias_prior: the learned constant its `gt` calibration is shrunk toward, and none: the method
    it runs when nothing is measured}."""

    model_config = ConfigDict(extra="allow")

    method: StrictStr
    gains: dict = {}
    bias_prior: BiasPriorBlock | None = None
    none: NoneBlock | None = None

    @field_validator("method")
    @classmethod
    def _in_catalogue(cls, method: str) -> str:
        return _catalogue_method(method)

    @model_validator(mode="after")
    def _full_attitude(self) -> ClassicalBlock:
        if catalogue.get(self.method).attitude_only:
            raise refuse(f"classical method {self.method!r} is attitude-only; "
                         "a model must estimate the full attitude")
        return self


class CardSchema(BaseModel):
    """What a model card must hold: `ModelCard`'s fields, then the blocks the service reads; any further
    key is allowed (it stays in `ModelCard.extra`). Only asked whether a card is right; what it makes of
    the values is dropped, so a card keeps the values (and the bytes) it was written with.

    A field's type says what it takes and its `Says` what a card that breaks it is told
    (`service.core.card.check_card`); a rule between fields (what a variant needs) is a validator that
    raises `refuse`. The free-text fields (`preset`, `code_version`, `notes`) are not checked. Adding a
    block: `ModelCard`'s docstring.
    """

    model_config = ConfigDict(extra="allow")

    format: Annotated[Literal[CARD_FORMAT], Says(f"format {{value!r}} is not {CARD_FORMAT!r}")] = CARD_FORMAT
    format_version: Annotated[Literal[CARD_VERSION], Says(
        f"card version {{value}} is not supported (want {CARD_VERSION})")] = CARD_VERSION
    name: Annotated[StrictStr, Field(pattern=_NAME_RE.pattern),
                    Says("name {value!r} must be 1–64 letters, digits, '.', '_' or '-'")]
    preset: Any
    variant: Annotated[Literal[_VARIANT_NAMES], Says(
        f"variant {{value!r}} is not one of {', '.join(VARIANT_SPECS)}")]
    window_n: Annotated[StrictInt, Field(ge=1), Says("window_n must be a positive integer, got {value!r}")]
    inputs: Annotated[list, Says(f"inputs must start with {list(BASE_INPUTS)}, got {{value!r}}")]
    gate_default: Annotated[Literal[GATES], Says(
        f"gate_default {{value!r}} is not one of {', '.join(GATES)}")]
    gate_weights: Annotated[GateWeights, _GATE_WEIGHTS_SAYS]
    scaling: Annotated[dict, Says("scaling must be an object")]
    training: Annotated[TrainingBlock, Says("training must be an object")]
    code_version: Any
    files: Annotated[dict, Says("files must be {{file name: sha256}}, got {value!r}")]
    metrics: Annotated[dict, Says("metrics must be an object")] = {}
    notes: Any = ""
    # the blocks (each in `ModelCard.extra`; optional, so that the cards written before one stay valid)
    variant_config: Any = Field(None, alias="model_config")  # what `VariantSpec.model_config_fields` need
    classical: Annotated[ClassicalBlock | None, Says(_classical_needs)] = None  # checked on `classical` cards
    imu: Any = None  # checked by `ImuProfile.from_card_block` (in `_variant_rules`, last)

    @field_validator("inputs")
    @classmethod
    def _inputs(cls, inputs: list) -> list:
        if inputs[:4] != list(BASE_INPUTS):
            raise ValueError("not the base inputs")
        if inputs[4:] not in ([], [ACCEL_INPUT]):
            raise refuse(f"inputs may only add {ACCEL_INPUT!r}, got {inputs!r}")
        return inputs

    @field_validator("files", mode="before")
    @classmethod
    def _graphs_listed(cls, files: Any, info: ValidationInfo) -> Any:
        spec = _variant_of(info)
        listed = isinstance(files, dict) and {LSTM_FILE, DQNET_FILE} <= set(files)
        if spec is not None and spec.graphs and not listed:
            raise refuse(f"files must list {LSTM_FILE} and {DQNET_FILE} with their sha256")
        return files

    @field_validator("files")
    @classmethod
    def _files(cls, files: dict) -> dict:
        for fname, digest in files.items():
            if not isinstance(digest, str) or not _SHA256_RE.fullmatch(digest):
                raise refuse(f"files[{fname!r}] must be a 64-hex-digit sha256, got {digest!r}")
            if "/" in fname or "\\" in fname or fname.startswith("."):
                raise refuse(f"files may only name files inside the folder, got {fname!r}")
        return files

    @field_validator("classical", mode="wrap")
    @classmethod
    def _classical_on_classical_cards(cls, block: Any, check: ValidatorFunctionWrapHandler,
                                      info: ValidationInfo) -> Any:
        """Only a `classical` card reads its `classical` block, so only there is it checked."""
        spec = _variant_of(info)
        return check(block) if spec is not None and not spec.graphs else block

    @model_validator(mode="after")
    def _variant_rules(self, info: ValidationInfo) -> CardSchema:
        """What the variant needs of the other fields and blocks; then the `imu` block."""
        spec = VARIANT_SPECS[Variant(self.variant)]
        if spec.requires_accel and ACCEL_INPUT not in self.inputs:
            raise refuse(f"variant {self.variant!r} needs the input {ACCEL_INPUT!r}, got {self.inputs!r}")
        mc = self.variant_config if "variant_config" in self.model_fields_set else {}
        lacking = [k for k in spec.model_config_fields if not isinstance(mc, dict) or k not in mc]
        if lacking:
            raise refuse(f"variant {self.variant!r} needs model_config.{', model_config.'.join(lacking)}")
        if not spec.graphs and self.classical is None:
            raise refuse(_classical_needs(None))
        if IMU_BLOCK in self.model_fields_set:  # raises ModelError naming the file and imu.FIELD
            ImuProfile.from_card_block(self.imu, (info.context or {}).get("source", CARD_FILE))
        return self


@dataclass
class ModelCard:
    """The model card (`model.json`).

    name: folder name; preset: network sizes (training.config presets); variant: a `Variant`
    (paper | residual | tilt | classical); window_n: N; inputs: ONNX input names of lstm.onnx (`accel` only if
    used); gate_default: average | dq_net | weighting; gate_weights: {w1, w2} of the weighting gate;
    scaling: the constants applied inside the graph (for the record); training: {sequences,
    validation, epochs, minutes, seed, noise_density}; code_version: `git describe` or the package
    version; files: {file name: sha256 hex}; metrics: test-split results (filled by evaluation);
    notes: free text. extra: every further key of the file, the blocks among them: `model_config` (the
    variant's, e.g. `tilt`'s R_a and gains), `classical` ({method, gains} of a `classical` card), `imu`
    (`service.core.imu_profile`); the properties below read them.

    The card holds the values as the file has them (`to_dict` gives the file back, and `write_card`
    the same bytes); `CardSchema` checks them (`from_dict`, `validate`, `write_card`): `ModelError`
    "FILE: message" names the field.

    A new block (e.g. per-protocol switches, {"protocols": {"rest": true, "none": false}}):
    1. a pydantic model of it beside `GateWeights` (`extra="forbid"` when its keys are closed; a field
       that deserves its own words carries a `Says`, `service.core.card`);
    2. a field of `CardSchema`, optional so that the cards written before it stay valid (no version bump):
           protocols: Annotated[ProtocolsBlock | None, Says("protocols must be …, got {value!r}")] = None
       and, if the block depends on the variant, a rule in `CardSchema._variant_rules` (`raise refuse(…)`);
    3. a property here that reads it from `extra` (it stays there as written; parse it with the block's
       model where typed values help), and a test of its messages (tests/test_model_card.py).
    A network variant: a `Variant` member and its `VariantSpec` (the card checks its `inputs` and its
    `model_config_fields`), plus a block as above if it carries one.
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
    def none_classical(self) -> tuple[str, dict] | None:
        """(method, gains) a `classical` card runs when nothing is measured (`classical.none`: the recipe's
        rule chose it under `none`), else None (the card's own method runs there, with its constant)."""
        block = (self.extra.get("classical") or {}).get("none")
        return None if not block else (str(block["method"]), dict(block.get("gains", {})))

    def protocol_classical(self, nothing_measured: bool) -> tuple[str, dict] | None:
        """(method, gains) that run on this `classical` card: its `none` method when nothing is measured
        and it has one, else its own; None for a card with graphs."""
        if self.classical is None:
            return None
        return (self.none_classical or self.classical) if nothing_measured else self.classical

    @property
    def bias_prior(self) -> BiasPrior | None:
        """A `classical` card's learned bias prior (`classical.bias_prior`: what its `gt` calibration is
        shrunk toward, `Calibration.with_bias_prior`), else None."""
        block = self.extra.get("classical") or {}
        return None if block.get("bias_prior") is None else BiasPrior.from_dict(block["bias_prior"])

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
        a `classical` card's (the learned filter, `training.filters.learned`), from its gains' `accel_rotvec_rad`.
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
        """Check (`CardSchema`) and build; `ModelError` names the file and the field."""
        check_card(CardSchema, d, source)
        known = {f.name for f in fields(cls)} - {"extra"}
        return cls(**{k: d[k] for k in known if k in d}, extra={k: v for k, v in d.items() if k not in known})

    def validate(self, source: str = CARD_FILE) -> None:
        """Check the card against `CardSchema`; `ModelError` names the file (`source`) and the field."""
        check_card(CardSchema, self.to_dict(), source)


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
                         f"{gains} (run it as orinet:{card.name}; `service.workflows.model_runs` and sessions do)")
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
