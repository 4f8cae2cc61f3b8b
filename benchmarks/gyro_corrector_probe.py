"""A probe, not a product: can a causal dilated CNN gyro corrector (Brossard et al.'s loss on integrated
orientation increments) beat the learned constant bias under the `none` protocol? Trains on the training
flights minus the held-out ones (one thread) and scores each held-out flight whole every `--every` iterations,
three ways under `none`: through the default's learned filter, through its `none` method (the learned filter
on the bias VQF estimates from the constant), and by plain integration (`sins-calibrated`, θ_D / tilt /
heading); and through the learned filter under `gt` (the 2 s bias measured on the corrected gyro); beside the
same with the learned constant (the mean whole-flight bias of the other flights). docs/studies.md, "A gyro
corrector for the IMU alone".

Three settings: the first probe's (`--preset probe`: 32 channels on every layer, increments of 32/128/512
samples, Adam 1e-3, batches of 8 crops of 4,096 samples) and one after Brossard et al.'s published recipe
(`--preset brossard`: channels 16/32/64/128, a learned 3×3 gyro matrix beside the CNN, increments of 16 and 32
samples, AdamW 0.01 with weight decay 0.1 and cosine warm restarts, dropout 0.1, one crop of 16,000 samples
from each training flight per step), and the same with Brossard et al.'s input augmentation (`--preset
brossard-aug`: white noise and a constant offset per crop on the inputs, the targets unchanged). Dilations
1/4/16/64, kernel 7 (2.5 s at 200 Hz), a correction of ±0.01 rad/s per unit output added to the gyro less the
constant. The loss applies sample k's rate over [t_k, t_k+1] (Brossard's convention), the catalogue's filters
it is scored through over (t_k−1, t_k]: one sample apart, which a bias-like correction does not see.

    PYTHONPATH=. .venv/bin/python benchmarks/gyro_corrector_probe.py MH_03_medium,V2_01_easy --steps 400
    PYTHONPATH=. .venv/bin/python benchmarks/gyro_corrector_probe.py MH_01_easy --preset brossard --steps 600
    PYTHONPATH=. .venv/bin/python benchmarks/gyro_corrector_probe.py MH_01_easy --preset brossard-aug --steps 1800 --every 300
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
import torch
from scipy.signal import lfilter
from torch import nn

from service import paths
from service.core import catalogue
from service.core import quaternion as Q
from service.core.alignment import AlignedSequence
from service.core.imu_profile import whole_recording_bias
from service.core.metrics import tilt_heading_deg
from service.core.models import read_card, resolve_model_path
from service.core.segment import WORLD_UP_NONE, Calibration, Protocol, calibrate
from training.networks.windows import load_aligned

TRAIN = ["MH_01_easy", "MH_03_medium", "MH_05_difficult", "V1_02_medium", "V2_01_easy", "V2_03_difficult"]
PRESETS = {
    "probe": {"channels": (32, 32, 32, 32), "horizons": (32, 128, 512), "lr": 1e-3, "weight_decay": 1e-4,
              "crop": 4096, "crops": 8, "matrix": False, "dropout": 0.0, "restarts": False},
    "brossard": {"channels": (16, 32, 64, 128), "horizons": (16, 32), "lr": 1e-2, "weight_decay": 0.1,
                 "crop": 16000, "crops": 0, "matrix": True, "dropout": 0.1, "restarts": True},
}
# Brossard et al.'s input augmentation, which the preset above lacks: white noise on every sample (gyro 8e-5
# rad/s, accelerometer 1e-3 m/s²) and a constant offset per crop, uniform in ±1e-3 on each of the six
# channels, the targets unchanged, so a correction can only cancel an offset it reads from the signals; and
# their schedule's floor, a learning rate of 1e-3 (not 1e-3 × the rate).
PRESETS["brossard-aug"] = {**PRESETS["brossard"], "augment": (8e-5, 1e-3, 1e-3), "eta_min": 1e-3}


class Net(nn.Module):
    """Causal dilated convolutions on (gyro, accel) normalised → a gyro correction; optionally a learned
    3×3 matrix on the gyro less the constant (Brossard's C − I)."""

    def __init__(self, channels, mean, std, constant, matrix, dropout, k=7, dil=(1, 4, 16, 64)):
        super().__init__()
        ch = [6, *channels]
        self.convs = nn.ModuleList([nn.Conv1d(ch[i], ch[i + 1], k, dilation=d) for i, d in enumerate(dil)])
        self.pads = [(k - 1) * d for d in dil]
        self.out = nn.Conv1d(ch[-1], 3, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.act, self.drop = nn.GELU(), nn.Dropout(dropout)
        self.c = nn.Parameter(torch.zeros(3, 3)) if matrix else None
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        self.register_buffer("constant", torch.tensor(constant, dtype=torch.float32))

    def forward(self, g, acc):  # (B, T, 3) each → corrected gyro (B, T, 3)
        x = ((torch.cat([g, acc], -1) - self.mean) / self.std).transpose(1, 2)
        for conv, p in zip(self.convs, self.pads):
            x = self.drop(self.act(conv(nn.functional.pad(x, (p, 0)))))
        w = g - self.constant
        if self.c is not None:
            w = w + w @ self.c.T
        return w + self.out(x).transpose(1, 2) * 0.01


def _qmul(p, q):
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                        pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw], -1)


def _qexp(v):
    th = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.cat([torch.cos(th / 2), torch.sin(th / 2) * v / th], -1)


def _qlog(q):
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return 2 * torch.atan2(s, q[..., :1]) * v / s


def _block_products(e, n):
    """Products over consecutive blocks of n (a power of 2) quaternions of e (B, T, 4)."""
    while n > 1:
        e = _qmul(e[:, 0::2], e[:, 1::2])
        n //= 2
    return e


def loss_fn(net, g, acc, dt, q, horizons):
    """Huber loss (δ 0.005 rad) on the error of the integrated increments over each horizon, in float64."""
    e = _qexp((net(g, acc) * dt[..., None]).double())
    conj = torch.tensor([1.0, -1, -1, -1], dtype=torch.float64)
    loss = 0.0
    for h in horizons:
        t = (e.shape[1] // h) * h
        dq = _block_products(e[:, :t], h)
        n = min(dq.shape[1], q[:, h:t + 1:h].shape[1])
        gt = _qmul(q[:, 0:t:h][:, :n] * conj, q[:, h:t + 1:h][:, :n])
        err = _qlog(_qmul(gt * conj, dq[:, :n])).float()
        loss = loss + nn.functional.huber_loss(err, torch.zeros_like(err), delta=0.005) * 1e6 / len(horizons)
    return loss


@functools.cache
def _default_card():
    return read_card(resolve_model_path("learned-recipe"))


def _scores(a: AlignedSequence, gyro: np.ndarray) -> dict[str, tuple[float, ...]]:
    """θ_D (and tilt / heading for plain integration) of `a` with `gyro` in place of its gyro, no bias."""
    card = _default_card()
    b = AlignedSequence(a.name, a.t_ns, gyro, a.accel_m_s2, a.quat_gt_wxyz, imu=None)
    cal = Calibration(Protocol.NONE, np.zeros(3), WORLD_UP_NONE.copy(), int(a.t_ns[0]), int(a.t_ns[0]))
    out = {}
    for label, (method, gains) in (("learned filter", card.classical), ("none method", card.none_classical),
                                   ("integration", ("sins-calibrated", {}))):
        est = catalogue.run_offline(method, b, 2.0, gains, calibration=cal)
        theta = round(float(np.mean(Q.distance_deg(est, a.quat_gt_wxyz))), 3)
        tilt, heading = (round(float(np.mean(x)), 2) for x in tilt_heading_deg(est, a.quat_gt_wxyz))
        out[label] = (theta, tilt, heading) if label == "integration" else (theta,)
    method, gains = card.classical  # under `gt`: the benchmark's 2 s bias measured on this gyro, as evaluate does
    cal = calibrate(b, Protocol.GT, 2.0, np.asarray(gains["accel_rotvec_rad"], dtype=float),
                    np.reshape(np.asarray(gains["gyro_matrix"], dtype=float), (3, 3)))
    est = catalogue.run_offline(method, b, 2.0, gains, calibration=cal)
    out["learned filter, gt"] = (round(float(np.mean(Q.distance_deg(est, a.quat_gt_wxyz))), 3),)
    return out


def _as_bias(a: AlignedSequence, corrected: np.ndarray, constant: np.ndarray, tau_s: float) -> np.ndarray:
    """The gyro less the constant less the network's correction low-passed causally (first order, τ `tau_s`,
    from no correction): what the network says of the bias, without its sample-to-sample part."""
    base = a.gyro_rad_s - constant
    alpha = float(np.median(np.diff(a.t_ns))) * 1e-9 / tau_s
    return base + lfilter([alpha], [1.0, alpha - 1.0], corrected - base, axis=0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("held", help="comma-separated held-out training flights")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="probe")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--every", type=int, default=100, help="score the held-out flights every N steps")
    ap.add_argument("--bias-tau-s", type=float, default=30.0,
                    help="also score the correction low-passed with this time constant, as a bias")
    ap.add_argument("--save", default=None, help="write the trained network's state here (torch.save)")
    args = ap.parse_args(argv)
    cfg = PRESETS[args.preset]
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    held = args.held.split(",")
    flights = {a.name: a for a in load_aligned(str(paths.euroc_root()), TRAIN)}
    train = [n for n in TRAIN if n not in held]
    constant = np.mean([whole_recording_bias(flights[n]) for n in train], axis=0)
    data = {n: (torch.tensor(a.gyro_rad_s, dtype=torch.float32), torch.tensor(a.accel_m_s2, dtype=torch.float32),
                torch.tensor(np.r_[np.diff(a.t_ns) * 1e-9, np.median(np.diff(a.t_ns)) * 1e-9], dtype=torch.float32),
                torch.tensor(a.quat_gt_wxyz, dtype=torch.float64)) for n, a in flights.items()}
    x = torch.cat([torch.cat(data[n][:2], 1) for n in train])
    net = Net(cfg["channels"], x.mean(0), x.std(0), constant, cfg["matrix"], cfg["dropout"])
    opt = torch.optim.AdamW(net.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    sched = (torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(opt, T_0=600, T_mult=2, eta_min=cfg.get("eta_min", 1e-3 * cfg["lr"]))
             if cfg["restarts"] else None)
    print(f"constant (mrad/s) {np.round(constant * 1e3, 2).tolist()}, preset {args.preset}", flush=True)
    for n in held:
        print(f"held {n}, with the constant: {_scores(flights[n], flights[n].gyro_rad_s - constant)}", flush=True)
    t0 = time.time()
    for step in range(1, args.steps + 1):
        names = [train[rng.integers(len(train))] for _ in range(cfg["crops"])] if cfg["crops"] else train
        crop = min([cfg["crop"], *(len(data[n][0]) - 1 for n in names)])
        batch = []
        for n in names:
            g, acc, dt, q = data[n]
            i = int(rng.integers(0, len(g) - crop))
            g, acc = g[i:i + crop], acc[i:i + crop]
            if "augment" in cfg:
                sg, sa, b0 = cfg["augment"]
                g = g + sg * torch.randn_like(g) + b0 * (2 * torch.rand(3) - 1)
                acc = acc + sa * torch.randn_like(acc) + b0 * (2 * torch.rand(3) - 1)
            batch.append((g, acc, dt[i:i + crop], q[i:i + crop + 1]))
        loss = loss_fn(net, *(torch.stack(col) for col in zip(*batch)), cfg["horizons"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if sched is not None:
            sched.step()
        if step % args.every == 0 or step == args.steps:
            net.eval()
            with torch.no_grad():
                corrected = {n: net(data[n][0][None], data[n][1][None])[0].double().numpy() for n in held}
            net.train()
            res = {n: _scores(flights[n], g) for n, g in corrected.items()}
            print(f"step {step} loss {loss.item():.4f} {time.time() - t0:.0f}s held {res}", flush=True)
            res = {n: _scores(flights[n], _as_bias(flights[n], g, constant, args.bias_tau_s)) for n, g in corrected.items()}
            print(f"step {step} as a bias (τ {args.bias_tau_s:g} s) held {res}", flush=True)
    if args.save:
        torch.save({"state": net.state_dict(), "preset": args.preset, "held": held}, args.save)


if __name__ == "__main__":
    main()
