"""OriNet (Esfahani et al., RA-L 2020, Fig. 2 and Table II) in PyTorch, and its checkpoint format.

Two modules, both exportable with `torch.onnx.export` (no data-dependent Python control flow; the
gyro noise layer and dropout act only in train mode):

`OriNet.forward(gyro_t, gyro_prev, dt_s, q_prev, accel=None) -> dq`
    gyro_t (B, N, 3) rad/s = ŵ_t, the gyro sample at step t of the window;
    gyro_prev (B, N, 3) rad/s = ŵ_{t−1}; dt_s (B, N, 1) s = T_t = t_ns[t] − t_ns[t−1] (× 1e-9);
    q_prev (B, 4) = Q_{s−1}, the state just before the window, [w, x, y, z];
    accel (B, N, 3) m/s², only when `cfg.use_accel`.
    Returns dq (B, N, 4): the additive increments ΔQ_t = Q_t − Q_{t−1} of the N steps, physical units.
    Inside: the training-time noise layer on both gyro inputs (the same noise draw for a sample in
    both, since ŵ_{t−1} of step t is ŵ_t of step t−1), input scaling, four bidirectional LSTM channels
    (ŵ_t, ŵ_{t−1}, T, Q_{s−1} repeated along the window; a fifth for accel), slow fusion by
    concatenation, two bidirectional LSTMs, time-distributed dense fc_units → 4 (tanh between),
    target un-scaling. Dropout after the channel stage and after each fused LSTM (`set_dropout`).
    Then the model variant (`cfg.variant`, a class of `training.networks.variants`) turns that output into the
    increments: `paper` returns it as is; `residual` adds the exact gyro-integration increments to it
    (the last dense layer initialised at zero); `tilt` adds integration with accelerometer tilt
    feedback (world up = +z of the state's frame). The variant also adds its own layers or buffers.

`DQNet.forward(dq_estimates) -> dq`
    dq_estimates (B, N, 4): the N estimates one state collected; estimate i (index i−1) comes from the
    window in which the sample sits at position N+1−i (index 0: the oldest window, where the step is
    the window's last; index N−1: the newest, where it is the first). Dense dqnet_units → 4 over the
    flattened N·4 (tanh between), in scaled units. With `cfg.dqnet_residual`, the output is the
    average of the estimates plus the MLP, its last layer zero at init.

Gates (eqs. 6–7): `aggregate(dq_estimates, dq_net, gate, w1, w2)`; w1, w2 from `fit_gate_weights`.

Checkpoint (`save_checkpoint` / `load_checkpoint`): one `torch.save` file holding the model config,
the training config (plain dict), both state dicts and `state`, a dict with at least
`gate_weights` {w1, w2}, `gate_default`, `training` {sequences, validation, epochs, minutes, seed,
noise_density}; training adds what `--resume` needs (optimizer, scheduler, history, RNG).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from service.core.gates import Gate
from service.errors import ConfigError, ModelError
from training.config import ModelConfig
from training.networks.variants import variant_for

CHECKPOINT_FORMAT = "orinet-checkpoint"
CHECKPOINT_VERSION = 1


# ---------------------------------------------------------------------------------------------
# the networks


def _as_buffer(values, shape=None) -> torch.Tensor:
    t = torch.tensor(np.asarray(values, dtype=np.float32))
    return t.reshape(shape) if shape is not None else t


class OriNet(nn.Module):
    """The LSTM part of OriNet (Loss1): a window of N steps → N additive increments. See module doc."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.window_n = cfg.window_n
        self.variant = variant_for(cfg.variant)
        self.use_accel = cfg.use_accel
        self.noise_std_rad_s = float(cfg.noise_std_rad_s)
        h = cfg.lstm_in_units
        self.lstm_gyro_t = nn.LSTM(3, h, batch_first=True, bidirectional=True)
        self.lstm_gyro_prev = nn.LSTM(3, h, batch_first=True, bidirectional=True)
        self.lstm_dt = nn.LSTM(1, h, batch_first=True, bidirectional=True)
        self.lstm_q = nn.LSTM(4, h, batch_first=True, bidirectional=True)
        channels = 4
        if cfg.use_accel:
            self.lstm_accel = nn.LSTM(3, h, batch_first=True, bidirectional=True)
            channels = 5
        h1, h2 = cfg.lstm_fused_units
        self.lstm_fused1 = nn.LSTM(channels * 2 * h, h1, batch_first=True, bidirectional=True)
        self.lstm_fused2 = nn.LSTM(2 * h1, h2, batch_first=True, bidirectional=True)
        self.drop_channels = nn.Dropout(cfg.dropout)
        self.drop_fused1 = nn.Dropout(cfg.dropout)
        self.drop_fused2 = nn.Dropout(cfg.dropout)
        self.fc1 = nn.Linear(2 * h2, cfg.fc_units)
        self.fc2 = nn.Linear(cfg.fc_units, 4)
        self.variant.build(self)
        self.register_buffer("gyro_mean", _as_buffer(cfg.gyro_mean_rad_s))
        self.register_buffer("gyro_std", _as_buffer(cfg.gyro_std_rad_s))
        self.register_buffer("dt_mean", _as_buffer([cfg.dt_mean_s]))
        self.register_buffer("dt_std", _as_buffer([cfg.dt_std_s]))
        self.register_buffer("q_mean", _as_buffer(cfg.q_mean))
        self.register_buffer("q_std", _as_buffer(cfg.q_std))
        self.register_buffer("accel_mean", _as_buffer(cfg.accel_mean_m_s2))
        self.register_buffer("accel_std", _as_buffer(cfg.accel_std_m_s2))
        self.register_buffer("dq_scale", _as_buffer(cfg.dq_scale))

    def set_dropout(self, p: float) -> None:
        """Set the dropout probability of every dropout layer (the training schedule)."""
        if not 0.0 <= p < 1.0:
            raise ConfigError(f"dropout must lie in [0, 1), got {p}")
        for m in (self.drop_channels, self.drop_fused1, self.drop_fused2):
            m.p = float(p)

    @property
    def dropout(self) -> float:
        return float(self.drop_channels.p)

    def channel_lstms(self) -> dict[str, nn.LSTM]:
        out = {"gyro_t": self.lstm_gyro_t, "gyro_prev": self.lstm_gyro_prev, "dt": self.lstm_dt, "q": self.lstm_q}
        if self.use_accel:
            out["accel"] = self.lstm_accel
        return out

    def forward(
        self,
        gyro_t: torch.Tensor,
        gyro_prev: torch.Tensor,
        dt_s: torch.Tensor,
        q_prev: torch.Tensor,
        accel: torch.Tensor | None = None,
    ) -> torch.Tensor:
        n = self.window_n
        if self.training and self.noise_std_rad_s > 0:
            # one draw per sample of the N+1 the window touches: gyro_prev[:, t] is gyro_t[:, t−1]
            noise = torch.randn(gyro_t.shape[0], n + 1, 3, dtype=gyro_t.dtype, device=gyro_t.device)
            noise = noise * self.noise_std_rad_s
            gyro_t = gyro_t + noise[:, 1:]
            gyro_prev = gyro_prev + noise[:, :-1]
        g_t = (gyro_t - self.gyro_mean) / self.gyro_std
        g_p = (gyro_prev - self.gyro_mean) / self.gyro_std
        d_t = (dt_s - self.dt_mean) / self.dt_std
        q_s = ((q_prev - self.q_mean) / self.q_std).unsqueeze(1).expand(-1, n, -1)
        feats = [
            self.lstm_gyro_t(g_t)[0],
            self.lstm_gyro_prev(g_p)[0],
            self.lstm_dt(d_t)[0],
            self.lstm_q(q_s)[0],
        ]
        if self.use_accel:
            if accel is None:
                raise ModelError("this model was built with use_accel=True: pass accel (B, N, 3) m/s²")
            feats.append(self.lstm_accel((accel - self.accel_mean) / self.accel_std)[0])
        x = self.drop_channels(torch.cat(feats, dim=-1))  # slow fusion: concatenation
        x = self.drop_fused1(self.lstm_fused1(x)[0])
        x = self.drop_fused2(self.lstm_fused2(x)[0])
        dq = self.fc2(torch.tanh(self.fc1(x))) * self.dq_scale
        return self.variant.increments(self, dq, gyro_prev, dt_s, q_prev, accel)


class DQNet(nn.Module):
    """ΔQ_Net (Loss2): the N estimates of one state → one increment. See module doc."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.window_n = cfg.window_n
        self.residual = bool(cfg.dqnet_residual)
        self.fc1 = nn.Linear(cfg.window_n * 4, cfg.dqnet_units)
        self.fc2 = nn.Linear(cfg.dqnet_units, 4)
        if self.residual:
            nn.init.zeros_(self.fc2.weight)
            nn.init.zeros_(self.fc2.bias)
        self.register_buffer("dq_scale", _as_buffer(cfg.dq_scale))

    def forward(self, dq_estimates: torch.Tensor) -> torch.Tensor:
        x = torch.flatten(dq_estimates / self.dq_scale, 1)
        out = self.fc2(torch.tanh(self.fc1(x))) * self.dq_scale
        if self.residual:
            out = out + dq_estimates.mean(dim=1)
        return out


def build_model(cfg: ModelConfig) -> tuple[OriNet, DQNet]:
    """Both networks of a config (fresh weights; seed torch first for reproducibility)."""
    return OriNet(cfg), DQNet(cfg)


# ---------------------------------------------------------------------------------------------
# gates


def aggregate(dq_estimates, dq_net_out, gate: Gate | str, w1: float = 1.0, w2: float = 1.0):
    """The final increment of a state from its N estimates (B, N, 4) and ΔQ_Net's output (B, 4).

    average: mean of the estimates (eq. 6 without ζ); dq_net: ΔQ_Net's output;
    weighting: (w1·ΔQ_avg + w2·ΔQ_net)/(w1 + w2) (eq. 7). Works on numpy arrays and tensors.
    """
    gate = Gate.parse(gate)
    avg = dq_estimates.mean(1) if isinstance(dq_estimates, torch.Tensor) else np.mean(dq_estimates, axis=1)
    if gate is Gate.AVERAGE:
        return avg
    if gate is Gate.DQ_NET:
        return dq_net_out
    if w1 + w2 <= 0:
        raise ConfigError(f"gate weights must have a positive sum, got w1={w1}, w2={w2}")
    return (w1 * avg + w2 * dq_net_out) / (w1 + w2)


def fit_gate_weights(dq_avg: np.ndarray, dq_net: np.ndarray, dq_target: np.ndarray) -> tuple[float, float]:
    """w1, w2 of the weighting gate, fit on training states by closed-form least squares.

    With α = w2/(w1 + w2), ΔQ_w = ΔQ_avg + α·(ΔQ_net − ΔQ_avg); the α minimising the MSE against the
    targets is <ΔQ_net − ΔQ_avg, ΔQ − ΔQ_avg> / ‖ΔQ_net − ΔQ_avg‖², clipped to [0, 1].
    Returned normalised: w1 = 1 − α, w2 = α. Arrays (M, 4).
    """
    a = np.asarray(dq_avg, dtype=float)
    d = np.asarray(dq_net, dtype=float) - a
    y = np.asarray(dq_target, dtype=float) - a
    den = float(np.sum(d * d))
    alpha = 0.5 if den <= 0 else float(np.clip(np.sum(d * y) / den, 0.0, 1.0))
    return 1.0 - alpha, alpha


# ---------------------------------------------------------------------------------------------
# checkpoints


def save_checkpoint(
    path: str | os.PathLike,
    model: OriNet,
    dqnet: DQNet,
    cfg: ModelConfig,
    train_cfg: dict,
    state: dict,
) -> None:
    """Write a self-contained checkpoint (atomically: temp file, then rename).

    train_cfg: the TrainConfig as a plain dict. state: see the module docstring (gate_weights,
    gate_default, training, and anything `--resume` needs).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": cfg.to_dict(),
        "train_config": dict(train_cfg),
        "model_state": model.state_dict(),
        "dqnet_state": dqnet.state_dict(),
        "state": state,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> tuple[OriNet, DQNet, ModelConfig, dict, dict]:
    """Rebuild (model, dqnet, model config, training config dict, state dict) from a checkpoint.

    Both networks come back in eval mode. Raises ModelError on a missing or foreign file.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"checkpoint {path} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not our checkpoint"
        raise ModelError(f"checkpoint {path} cannot be read: {exc}") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(f"{path} is not an OriNet checkpoint (no format tag {CHECKPOINT_FORMAT!r})")
    if blob.get("version") != CHECKPOINT_VERSION:
        raise ModelError(f"{path}: checkpoint version {blob.get('version')} is not supported (want {CHECKPOINT_VERSION})")
    cfg = ModelConfig.from_dict(blob["model_config"])
    model, dqnet = build_model(cfg)
    try:
        model.load_state_dict(blob["model_state"])
        dqnet.load_state_dict(blob["dqnet_state"])
    except RuntimeError as exc:
        raise ModelError(f"{path}: weights do not match the stored model config: {exc}") from None
    model.eval()
    dqnet.eval()
    return model, dqnet, cfg, dict(blob["train_config"]), dict(blob["state"])
