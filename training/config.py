"""Typed configuration of OriNet: the network (`ModelConfig`) and its training run (`TrainConfig`).

Both are plain dataclasses that round-trip through `to_dict` / `from_dict` (JSON-safe: tuples become
lists), so a checkpoint carries its own configuration and `export/` can rebuild the network from the
checkpoint alone. Nothing here imports torch.

Presets (`MODEL_PRESETS`):
- `paper`: the sizes of the paper's Table II (`TABLE_II_SIZES`, also `ModelConfig`'s defaults) — one
  bidirectional LSTM of 100 units per input channel, two bidirectional LSTMs (250, 100) after the slow
  fusion, time-distributed dense 20 → 4, ΔQ_Net dense 150 → 4.
- `compact`: the same code with small sizes that train on a 2-core CPU within an hour
  (24 units per channel, fused (32, 16)).

Table III rows (`TABLE_III`, `TableIIIRow`): OriNet1–5 of the paper's ablation as switches (bias
calibration, average gate, ΔQ_Net gate, weighting gate, the "large to small dropout" training approach);
a run picks one with `TrainConfig.table_iii`. Not to be confused with the model variant
(`ModelConfig.variant`: how the increments are produced, `training.networks.variants`). Bias calibration is a
test-time GA step (done by the service), so here it is only recorded for the model card.

Scaling constants (means/stds of the inputs, scale of the targets) are fields of `ModelConfig`; the
network keeps them as buffers and applies them inside `forward`, which therefore takes and returns
physical units (rad/s, s, unit quaternion, additive quaternion increments).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from enum import Enum

from service.core.gates import Gate
from service.core.models import VARIANT_SPECS, Variant
from service.errors import ConfigError

WINDOW_N = 11  # N, the window length (steps) of the paper
ADIS16448_GYRO_NOISE_DENSITY = 1.6968e-4  # rad/s/√Hz, EuRoC's sensor.yaml `gyroscope_noise_density`

# The paper's figures, written once. Table II: the units of each input channel's bidirectional LSTM, of
# the two fused bidirectional LSTMs, of the time-distributed dense layer (then → 4) and of ΔQ_Net's dense
# layer (then → 4).
TABLE_II_SIZES: dict = {"lstm_in_units": 100, "lstm_fused_units": (250, 100), "fc_units": 20, "dqnet_units": 150}
# Sec. III-B: the "large to small dropout" schedule starts at 0.25 and falls by 0.05 a plateau.
PAPER_DROPOUT_START = 0.25
PAPER_DROPOUT_STEP = 0.05
# Table IV, the "Overall" row: MAE and RMSE of |ΔQ| over the test windows of each Table III variant (OriNet5
# is the paper's full model, compared with in the training report).
PAPER_TABLE_IV: dict[str, dict[str, float]] = {
    "orinet1": {"mae": 9.38e-05, "rmse": 1.59e-04},
    "orinet2": {"mae": 9.79e-05, "rmse": 1.65e-04},
    "orinet3": {"mae": 9.49e-05, "rmse": 1.72e-04},
    "orinet4": {"mae": 4.2e-04, "rmse": 1.30e-03},
    "orinet5": {"mae": 8.61e-05, "rmse": 1.54e-04},
}
PAPER_TABLE_IV_ORINET5 = PAPER_TABLE_IV["orinet5"]


@dataclass(frozen=True)
class ModelConfig:
    """Network arguments and the scaling constants (physical units noted per field).

    The scaling fields default to identity; `training.networks.windows.fit_scaling` fills them from the
    training data. `noise_std_rad_s` is the σ of the zero-mean Gaussian noise added to the gyro
    inputs in train mode only (σ = noise density · √f_s).
    """

    window_n: int = WINDOW_N
    lstm_in_units: int = TABLE_II_SIZES["lstm_in_units"]
    lstm_fused_units: tuple[int, int] = TABLE_II_SIZES["lstm_fused_units"]
    fc_units: int = TABLE_II_SIZES["fc_units"]
    dqnet_units: int = TABLE_II_SIZES["dqnet_units"]
    dropout: float = PAPER_DROPOUT_START
    noise_std_rad_s: float = 0.0
    variant: str = Variant.PAPER.value  # a `service.core.models.Variant`; its graph: `training.networks.variants`
    use_accel: bool = False
    dqnet_residual: bool = False  # ΔQ_Net = average + learned correction (zero at init) instead of a plain MLP
    # input scaling: x_scaled = (x − mean) / std, per component
    gyro_mean_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_std_rad_s: tuple[float, float, float] = (1.0, 1.0, 1.0)
    dt_mean_s: float = 0.005
    dt_std_s: float = 0.005
    q_mean: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    q_std: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    accel_mean_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_std_m_s2: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # target scaling: the network's last layer outputs ΔQ / dq_scale
    dq_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    # variant `tilt` (training.filters.tilt): accelerometer alignment R_a (rotation vector, rad), feedback gain
    # k (rad/s), gate width σ (m/s²) and g (m/s²); the world up is +z of the state's frame
    accel_align_rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tilt_gain_rad_s: float = 0.0
    tilt_sigma_m_s2: float = 0.5
    gravity_m_s2: float = 9.81

    def __post_init__(self) -> None:
        if self.window_n < 1:
            raise ConfigError(f"window_n must be ≥ 1, got {self.window_n}")
        if self.variant not in VARIANT_SPECS:
            raise ConfigError(f"unknown variant {self.variant!r}; choose one of {[v.value for v in Variant]}")
        if min(self.lstm_in_units, *self.lstm_fused_units, self.fc_units, self.dqnet_units) < 1:
            raise ConfigError("layer sizes must be ≥ 1")
        if len(self.lstm_fused_units) != 2:
            raise ConfigError(f"lstm_fused_units must hold 2 sizes, got {self.lstm_fused_units}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must lie in [0, 1), got {self.dropout}")
        if self.noise_std_rad_s < 0:
            raise ConfigError(f"noise_std_rad_s must be ≥ 0, got {self.noise_std_rad_s}")
        for name in ("gyro_std_rad_s", "q_std", "accel_std_m_s2", "dq_scale"):
            if min(getattr(self, name)) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.dt_std_s <= 0:
            raise ConfigError(f"dt_std_s must be positive, got {self.dt_std_s}")
        if VARIANT_SPECS[self.variant].requires_accel and not self.use_accel:
            raise ConfigError(f"variant {self.variant!r} needs the accelerometer (use_accel=True)")
        if self.tilt_gain_rad_s < 0 or self.tilt_sigma_m_s2 <= 0 or self.gravity_m_s2 <= 0:
            raise ConfigError("tilt_gain_rad_s must be ≥ 0, tilt_sigma_m_s2 and gravity_m_s2 positive")

    def to_dict(self) -> dict:
        return _jsonable(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(**_from_dict(cls, d))

    def with_scaling(self, scaling: dict) -> ModelConfig:
        """A copy with the scaling fields replaced (keys as the field names)."""
        return replace(self, **_from_dict(type(self), scaling))

    def scaling(self) -> dict:
        """The scaling constants only (for the model card)."""
        keys = ("gyro_mean_rad_s", "gyro_std_rad_s", "dt_mean_s", "dt_std_s", "q_mean", "q_std",
                "accel_mean_m_s2", "accel_std_m_s2", "dq_scale")
        return {k: _jsonable(getattr(self, k)) for k in keys}


MODEL_PRESETS: dict[str, dict] = {
    "paper": dict(TABLE_II_SIZES),
    "compact": {"lstm_in_units": 24, "lstm_fused_units": (32, 16), "fc_units": 20, "dqnet_units": 150},
    # for tests only: trains in a second
    "tiny": {"lstm_in_units": 4, "lstm_fused_units": (6, 4), "fc_units": 6, "dqnet_units": 8},
}


def model_config(preset: str, **overrides) -> ModelConfig:
    """The ModelConfig of a preset, with overrides (e.g. variant="residual")."""
    if preset not in MODEL_PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(MODEL_PRESETS)}")
    kw = dict(MODEL_PRESETS[preset])
    kw.update(overrides)
    spec = VARIANT_SPECS.get(kw.get("variant"))
    if spec is not None and spec.physics_path and "dqnet_residual" not in overrides:
        kw["dqnet_residual"] = True  # with a physics path, ΔQ_Net too starts as the average gate
    return ModelConfig(**kw)


@dataclass(frozen=True)
class TableIIIRow:
    """One row of the paper's Table III (OriNet1–5)."""

    name: str
    bias_calibration: bool
    average_gate: bool
    dq_net_gate: bool
    weighting_gate: bool
    training_approach: bool  # large-to-small dropout schedule; off = trained without dropout

    @property
    def gate_default(self) -> str:
        if self.weighting_gate:
            return Gate.WEIGHTING.value
        if self.dq_net_gate:
            return Gate.DQ_NET.value
        return Gate.AVERAGE.value


TABLE_III: dict[str, TableIIIRow] = {
    v.name: v
    for v in (
        TableIIIRow("orinet1", True, False, True, False, True),
        TableIIIRow("orinet2", False, False, True, False, True),
        TableIIIRow("orinet3", False, True, False, False, True),
        TableIIIRow("orinet4", False, False, True, True, False),
        TableIIIRow("orinet5", True, True, True, True, True),
    )
}


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Stored in the checkpoint as a plain dict.

    An "epoch" is `batches_per_epoch` batches of `batch_size` windows drawn at random (with
    replacement across epochs) from all training windows, not a full pass: a full pass over
    ~120k windows would make the dropout schedule's patience far too coarse for our CPU budget.
    Validation after every epoch on every validation window (tail of each training sequence).
    """

    preset: str = "compact"
    table_iii: str = "orinet5"
    sequences: tuple[str, ...] = ()
    validation_fraction: float = 0.15
    epochs: int = 100000
    max_minutes: float = 45.0
    seed: int = 0
    batch_size: int = 512
    batches_per_epoch: int = 40
    lr: float = 2e-3
    lr_min_factor: float = 0.1  # lr falls linearly in log scale to lr·factor at the last dropout step
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    dropout_start: float = PAPER_DROPOUT_START
    dropout_step: float = PAPER_DROPOUT_STEP
    patience: int = 10  # epochs; why: see training.networks.train
    min_rel_improvement: float = 1e-3
    noise_density: float = ADIS16448_GYRO_NOISE_DENSITY  # rad/s/√Hz
    noise_density_source: str = "default ADIS16448 datasheet value"
    sample_rate_hz: float = 0.0  # from the training timestamps (filled at run time)
    dqnet_epochs: int = 30
    dqnet_lr: float = 1e-3
    threads: int = 1
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.table_iii not in TABLE_III:
            raise ConfigError(f"unknown Table III row {self.table_iii!r}; choose one of {sorted(TABLE_III)}")
        if not 0.0 < self.validation_fraction < 0.5:
            raise ConfigError(f"validation_fraction must lie in (0, 0.5), got {self.validation_fraction}")
        if self.batch_size < 1 or self.batches_per_epoch < 1 or self.epochs < 0:
            raise ConfigError("batch_size and batches_per_epoch must be ≥ 1, epochs ≥ 0")
        if self.patience < 1:
            raise ConfigError(f"patience must be ≥ 1, got {self.patience}")
        if self.noise_density < 0:
            raise ConfigError(f"noise density must be ≥ 0, got {self.noise_density}")

    @property
    def table_iii_row(self) -> TableIIIRow:
        """The Table III row named by `table_iii`."""
        return TABLE_III[self.table_iii]

    def to_dict(self) -> dict:
        return _jsonable(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """From a stored dict; keys of retired fields (`RETIRED_TRAIN_KEYS`, in older checkpoints) are dropped."""
        return cls(**_from_dict(cls, {k: v for k, v in d.items() if k not in RETIRED_TRAIN_KEYS}))


# fields older checkpoints carry and nothing reads (`stop_when_schedule_done`: the LSTM stage always ends
# when the dropout schedule is done); dropped on load so that those runs still resume
RETIRED_TRAIN_KEYS = frozenset({"stop_when_schedule_done"})


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Enum):
        return x.value
    if hasattr(x, "item") and not isinstance(x, (int, float, str, bool)):
        return x.item()
    return x


def _from_dict(cls, d: dict) -> dict:
    known = {f.name: f for f in fields(cls)}
    unknown = set(d) - set(known)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} keys {sorted(unknown)}")
    out = {}
    for k, v in d.items():
        if isinstance(v, list):
            v = tuple(v)
        out[k] = v
    return out
