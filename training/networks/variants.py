"""OriNet's model variants as classes: each knows its graph, its export inputs and its card fields.

A variant decides how the LSTM part of OriNet (`training.networks.model.OriNet`) turns the output of its LSTM
stack into a window's N increments, which inputs its `lstm.onnx` takes, and what it writes on the model
card. `OriNet` asks its variant (`variant_for(cfg.variant)`) while it is built and in `forward`;
`export.onnx_export` asks it for the input names, the card fields and the card's notes. What the
torch-free service knows of a variant (inputs, accelerometer, world up, the card's `model_config`
fields it reads) is its spec, `service.core.models.VARIANT_SPECS`, which each class here points at.

- `paper` (`PaperVariant`): the LSTM stack regresses ΔQ_t directly (the paper).
- `residual` (`ResidualVariant`): dq = exact gyro-integration increment + the LSTM output, the last
  dense layer initialised at zero. The physics uses `gyro_prev` (the sample k is held over the step
  k → k+1, as in `service.core.quaternion.integrate_gyro(q0, gyro[:-1], dt)`), unrolled over the N steps
  from normalize(Q_{s−1}): q_t = normalize(q_{t−1} ⊗ exp(ŵ_{t−1}·T_t)), increment q_t − q_{t−1}, where
  the first increment is taken against the given Q_{s−1} itself (so a slightly non-unit running state
  is pulled back to unit norm): `integration_increments`.
- `tilt` (`TiltVariant`): as `residual`, with the accelerometer tilt feedback of `tilt_increments` added
  to the rate of every step (learned accelerometer alignment R_a, gain k, gate σ: `training.filters.tilt`); the
  world up is +z of the state's frame (the engine's caller rotates the frame: `service.workflows.model_runs`). Its
  LSTM correction stays at its zero initialisation (fitted, not trained: `orinet train --variant tilt`).

Adding a variant: a `Variant` member and its `VariantSpec` in `service/core/models.py`, a subclass here
registered in `VARIANTS`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import nn

from service.core.models import VARIANT_SPECS, Variant, VariantSpec
from service.errors import ConfigError

if TYPE_CHECKING:
    from training.config import ModelConfig
    # not `training.networks.model`, which imports this module: the networks a variant is handed (`OriNet`, `DQNet`)
    # are typed as the `nn.Module`s they are, so there is no import circle, not even a type-only one
    # (tests/test_layers.py)


# ---------------------------------------------------------------------------------------------
# the physics paths: quaternion maths in torch (same conventions as service.core.quaternion)


def quat_multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product p ⊗ q, [..., 4] wxyz."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        dim=-1,
    )


def quat_exp_rotvec(rotvec: torch.Tensor) -> torch.Tensor:
    """exp of a rotation vector (rad) [..., 3] → unit quaternion [..., 4]; Taylor series near 0."""
    angle = torch.sqrt((rotvec * rotvec).sum(-1, keepdim=True))
    half = 0.5 * angle
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    k = torch.where(small, 0.5 - angle * angle / 48.0 + angle**4 / 3840.0, torch.sin(half) / safe)
    return torch.cat([torch.cos(half), rotvec * k], dim=-1)


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    return q / torch.sqrt((q * q).sum(-1, keepdim=True))


def integration_increments(gyro_rad_s: torch.Tensor, dt_s: torch.Tensor, q_prev: torch.Tensor) -> torch.Tensor:
    """Exact strapdown increments over a window, unrolled: (B, N, 3), (B, N, 1), (B, 4) → (B, N, 4).

    q_0 = normalize(q_prev); q_t = normalize(q_{t−1} ⊗ exp(gyro_t·dt_t)); increment_1 = q_1 − q_prev,
    increment_t = q_t − q_{t−1}. `gyro_rad_s[:, t]` is the rate held over step t (the caller passes
    ŵ_{t−1}).
    """
    dq_rot = quat_exp_rotvec(gyro_rad_s * dt_s)
    q = quat_normalize(q_prev)
    last = q_prev
    out = []
    for t in range(gyro_rad_s.shape[1]):
        q = quat_normalize(quat_multiply(q, dq_rot[:, t]))
        out.append(q - last)
        last = q
    return torch.stack(out, dim=1)


def tilt_increments(
    gyro_rad_s: torch.Tensor,
    dt_s: torch.Tensor,
    q_prev: torch.Tensor,
    accel_m_s2: torch.Tensor,
    align: torch.Tensor,
    gain_rad_s: float,
    sigma_m_s2: float,
    gravity_m_s2: float,
) -> torch.Tensor:
    """`integration_increments` with accelerometer tilt feedback, world up = +z of the state's frame.

    ā = mean over the window of align·accel (align (3, 3) the learned R_a), gate
    k_eff = gain·exp(−((|ā| − g)/σ)²); per step ω_t = gyro_t + k_eff·(ā/|ā| × v̂_{t−1}) with
    v̂ = R(q_{t−1})ᵀ·[0, 0, 1] the up seen from the body, then the exact increment as in
    `integration_increments`. (B, N, 3), (B, N, 1), (B, 4), (B, N, 3) → (B, N, 4).

    A mirror, in torch, of the reference sins-tilt recursion (`service.core.integrators.TiltCorrectedIntegrator`,
    its loop `service.core.tilt_kernel.steps_python`) with no low-pass (τ = 0) fed the window's mean ā, the
    world up +z and the gyro already corrected: pinned to it to rounding over a window by
    tests/test_tilt_reference.py (`test_the_tilt_variants_graph_is_the_reference_recursion_over_a_window`); the
    exported graph in the engine is pinned to `training.filters.tilt.tilt_filter` (the reference streamer fed ā) by
    tests/test_tilt.py (`test_shipped_tilt_model_in_the_engine_is_the_surrogate_filter_on_euroc`, EuRoC data).
    """
    a = (accel_m_s2 @ align.T).mean(dim=1)  # (B, 3)
    a_norm = torch.sqrt((a * a).sum(-1, keepdim=True)).clamp_min(1e-9)
    k_eff = gain_rad_s * torch.exp(-(((a_norm - gravity_m_s2) / sigma_m_s2) ** 2))
    a_dir = a / a_norm
    q = quat_normalize(q_prev)
    last = q_prev
    out = []
    for t in range(gyro_rad_s.shape[1]):
        w, x, y, z = q.unbind(-1)
        v = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=-1)
        omega = gyro_rad_s[:, t] + k_eff * torch.linalg.cross(a_dir, v)
        q = quat_normalize(quat_multiply(q, quat_exp_rotvec(omega * dt_s[:, t])))
        out.append(q - last)
        last = q
    return torch.stack(out, dim=1)


def rotation_matrix(rotvec) -> np.ndarray:
    """Rotation vector (rad) → (3, 3) float32 matrix (scipy's `Rotation.from_rotvec`)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix().astype(np.float32)


# ---------------------------------------------------------------------------------------------
# the variants


class ModelVariant:
    """One model variant (see the module docstring). Subclasses set `name` and `notes`, and override
    `build`, `increments` and `randomize_correction` where they differ from the paper's graph."""

    name: ClassVar[Variant]
    notes: ClassVar[str]  # the model card's notes open with this (`export.onnx_export.card_notes`)

    @property
    def spec(self) -> VariantSpec:
        """The torch-free facts of this variant (`service.core.models.VARIANT_SPECS`)."""
        return VARIANT_SPECS[self.name]

    def build(self, net: nn.Module) -> None:
        """The variant's part of `OriNet.__init__`, after the common layers and before the scaling buffers.
        With a physics path the LSTM stack's last dense layer starts at zero (the correction is zero)."""
        if self.spec.physics_path:
            nn.init.zeros_(net.fc2.weight)
            nn.init.zeros_(net.fc2.bias)

    def increments(self, net: nn.Module, lstm_dq: torch.Tensor, gyro_prev: torch.Tensor, dt_s: torch.Tensor,
                   q_prev: torch.Tensor, accel: torch.Tensor | None) -> torch.Tensor:
        """The window's increments (B, N, 4) from the LSTM stack's output `lstm_dq` (B, N, 4), both in
        physical units; the other arguments as `OriNet.forward` takes them."""
        return lstm_dq

    def randomize_correction(self, model: nn.Module, dqnet: nn.Module) -> None:
        """For a randomly initialised model (`export.onnx_export.export_random_model`): move layers that
        start at zero off zero where the learned part would otherwise vanish. Nothing by default."""

    def export_inputs(self, cfg: ModelConfig) -> list[str]:
        """The input names of lstm.onnx, in `OriNet.forward`'s order (`accel` last, when used)."""
        return self.spec.inputs(cfg.use_accel)

    def card_fields(self, cfg: ModelConfig) -> dict:
        """The model card fields this variant decides: `variant` and `inputs` (`notes` opens with `notes`)."""
        return {"variant": self.name.value, "inputs": self.export_inputs(cfg)}


class PaperVariant(ModelVariant):
    """`paper`: the LSTM stack regresses ΔQ_t directly."""

    name = Variant.PAPER
    notes = (
        "OriNet (Esfahani et al., RA-L 2020) exported from a PyTorch checkpoint. "
        "The gyro goes in as recorded, so the network may have learned this IMU's typical bias; "
        "the GA finds what remains."
    )


class ResidualVariant(ModelVariant):
    """`residual`: exact gyro-integration increments + the LSTM's correction (zero at init)."""

    name = Variant.RESIDUAL
    notes = PaperVariant.notes

    def increments(self, net, lstm_dq, gyro_prev, dt_s, q_prev, accel):
        return lstm_dq + integration_increments(gyro_prev, dt_s, q_prev)

    def randomize_correction(self, model, dqnet):
        """The weights of the last layers of the LSTM stack and of ΔQ_Net drawn from N(0, 0.1²)."""
        with torch.no_grad():
            for layer in (model.fc2, dqnet.fc2):
                layer.weight.normal_(0.0, 0.1)


class TiltVariant(ModelVariant):
    """`tilt`: integration with accelerometer tilt feedback + the LSTM's correction, which stays zero."""

    name = Variant.TILT
    notes = (
        "OriNet graph, variant tilt: exact gyro integration with accelerometer tilt feedback inside the graph "
        "(learned accelerometer alignment R_a and gains k, σ: model_config), plus the LSTM correction, which is "
        "zero (not trained). The world up is +z of the state's frame: the engine turns a session's frame to "
        "its up (EngineSession.set_world_up; the calibration measures it), else give the initial quaternion "
        "in a frame whose z is up. The gyro goes in bias-corrected (GA or closed form)."
    )

    def build(self, net):
        super().build(net)
        # a buffer of this variant only, so that checkpoints of the other variants keep their keys
        net.register_buffer("accel_align", torch.from_numpy(rotation_matrix(net.cfg.accel_align_rotvec_rad)))

    def increments(self, net, lstm_dq, gyro_prev, dt_s, q_prev, accel):
        cfg = net.cfg
        return lstm_dq + tilt_increments(gyro_prev, dt_s, q_prev, accel, net.accel_align, cfg.tilt_gain_rad_s,
                                         cfg.tilt_sigma_m_s2, cfg.gravity_m_s2)


VARIANTS: dict[Variant, ModelVariant] = {v.name: v for v in (PaperVariant(), ResidualVariant(), TiltVariant())}


def variant_for(name: str) -> ModelVariant:
    """The variant class instance named `name` (a `ModelConfig.variant`); ConfigError otherwise."""
    try:
        return VARIANTS[Variant(name)]
    except ValueError:
        raise ConfigError(f"unknown variant {name!r}; choose one of {[v.value for v in Variant]}") from None
