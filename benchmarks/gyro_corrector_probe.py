"""A probe, not a product: can a causal dilated CNN gyro corrector (Brossard et al.'s loss on integrated
orientation increments) in front of the default's learned filter beat the learned constant bias under
the `none` protocol? Trains on the training flights minus the held-out ones (one thread), scores each
held-out flight whole through the filter every 250 iterations (docs/results.md, "The `none` protocol").

    PYTHONPATH=. .venv/bin/python benchmarks/gyro_corrector_probe.py MH_03_medium,V2_01_easy 400
"""
import sys
import time

import numpy as np
import torch
from torch import nn

torch.set_num_threads(1)
from service import paths
from service.core import catalogue
from service.core import quaternion as Q
from service.core.alignment import AlignedSequence
from service.core.models import read_card, resolve_model_path
from service.core.segment import WORLD_UP_NONE, Calibration, Protocol
from training.networks.windows import load_aligned

ROOT = str(paths.euroc_root())
TRAIN = ["MH_01_easy", "MH_03_medium", "MH_05_difficult", "V1_02_medium", "V2_01_easy", "V2_03_difficult"]
held = sys.argv[1].split(",")
epochs = int(sys.argv[2]) if len(sys.argv) > 2 else 300
tr_names = [n for n in TRAIN if n not in held]
al = {a.name: a for a in load_aligned(ROOT, TRAIN)}
card = read_card(resolve_model_path("learned-recipe"))
b_const = card.no_rest_bias_rad_s if card.no_rest_bias_rad_s is not None else None
# the constant from the training flights only (leave-out honest)
from service.core.segment import closed_form_bias

bc = np.mean([closed_form_bias(al[n], (al[n].t_ns[-1]-al[n].t_ns[0])*1e-9) for n in tr_names], axis=0)
print("constant", bc*1e3, flush=True)

def tens(a):
    g = torch.tensor(a.gyro_rad_s, dtype=torch.float32)
    acc = torch.tensor(a.accel_m_s2, dtype=torch.float32)
    dt = torch.tensor(np.r_[np.diff(a.t_ns)*1e-9, 0.005], dtype=torch.float32)
    q = torch.tensor(a.quat_gt_wxyz, dtype=torch.float32)
    return g, acc, dt, q

data = {n: tens(al[n]) for n in TRAIN}

class Net(nn.Module):
    def __init__(s, c=32, k=7, dil=(1, 4, 16, 64)):
        super().__init__()
        cin = 6
        s.pads = []
        s.convs = nn.ModuleList()
        for d in dil:
            s.convs.append(nn.Conv1d(cin, c, k, dilation=d)); s.pads.append((k-1)*d); cin = c
        s.out = nn.Conv1d(c, 3, 1)
        s.act = nn.GELU()
        nn.init.zeros_(s.out.weight); nn.init.zeros_(s.out.bias)
    def forward(s, x):  # x (B, 6, T)
        h = x
        for conv, p in zip(s.convs, s.pads):
            h = s.act(conv(nn.functional.pad(h, (p, 0))))
        return s.out(h) * 0.01  # rad/s

MEAN_A = torch.tensor([0, 0, 9.81])
def feats(g, acc):
    return torch.cat([g, acc / 9.81], -1).transpose(-1, -2)

def qmul(p, q):
    pw, px, py, pz = p.unbind(-1); qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([pw*qw-px*qx-py*qy-pz*qz, pw*qx+px*qw+py*qz-pz*qy, pw*qy-px*qz+py*qw+pz*qx, pw*qz+px*qy-py*qx+pz*qw], -1)
def qexp(v):
    th = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.cat([torch.cos(th/2), torch.sin(th/2)*v/th], -1)
def qconj(q):
    return q * torch.tensor([1., -1, -1, -1])
def qlog_vec(q):
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]; s = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return 2*torch.atan2(s, q[..., :1]) * v / s

def block_prod(e, L):
    # e (B, T, 4), T divisible by L (power of 2): products over consecutive blocks of L
    while L > 1:
        e = qmul(e[:, 0::2], e[:, 1::2]); L //= 2
    return e

HORIZONS = [32, 128, 512]
def loss_fn(net, g, acc, dt, q):
    corr = net(feats(g, acc)).transpose(1, 2)  # (B,T,3)
    w = g - torch.tensor(bc, dtype=torch.float32) + corr
    e = qexp(w * dt[..., None])
    loss = 0.
    for H in HORIZONS:
        T = (e.shape[1] // H) * H
        dq = block_prod(e[:, :T], H)  # (B, T/H, 4) increments k*H -> (k+1)*H
        q0 = q[:, 0:T:H]; q1 = q[:, H:T+1:H]
        n = min(q1.shape[1], dq.shape[1])
        dgt = qmul(qconj(q0[:, :n]), q1[:, :n])
        err = qlog_vec(qmul(qconj(dgt), dq[:, :n]))
        loss = loss + nn.functional.huber_loss(err / (H * 0.005), torch.zeros_like(err), delta=0.005) 
    return loss

net = Net()
opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
rng = np.random.default_rng(0)
CROP, B = 4096, 8
def corrected_gyro(net, a):
    with torch.no_grad():
        g, acc, _, _ = data[a.name] if a.name in data else tens(a)
        corr = net(feats(g, acc)[None])[0].T.numpy().astype(float)
    return a.gyro_rad_s - bc + corr

method, gains = card.classical
def score(a, gyro):
    b = AlignedSequence(a.name, a.t_ns, gyro, a.accel_m_s2, a.quat_gt_wxyz, imu=None)
    cal = Calibration(Protocol.NONE, np.zeros(3), WORLD_UP_NONE.copy(), int(a.t_ns[0]), int(a.t_ns[0]))
    est = catalogue.run_offline(method, b, 2.0, gains, calibration=cal)
    return float(np.mean(Q.distance_deg(est, a.quat_gt_wxyz)))

for n in held:
    print("held", n, "constant:", round(score(al[n], al[n].gyro_rad_s - bc), 3), flush=True)
t0 = time.time()
for ep in range(1, epochs+1):
    net.train()
    batch = []
    for _ in range(B):
        n = tr_names[rng.integers(len(tr_names))]
        g, acc, dt, q = data[n]
        i = rng.integers(0, len(g) - CROP - 1)
        batch.append((g[i:i+CROP], acc[i:i+CROP], dt[i:i+CROP], q[i:i+CROP+1]))
    g, acc, dt, q = (torch.stack(x) for x in zip(*batch))
    # augmentation: none for now
    loss = loss_fn(net, g, acc, dt, q)
    opt.zero_grad(); loss.backward(); opt.step()
    if ep % 250 == 0 or ep == epochs:
        net.eval()
        s = {n: round(score(al[n], corrected_gyro(net, al[n])), 3) for n in held}
        print(f"ep {ep} loss {loss.item():.5f} held {s} {time.time()-t0:.0f}s", flush=True)
