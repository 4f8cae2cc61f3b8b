"""OriNet training procedure: Loss1 with the large-to-small dropout schedule, then ΔQ_Net (Loss2) and the
weighting gate. Run from the CLI:

    .venv/bin/orinet train --preset compact --data ../shared/data/euroc --out runs/compact-paper \
        --max-minutes 45 --seed 0

`train_run` reads top to bottom, one function per stage: `start_run` (or `resume_run`: the data, the
gyro noise σ, the scaling constants, the networks), `lstm_stage`, `dqnet_stage`, `gate_stage`,
`finish_run` (checkpoints and report) and, with `eval_test`, `score_test_split`. A `Run` carries what
the stages share.

Stages (documented choices):
1. LSTM stage (Loss1 = MSE over all N steps of a window, in target-scaled units ΔQ/dq_scale).
   Adam; batches of windows drawn at random from the training windows with a random Q → −Q flip per
   window; an "epoch" is `batches_per_epoch` batches (see TrainConfig), then a validation pass over all
   validation windows (no flip, eval mode). Dropout starts at 0.25 and drops by 0.05 each time the
   validation loss has not improved (by more than `min_rel_improvement`, relative) for `patience`
   epochs, down to 0 (the paper's Sec. III-B). The paper waits P = 400 epochs; our compact budget of
   ~40 min at ~7 s an epoch allows ~330 epochs for 6 plateaus (0.25 … 0), so P = 10: ten epochs are
   ~200k windows, about 1.6 passes over the ~128k training windows without improvement — long enough
   not to react to the epoch-to-epoch noise of the validation loss, short enough that the schedule can
   reach dropout 0 within the budget. The learning rate falls with the dropout
   level, geometrically to lr·lr_min_factor at dropout 0. The stage ends when the schedule is done
   (dropout 0 and another P epochs without improvement), at `epochs`, or when the time budget of this
   stage (`max_minutes` less a reserve of 12 % for stage 2) is spent; the best-validation weights are
   kept.
2. ΔQ_Net stage, after (not alternating with) the LSTM stage, the LSTM frozen at its best weights: one
   teacher-forced pass over all training and validation windows gives each state its N estimates
   (`training.networks.windows.dqnet_pairs`); ΔQ_Net is trained on them with Loss2 = MSE (scaled units), the
   epoch with the best validation Loss2 kept. Sequential training keeps the two losses from competing
   for the LSTM's weights and matches the engine, which feeds ΔQ_Net the LSTM's outputs.
3. Weighting gate: w1, w2 by closed-form least squares on the training states
   (`training.networks.model.fit_gate_weights`).
Checkpoints `best.pt` (best validation Loss1, then completed with ΔQ_Net and the gate) and `last.pt`
(every epoch, with optimizer/scheduler/RNG for `--resume`) live in the run directory, with
`report.json` / `report.png` (`training.report`). A checkpoint's `stage` is `lstm` until stage 3 is
done, then `done` (export refuses the former). After the choices are made, the test split's
teacher-forced Table IV goes into the report (`--no-eval-test` skips it).
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from service.core import metrics
from service.core.alignment import AlignedSequence
from service.core.gates import Gate
from service.core.models import Variant
from service.errors import ConfigError
from training.config import (
    PAPER_DROPOUT_START,
    PAPER_DROPOUT_STEP,
    PAPER_TABLE_IV_ORINET5,
    ModelConfig,
    TrainConfig,
    model_config,
)
from training.networks.model import (
    DQNet,
    OriNet,
    aggregate,
    build_model,
    fit_gate_weights,
    load_checkpoint,
    save_checkpoint,
)
from training.networks.windows import (
    WindowSet,
    dqnet_pairs,
    fit_scaling,
    load_aligned,
    read_split,
    sensor_noise_density,
    split_train_validation,
    training_names,
)

STAGE2_RESERVE = 0.12  # fraction of max_minutes kept for the ΔQ_Net stage
# states per Adam step of the ΔQ_Net stage (Loss2): ΔQ_Net is a small two-layer MLP, so a large batch is
# cheap, and an epoch over EuRoC's ~120k training states is ~120 steps
DQNET_BATCH_SIZE = 1024


# ---------------------------------------------------------------------------------------------
# the dropout schedule


@dataclass
class DropoutScheduler:
    """From large to small dropout (Sec. III-B).

    `update(val_loss, epoch)` after each epoch: an improvement is val < best·(1 − min_rel_improvement);
    after `patience` epochs in a row without one, the dropout falls by `step` (never below `minimum`)
    and the count restarts; once at the minimum, a further `patience` epochs without improvement set
    `done`. `steps` records (epoch, new dropout).
    """

    start: float = PAPER_DROPOUT_START
    step: float = PAPER_DROPOUT_STEP
    patience: int = 6
    min_rel_improvement: float = 0.0
    minimum: float = 0.0
    p: float = field(init=False)
    best: float = field(init=False, default=math.inf)
    bad_epochs: int = field(init=False, default=0)
    done: bool = field(init=False, default=False)
    steps: list = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        if self.patience < 1 or self.step <= 0 or self.start < self.minimum:
            raise ConfigError(f"bad dropout schedule: start {self.start}, step {self.step}, patience {self.patience}")
        self.p = float(self.start)

    def update(self, val_loss: float, epoch: int) -> bool:
        """Feed one epoch's validation loss; True when the dropout changed."""
        if val_loss < self.best * (1.0 - self.min_rel_improvement):
            self.best = float(val_loss)
            self.bad_epochs = 0
            return False
        self.bad_epochs += 1
        if self.bad_epochs < self.patience:
            return False
        self.bad_epochs = 0
        if self.p > self.minimum + 1e-9:
            self.p = max(self.minimum, round(self.p - self.step, 10))
            self.steps.append((int(epoch), self.p))
            return True
        self.done = True
        return False

    @property
    def level(self) -> int:
        """Number of reductions so far (0 at the start)."""
        return len(self.steps)

    @property
    def levels(self) -> int:
        """Number of reductions from start to minimum."""
        return round((self.start - self.minimum) / self.step)

    def state_dict(self) -> dict:
        return {"p": self.p, "best": self.best, "bad_epochs": self.bad_epochs, "done": self.done,
                "steps": [list(s) for s in self.steps]}

    def load_state_dict(self, d: dict) -> None:
        self.p = float(d["p"])
        self.best = float(d["best"])
        self.bad_epochs = int(d["bad_epochs"])
        self.done = bool(d["done"])
        self.steps = [(int(e), float(p)) for e, p in d["steps"]]


# ---------------------------------------------------------------------------------------------
# batched inference


def _tensors(batch: dict) -> dict:
    return {k: torch.from_numpy(v) for k, v in batch.items()}


def _forward(model: OriNet, b: dict) -> torch.Tensor:
    return model(b["gyro_t"], b["gyro_prev"], b["dt_s"], b["q_prev"], b.get("accel"))


@torch.no_grad()
def predict_windows(model: OriNet, ws: WindowSet, batch_size: int = 4096) -> np.ndarray:
    """Teacher-forced outputs (W, N, 4) of every window of `ws` (eval mode), float32."""
    was = model.training
    model.eval()
    out = np.empty((len(ws), ws.n, 4), dtype=np.float32)
    for lo in range(0, len(ws), batch_size):
        idx = np.arange(lo, min(lo + batch_size, len(ws)))
        b = _tensors(ws.gather(idx))
        out[idx] = _forward(model, b).numpy()
    model.train(was)
    return out


def _scaled_mse(pred: np.ndarray, target: np.ndarray, scale: np.ndarray) -> float:
    return float(np.mean(((pred - target) / scale) ** 2))


@torch.no_grad()
def window_loss(model: OriNet, ws: WindowSet, batch_size: int = 4096) -> float:
    """Loss1 (scaled MSE) over all windows of `ws`, eval mode."""
    pred = predict_windows(model, ws, batch_size)
    t = ws.dq[ws.starts[:, None] + np.arange(ws.n)[None, :]]
    return _scaled_mse(pred, t, np.asarray(model.cfg.dq_scale, dtype=np.float32))


@torch.no_grad()
def predict_dqnet(dqnet: DQNet, est: np.ndarray, batch_size: int = 16384) -> np.ndarray:
    was = dqnet.training
    dqnet.eval()
    out = np.concatenate(
        [dqnet(torch.from_numpy(est[lo:lo + batch_size])).numpy() for lo in range(0, len(est), batch_size)]
    ) if len(est) else np.zeros((0, 4), np.float32)
    dqnet.train(was)
    return out


# ---------------------------------------------------------------------------------------------
# Table IV, teacher-forced


def teacher_forced_table_iv(model: OriNet, sequences: list[AlignedSequence], batch_size: int = 4096,
                            per_sequence: bool = False):
    """Table IV (eq. 9) of teacher-forced windows: (mae, rmse) pooled over all windows of all sequences.

    Each window gets the ground-truth Q_{s−1}; its |ΔQ| = Σ over its N steps of ‖predicted ΔQ_t‖ (its own
    outputs), against the same sum of the ground-truth increments. Computed with
    `service.core.metrics.table_iv_from_increments` on the per-window sums (windows of length 1).
    With `per_sequence`, returns ((mae, rmse), {name: (mae, rmse, windows)}).
    """
    est_all, gt_all, per = [], [], {}
    n = model.window_n
    for seq in sequences:
        ws = WindowSet([(seq, _whole(seq))], n=n, with_accel=model.use_accel)
        pred = predict_windows(model, ws, batch_size).astype(float)
        # ground-truth ΔQ_t = q[t] − q[t−1] in float64 (the window set stores float32)
        gt = np.diff(seq.quat_gt_wxyz.astype(float), axis=0)[ws.starts[:, None] + np.arange(n)[None, :] - 1]
        e = np.linalg.norm(pred, axis=-1).sum(1)
        g = np.linalg.norm(gt, axis=-1).sum(1)
        t4 = metrics.table_iv_from_increments(e, g, n=1)
        per[seq.name] = (t4.dq_mae, t4.dq_rmse, t4.windows)
        est_all.append(e)
        gt_all.append(g)
    t4 = metrics.table_iv_from_increments(np.concatenate(est_all), np.concatenate(gt_all), n=1)
    overall = (t4.dq_mae, t4.dq_rmse)
    return (overall, per) if per_sequence else overall


def gated_table_iv(model: OriNet, dqnet: DQNet, sequences: list[AlignedSequence], gate: Gate | str, w1: float,
                   w2: float) -> tuple[tuple[float, float], dict]:
    """Table IV of the gated per-state increments (teacher-forced windows, then the gate per state),
    windows of N consecutive states, via `metrics.table_iv_from_increments`. Pooled and per sequence."""
    n = model.window_n
    de_all, dg_all, per = [], [], {}
    for seq in sequences:
        ws = WindowSet([(seq, _whole(seq))], n=n, with_accel=model.use_accel)
        est, tgt = dqnet_pairs(predict_windows(model, ws), ws)
        net = predict_dqnet(dqnet, est)
        final = aggregate(est, net, gate, w1, w2)
        de = np.linalg.norm(final.astype(float), axis=1)
        dg = np.linalg.norm(tgt.astype(float), axis=1)
        t4 = metrics.table_iv_from_increments(de, dg, n=n)
        per[seq.name] = (t4.dq_mae, t4.dq_rmse, t4.windows)
        de_all.append(metrics.window_dq_length(de, n))
        dg_all.append(metrics.window_dq_length(dg, n))
    t4 = metrics.table_iv_from_increments(np.concatenate(de_all), np.concatenate(dg_all), n=1)
    return (t4.dq_mae, t4.dq_rmse), per


def _whole(seq: AlignedSequence):
    from training.networks.windows import Segment

    return Segment(seq.name, 0, len(seq))


# ---------------------------------------------------------------------------------------------
# the run: train_run calls one function per stage, in this order


@dataclass
class RunData:
    train: WindowSet
    val: WindowSet
    train_names: list[str]
    sample_rate_hz: float
    noise_density: float
    noise_density_source: str


def prepare_data(data_root: Path, names: list[str] | None, tcfg: TrainConfig, n: int, with_accel: bool,
                 noise_density_flag: float | None) -> RunData:
    """Load the training sequences (never the test list), split, and find the gyro noise density."""
    names = training_names(data_root, names)
    seqs = load_aligned(data_root, names)
    tr, va = split_train_validation(seqs, tcfg.validation_fraction)
    train = WindowSet(tr, n=n, with_accel=with_accel)
    val = WindowSet(va, n=n, with_accel=with_accel)
    if noise_density_flag is not None:
        density, source = float(noise_density_flag), "--noise-density"
    else:
        found = sensor_noise_density(data_root, names)
        if found is not None:
            density, source = found, "sensor.yaml gyroscope_noise_density"
        else:
            density, source = tcfg.noise_density, tcfg.noise_density_source
    return RunData(train, val, names, train.sample_rate_hz(), density, source)


def _set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for g in opt.param_groups:
        g["lr"] = lr


def _lr_for(tcfg: TrainConfig, sched: DropoutScheduler) -> float:
    if sched.levels == 0:
        return tcfg.lr
    return tcfg.lr * tcfg.lr_min_factor ** (min(sched.level, sched.levels) / sched.levels)


def _rng_state(rng: np.random.Generator) -> dict:
    return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}


@dataclass
class Run:
    """One run between its stages: the configs, the data, both networks, the LSTM stage's optimizer,
    schedule, RNG and history (what `last.pt` keeps for `--resume`), and the gate weights."""

    out_dir: Path
    tcfg: TrainConfig
    mcfg: ModelConfig
    data: RunData
    model: OriNet
    dqnet: DQNet
    t_start: float  # time.time() when this invocation began
    sched: DropoutScheduler = field(init=False)
    opt: torch.optim.Optimizer = field(init=False)
    rng: np.random.Generator = field(init=False)
    history: list[dict] = field(default_factory=list)
    epoch: int = 0
    minutes_before: float = 0.0  # minutes spent by the invocations this one resumes
    best_val: float = math.inf
    best_epoch: int = -1
    gate_weights: dict = field(default_factory=lambda: {"w1": 0.5, "w2": 0.5})
    # where the LSTM stage stopped (its last epoch's weights and the RNG then): what last.pt keeps after
    # stage 2, which reloads the best weights and draws from the RNG, so that `--resume` goes on exactly
    # as an uninterrupted run would
    lstm_end: dict | None = None

    def __post_init__(self) -> None:
        tcfg = self.tcfg
        self.sched = DropoutScheduler(start=tcfg.dropout_start if tcfg.table_iii_row.training_approach else 0.0,
                                      step=tcfg.dropout_step, patience=tcfg.patience,
                                      min_rel_improvement=tcfg.min_rel_improvement)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
        self.rng = np.random.default_rng(tcfg.seed)

    @property
    def best_path(self) -> Path:
        return self.out_dir / "best.pt"

    @property
    def last_path(self) -> Path:
        return self.out_dir / "last.pt"

    def minutes(self) -> float:
        """Minutes of training so far, over every invocation of this run."""
        return self.minutes_before + (time.time() - self.t_start) / 60.0

    def restore(self, state: dict) -> None:
        """The LSTM stage's progress from a checkpoint's `state` (`--resume`)."""
        self.sched.load_state_dict(state["scheduler"])
        self.opt.load_state_dict(state["optimizer"])
        self.rng.bit_generator.state = state["rng"]["numpy"]
        torch.set_rng_state(state["rng"]["torch"])
        self.history = list(state["history"])
        self.epoch = int(state["epoch"])
        self.minutes_before = float(state["minutes"])
        self.best_val = float(state["best_val"])
        self.best_epoch = int(state["best_epoch"])
        self.gate_weights = state.get("gate_weights", self.gate_weights)

    def training_info(self, minutes: float) -> dict:
        """The checkpoint's and the report's `training` (the model card's, once exported)."""
        tcfg, data = self.tcfg, self.data
        return {
            "sequences": list(tcfg.sequences),
            "validation": {
                "rule": f"last {tcfg.validation_fraction:.0%} of each training sequence (contiguous tail)",
                "segments": {name: [int(lo), int(hi)] for name, (lo, hi) in zip(data.val.segment_names,
                                                                              data.val.segments)},
                "windows": len(data.val),
            },
            "epochs": self.epoch,
            "minutes": minutes,
            # the dropout schedule ended by its own patience rule (not by --max-minutes or --epochs)
            "completed": bool(self.sched.done),
            "seed": tcfg.seed,
            "noise_density": tcfg.noise_density,
            "noise_density_source": tcfg.noise_density_source,
            "noise_std_rad_s": self.mcfg.noise_std_rad_s,
            "sample_rate_hz": tcfg.sample_rate_hz,
            "table_iii": tcfg.table_iii_row.__dict__,
        }

    def save(self, path: Path, stage: str, minutes: float, extra: dict | None = None,
             at_lstm_end: bool = False) -> None:
        """Write a checkpoint of both networks; `stage` is "lstm" while ΔQ_Net and the gate weights are
        not trained yet (export refuses those), "done" after. `at_lstm_end`: the LSTM's weights and the
        RNG as the LSTM stage left them (`lstm_end`), not the current ones (last.pt after stage 2)."""
        model, rng = self.model, _rng_state(self.rng)
        if at_lstm_end and self.lstm_end is not None:
            model = copy.deepcopy(self.model)
            model.load_state_dict(self.lstm_end["model_state"])
            rng = self.lstm_end["rng"]
        state = {
            "gate_weights": self.gate_weights,
            "gate_default": self.tcfg.table_iii_row.gate_default,
            "training": self.training_info(minutes),
            "stage": stage,
            "epoch": self.epoch,
            "minutes": minutes,
            "best_val": self.best_val,
            "best_epoch": self.best_epoch,
            "history": self.history,
            "scheduler": self.sched.state_dict(),
            "optimizer": self.opt.state_dict(),
            "rng": rng,
            "dropout_steps": [list(x) for x in self.sched.steps],
        }
        if extra:
            state.update(extra)
        save_checkpoint(path, model, self.dqnet, self.mcfg, self.tcfg.to_dict(), state)


def train_run(
    out_dir: Path,
    data_root: Path,
    tcfg: TrainConfig,
    variant: str = Variant.PAPER.value,
    noise_density_flag: float | None = None,
    resume: bool = False,
    use_accel: bool = False,
    model_overrides: dict | None = None,
    eval_test: bool = True,
    progress: bool = True,
) -> dict:
    """Train (or resume) one run into `out_dir`; returns the report dict (also written to report.json)."""
    from training.report import write_report

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, int(tcfg.threads)))
    t_start = time.time()
    if resume:
        run = resume_run(out_dir, data_root, tcfg, t_start)
    else:
        run = start_run(out_dir, data_root, tcfg, variant, use_accel, noise_density_flag, model_overrides, t_start)
    lstm_stage(run, progress)
    dq = dqnet_stage(run, progress)
    gates = gate_stage(run, dq)
    minutes = run.minutes()
    report = finish_run(run, dq, gates, minutes)
    if eval_test and (Path(data_root) / "split.json").is_file() and read_split(data_root)["test"]:
        report["test_table_iv"] = score_test_split(run, data_root, dq, gates, minutes)
    write_report(out_dir, report)
    return report


def start_run(out_dir: Path, data_root: Path, tcfg: TrainConfig, variant: str, use_accel: bool,
              noise_density_flag: float | None, model_overrides: dict | None, t_start: float) -> Run:
    """Data and scaling of a new run: the training and validation windows, the gyro noise σ = density·√f_s
    (f_s from the timestamps), the scaling constants from the training windows, fresh networks."""
    torch.manual_seed(tcfg.seed)
    data = prepare_data(data_root, list(tcfg.sequences), tcfg, model_config(tcfg.preset).window_n,
                        use_accel, noise_density_flag)
    noise_std = data.noise_density * math.sqrt(data.sample_rate_hz)
    start_dropout = tcfg.dropout_start if tcfg.table_iii_row.training_approach else 0.0
    mcfg = model_config(tcfg.preset, variant=variant, use_accel=use_accel, noise_std_rad_s=noise_std,
                        dropout=start_dropout, **(model_overrides or {}))
    mcfg = mcfg.with_scaling(fit_scaling(data.train))
    tcfg = replace(tcfg, sequences=tuple(data.train_names), noise_density=data.noise_density,
                   noise_density_source=data.noise_density_source, sample_rate_hz=data.sample_rate_hz)
    model, dqnet = build_model(mcfg)
    return Run(out_dir, tcfg, mcfg, data, model, dqnet, t_start)


def resume_run(out_dir: Path, data_root: Path, tcfg: TrainConfig, t_start: float) -> Run:
    """Data and scaling of a resumed run, from `last.pt`: the stored run's data choices and networks, with
    this invocation's time budget, epoch limit and threads. It goes on with the LSTM stage while the
    epoch limit and the schedule allow, then redoes stage 2 (a run stopped by its time budget simply
    gets more time)."""
    last_path = out_dir / "last.pt"
    if not last_path.is_file():
        raise ConfigError(f"--resume: no {last_path} to resume from")
    model, dqnet, mcfg, tdict, state = load_checkpoint(last_path)
    stored = TrainConfig.from_dict(tdict)
    tcfg = replace(stored, max_minutes=tcfg.max_minutes, epochs=max(tcfg.epochs, stored.epochs),
                   threads=tcfg.threads)
    data = prepare_data(data_root, list(stored.sequences), tcfg, mcfg.window_n, mcfg.use_accel,
                        stored.noise_density)
    run = Run(out_dir, tcfg, mcfg, data, model, dqnet, t_start)
    run.restore(state)
    return run


def lstm_stage(run: Run, progress: bool) -> None:
    """Stage 1, Loss1 with the dropout schedule (module docstring), until the epoch limit, the end of the
    schedule or this stage's time budget; best.pt at each new best validation loss, last.pt every epoch."""
    tcfg, data, model, opt, sched = run.tcfg, run.data, run.model, run.opt, run.sched
    model.set_dropout(sched.p)
    _set_lr(opt, _lr_for(tcfg, sched))
    scale = torch.tensor(run.mcfg.dq_scale, dtype=torch.float32)
    budget_s = tcfg.max_minutes * 60.0 * (1.0 - STAGE2_RESERVE)
    print(f"orinet train: {len(data.train)} training windows, {len(data.val)} validation windows, "
          f"f_s = {data.sample_rate_hz:.2f} Hz, gyro noise σ = {run.mcfg.noise_std_rad_s:.3e} rad/s "
          f"(density {tcfg.noise_density:.4e} from {tcfg.noise_density_source}), "
          f"{sum(p.numel() for p in model.parameters())} LSTM-part parameters", flush=True)
    # the epoch count is open-ended (time budget, schedule); a log file gets a bar line a minute
    bar = tqdm(total=tcfg.epochs if tcfg.epochs < 100000 else None, initial=run.epoch, disable=not progress,
               mininterval=5.0 if sys.stderr.isatty() else 60.0, unit="ep", dynamic_ncols=True)
    while run.epoch < tcfg.epochs and not sched.done:
        elapsed = time.time() - run.t_start
        if elapsed >= budget_s:
            tqdm.write(f"time budget reached after {elapsed / 60:.1f} min of this run; stopping the LSTM stage")
            break
        te = time.time()
        losses = _lstm_epoch(run, scale)
        val = window_loss(model, data.val)
        run.epoch += 1
        dropout_used = sched.p
        lr_used = opt.param_groups[0]["lr"]
        changed = sched.update(val, run.epoch)
        if changed:
            model.set_dropout(sched.p)
            _set_lr(opt, _lr_for(tcfg, sched))
        ep_s = time.time() - te
        run.history.append({"epoch": run.epoch, "train_loss": float(np.mean(losses)), "val_loss": val,
                            "dropout": dropout_used, "lr": lr_used, "seconds": ep_s})
        minutes = run.minutes()
        if val < run.best_val:
            run.best_val, run.best_epoch = val, run.epoch
            run.save(run.best_path, "lstm", minutes)
        run.save(run.last_path, "lstm", minutes)
        eta_min = max(0.0, (budget_s - (time.time() - run.t_start)) / 60.0)
        bar.set_postfix(loss=f"{np.mean(losses):.4f}", val=f"{val:.4f}", best=f"{run.best_val:.4f}",
                        dropout=f"{dropout_used:.2f}", ep_s=f"{ep_s:.1f}", eta_min=f"{eta_min:.1f}")
        bar.update(1)
        tqdm.write(f"epoch {run.epoch:4d}  train {np.mean(losses):.5f}  val {val:.5f}  best {run.best_val:.5f}"
                   f"@{run.best_epoch}  dropout {dropout_used:.2f}  lr {lr_used:.2e}  {ep_s:.1f}s  "
                   f"budget left {eta_min:.1f} min" + (f"  -> dropout {sched.p:.2f}" if changed else ""))
    bar.close()
    run.lstm_end = {"model_state": copy.deepcopy(model.state_dict()), "rng": _rng_state(run.rng)}
    if sched.done:
        print(f"dropout schedule finished at epoch {run.epoch}", flush=True)


def _lstm_epoch(run: Run, scale: torch.Tensor) -> list[float]:
    """One epoch of Loss1 in train mode: `batches_per_epoch` batches of windows drawn at random, each
    flipped Q → −Q with probability 1/2; returns the batches' losses."""
    tcfg, model, opt = run.tcfg, run.model, run.opt
    model.train()
    losses = []
    for _ in range(tcfg.batches_per_epoch):
        idx = run.rng.integers(0, len(run.data.train), size=tcfg.batch_size)
        flip = run.rng.random(tcfg.batch_size) < 0.5
        b = _tensors(run.data.train.gather(idx, flip))
        pred = _forward(model, b)
        loss = torch.mean(((pred - b["target"]) / scale) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if tcfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        losses.append(loss.detach().item())
    return losses


@dataclass
class DQNetStage:
    """What the ΔQ_Net stage hands on: the ΔQ_Net pairs (estimates (M, N, 4), targets (M, 4)) of the
    training and validation windows, Loss2 per epoch, and when the stage began (time.time())."""

    train_est: np.ndarray
    train_target: np.ndarray
    val_est: np.ndarray
    val_target: np.ndarray
    history: list[dict]
    started: float


def dqnet_stage(run: Run, progress: bool) -> DQNetStage:
    """Stage 2: ΔQ_Net (Loss2) on the pairs of the best LSTM weights, which are reloaded from best.pt."""
    if not run.best_path.is_file():
        raise ConfigError("no epoch finished: raise --max-minutes or --epochs")
    run.model, run.dqnet, _, _, best_state = load_checkpoint(run.best_path)
    run.best_epoch = int(best_state["best_epoch"])
    print(f"stage 2: ΔQ_Net on the LSTM of epoch {run.best_epoch} (val Loss1 {run.best_val:.5f})", flush=True)
    started = time.time()
    data = run.data
    tr_est, tr_tgt = dqnet_pairs(predict_windows(run.model, data.train), data.train)
    va_est, va_tgt = dqnet_pairs(predict_windows(run.model, data.val), data.val)
    torch.manual_seed(run.tcfg.seed + 1)
    history = train_dqnet(run.dqnet, tr_est, tr_tgt, va_est, va_tgt, run.tcfg, run.rng, progress=progress)
    return DQNetStage(tr_est, tr_tgt, va_est, va_tgt, history, started)


@dataclass
class GateStage:
    """The weighting gate's w1, w2 and the validation Loss2 of each gate (keyed by `Gate` value)."""

    w1: float
    w2: float
    val_loss2: dict[str, float]


def gate_stage(run: Run, dq: DQNetStage) -> GateStage:
    """Stage 3: w1, w2 of the weighting gate by closed-form least squares on the training states
    (`fit_gate_weights`), and each gate's Loss2 on the validation states."""
    w1, w2 = fit_gate_weights(dq.train_est.mean(1), predict_dqnet(run.dqnet, dq.train_est), dq.train_target)
    run.gate_weights = {"w1": w1, "w2": w2}
    sc = np.asarray(run.mcfg.dq_scale, dtype=np.float32)
    net_va = predict_dqnet(run.dqnet, dq.val_est)
    val_gates = {g.value: _scaled_mse(aggregate(dq.val_est, net_va, g, w1, w2), dq.val_target, sc) for g in Gate}
    print(f"ΔQ_Net trained in {(time.time() - dq.started) / 60:.1f} min; gate weights w1 {w1:.3f} w2 {w2:.3f}; "
          f"validation Loss2 per gate {val_gates}", flush=True)
    return GateStage(w1, w2, val_gates)


def _final_extra(dq: DQNetStage, gates: GateStage) -> dict:
    return {"dqnet_history": dq.history, "val_gates": gates.val_loss2}


def finish_run(run: Run, dq: DQNetStage, gates: GateStage, minutes: float) -> dict:
    """best.pt (best LSTM + ΔQ_Net + gate; its optimizer/scheduler state is the one of the end) and
    last.pt, both at stage "done"; returns the report."""
    run.save(run.best_path, "done", minutes, _final_extra(dq, gates))
    run.save(run.last_path, "done", minutes, _final_extra(dq, gates), at_lstm_end=True)
    tcfg = run.tcfg
    return {
        "run_dir": str(run.out_dir),
        "preset": tcfg.preset,
        "variant": run.mcfg.variant,
        "table_iii": tcfg.table_iii,
        "model_config": run.mcfg.to_dict(),
        "train_config": tcfg.to_dict(),
        "training": run.training_info(minutes),
        "epochs": run.epoch,
        "minutes": minutes,
        "best_epoch": run.best_epoch,
        "best_val_loss1": run.best_val,
        "dropout_steps": [list(x) for x in run.sched.steps],
        "schedule_done": run.sched.done,
        "history": run.history,
        "dqnet_history": dq.history,
        "gate_weights": {"w1": gates.w1, "w2": gates.w2},
        "gate_default": tcfg.table_iii_row.gate_default,
        "val_loss2_per_gate": gates.val_loss2,
        "checkpoints": {"best": str(run.best_path), "last": str(run.last_path)},
    }


def score_test_split(run: Run, data_root: Path, dq: DQNetStage, gates: GateStage, minutes: float) -> dict:
    """After every choice is made, the test split is read for the report only: Table IV of its
    teacher-forced windows, raw and through the run's default gate; best.pt gets it as its `metrics`."""
    split = read_split(data_root)
    test_seqs = load_aligned(data_root, list(split["test"]))  # only called when a split.json has a test list
    gate = run.tcfg.table_iii_row.gate_default
    (mae, rmse), per = teacher_forced_table_iv(run.model, test_seqs, per_sequence=True)
    (gmae, grmse), gper = gated_table_iv(run.model, run.dqnet, test_seqs, gate, gates.w1, gates.w2)
    table = {
        "teacher_forced_windows": {"mae": mae, "rmse": rmse, "per_sequence": per},
        "teacher_forced_gated": {"gate": gate, "mae": gmae, "rmse": grmse, "per_sequence": gper},
        "paper_orinet5": dict(PAPER_TABLE_IV_ORINET5),
    }
    run.save(run.best_path, "done", minutes,
             {**_final_extra(dq, gates), "metrics": {"test_teacher_forced_table_iv": table}})
    print(f"test split, teacher-forced Table IV: MAE {mae:.3e} RMSE {rmse:.3e} "
          f"(gated {gate}: {gmae:.3e} / {grmse:.3e}; paper OriNet5 "
          f"{PAPER_TABLE_IV_ORINET5['mae']:.2e} / {PAPER_TABLE_IV_ORINET5['rmse']:.2e})", flush=True)
    return table


# ---------------------------------------------------------------------------------------------
# the ΔQ_Net stage's loop


def train_dqnet(dqnet: DQNet, tr_est: np.ndarray, tr_tgt: np.ndarray, va_est: np.ndarray, va_tgt: np.ndarray,
                tcfg: TrainConfig, rng: np.random.Generator, progress: bool = True) -> list[dict]:
    """Loss2 (scaled MSE) on the ΔQ_Net pairs; keeps the weights of the best validation epoch."""
    scale = dqnet.dq_scale
    opt = torch.optim.Adam(dqnet.parameters(), lr=tcfg.dqnet_lr)
    x_tr, y_tr = torch.from_numpy(tr_est), torch.from_numpy(tr_tgt)
    x_va, y_va = torch.from_numpy(va_est), torch.from_numpy(va_tgt)
    best, best_state, hist = math.inf, None, []
    for ep in tqdm(range(tcfg.dqnet_epochs), disable=not progress, desc="ΔQ_Net", mininterval=5.0):
        dqnet.train()
        perm = rng.permutation(len(x_tr))
        losses = []
        for lo in range(0, len(perm), DQNET_BATCH_SIZE):
            i = torch.from_numpy(perm[lo:lo + DQNET_BATCH_SIZE])
            sign = torch.where(torch.rand(len(i)) < 0.5, -1.0, 1.0)[:, None]  # Q → −Q flips the estimates too
            loss = torch.mean(((dqnet(x_tr[i] * sign[:, :, None]) - y_tr[i] * sign) / scale) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.detach().item())
        dqnet.eval()
        with torch.no_grad():
            val = float(torch.mean(((dqnet(x_va) - y_va) / scale) ** 2))
        hist.append({"epoch": ep + 1, "train_loss": float(np.mean(losses)), "val_loss": val})
        if val < best:
            best = val
            best_state = {k: v.clone() for k, v in dqnet.state_dict().items()}
    if best_state is not None:
        dqnet.load_state_dict(best_state)
    dqnet.eval()
    return hist
