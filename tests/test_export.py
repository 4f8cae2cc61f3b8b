"""Export (torch → ONNX + model card), model folders, and the torch / ONNX / engine agreement.

Models here are tiny and randomly initialised (`export.onnx_export.export_random_model`): the checks
are about the plumbing and the parity, never about accuracy.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import onnx
import torch

from export.onnx_export import check_parity, export_random_model, export_run
from service.cli import main as cli_main
from service.core import models as mdl
from service.core import quaternion as quat
from service.core.alignment import align_sequence
from service.core.engine import Engine
from service.core.streaming import Samples
from service.errors import ModelError
from service.formats.euroc import load_sequence
from training.networks.model import load_checkpoint, save_checkpoint

pytestmark = [pytest.mark.torch]


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """The reference rollout makes hundreds of tiny torch calls: on a busy machine threads only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# physical-looking scaling so that a random network's increments are small, like real ones
SMALL = {"dq_scale": (2e-3,) * 4, "gyro_std_rad_s": (0.3,) * 3, "q_std": (0.5,) * 4}


@pytest.fixture(scope="module")
def models_root(tmp_path_factory, euroc_root) -> Path:
    root = tmp_path_factory.mktemp("models")
    export_random_model(root / "tiny", preset="tiny", seed=1, gate_default="weighting", gate_weights=(0.3, 0.7),
                        real_parity=True, **SMALL)
    export_random_model(root / "tiny-accel", preset="tiny", seed=2, gate_default="dq_net",
                        variant="residual", use_accel=True)
    (root / "DEFAULT").write_text("tiny\n")
    return root


def test_card_files_and_graphs(models_root):
    folder = models_root / "tiny"
    card = mdl.read_card(folder)
    assert card.name == "tiny" and card.window_n == 11 and card.variant == "paper"
    assert card.inputs == ["gyro_t", "gyro_prev", "dt_s", "q_prev"]
    assert card.gate_default == "weighting" and card.gate_weights == {"w1": 0.3, "w2": 0.7}
    assert card.scaling["dq_scale"] == [2e-3] * 4
    assert set(card.training) >= {"sequences", "validation", "epochs", "minutes", "seed", "noise_density"}
    assert "the GA finds what remains" in card.notes
    assert card.metrics == {}
    assert card.code_version
    for f, digest in card.files.items():
        assert mdl.sha256_file(folder / f) == digest
        assert (folder / f).stat().st_size < 20 * 2**20
    parity = card.extra["parity_max_abs_diff"]
    assert set(parity) >= {"lstm_random", "dqnet_random", "lstm_euroc", "dqnet_euroc"}
    assert max(parity.values()) <= 1e-5
    for f in ("lstm.onnx", "dqnet.onnx"):
        g = onnx.load(str(folder / f))
        assert max(o.version for o in g.opset_import if o.domain in ("", "ai.onnx")) >= 17
        assert g.graph.input[0].type.tensor_type.shape.dim[0].dim_param  # batch axis is symbolic
    accel = mdl.read_card(models_root / "tiny-accel")
    assert accel.inputs[-1] == "accel" and accel.variant == "residual" and accel.needs_accel


def test_dynamic_batch_and_torch_parity_on_real_windows(models_root, euroc_root):
    # the loaded ONNX pair equals the checkpoint's torch networks on real EuRoC windows, at batch 1 and 7
    m = mdl.load_model(models_root / "tiny")
    model, _, _, _, _ = load_checkpoint(models_root / "tiny.run" / "best.pt")
    from export.onnx_export import euroc_windows

    w = euroc_windows(euroc_root, "V1_01_easy", 11, 7, False)
    with torch.no_grad():
        ref = model(*(torch.from_numpy(w[k]) for k in ("gyro_t", "gyro_prev", "dt_s", "q_prev"))).numpy()
    got7 = m.run_windows(w["gyro_t"], w["gyro_prev"], w["dt_s"], w["q_prev"])
    got1 = np.concatenate([m.run_windows(w["gyro_t"][i : i + 1], w["gyro_prev"][i : i + 1], w["dt_s"][i : i + 1],
                                         w["q_prev"][i : i + 1]) for i in range(7)])
    assert np.max(np.abs(got7 - ref)) <= 1e-5 and np.max(np.abs(got1 - ref)) <= 1e-5
    assert np.max(np.abs(ref)) > 1e-4  # not a trivially zero output


def _torch_rollout(model, dqnet, w1: float, w2: float, q0, t_ns, gyro) -> np.ndarray:
    """The sliding-window schedule written plainly with dicts and torch, as a second implementation."""
    n = model.window_n
    k = len(t_ns)
    dt = np.diff(t_ns).astype(float) * 1e-9
    q = {0: quat.normalize(q0)}
    est: dict[int, dict[int, np.ndarray]] = defaultdict(dict)

    def finalise(step: int) -> None:
        have = est.pop(step)
        avg = np.mean(list(have.values()), axis=0)
        filled = np.stack([have.get(i, avg) for i in range(1, n + 1)])
        with torch.no_grad():
            net = dqnet(torch.from_numpy(filled[None].astype(np.float32))).numpy()[0].astype(float)
        s = q[step - 1] + (w1 * avg + w2 * net) / (w1 + w2)
        q[step] = s / np.linalg.norm(s)

    for t in range(n, k):
        s = t - n + 1
        with torch.no_grad():
            dq = model(
                torch.from_numpy(gyro[s : t + 1][None].astype(np.float32)),
                torch.from_numpy(gyro[s - 1 : t][None].astype(np.float32)),
                torch.from_numpy(dt[s - 1 : t][None, :, None].astype(np.float32)),
                torch.from_numpy(q[s - 1][None].astype(np.float32)),
            ).numpy()[0].astype(float)
        for p in range(1, n + 1):
            est[s + p - 1][n + 1 - p] = dq[p - 1]
        finalise(s)
    for step in sorted(est):
        finalise(step)
    return np.stack([q[i] for i in range(k)])


@pytest.mark.slow
def test_engine_equals_a_plain_torch_rollout_on_real_data(models_root, euroc_root):
    aligned = align_sequence(load_sequence(euroc_root / "MH_01_easy"))
    sl = slice(2000, 2250)
    t, g, q0 = aligned.t_ns[sl], aligned.gyro_rad_s[sl], aligned.quat_gt_wxyz[sl][0]
    model, dqnet, _, _, _ = load_checkpoint(models_root / "tiny.run" / "best.pt")
    ref = _torch_rollout(model, dqnet, 0.3, 0.7, q0, t, g)
    out = Engine(mdl.load_model(models_root / "tiny")).run([q0], [Samples(t, g)])[0]
    assert np.max(np.abs(out.quat_wxyz - ref)) <= 1e-5
    assert np.max(quat.distance_deg(ref[:1], ref)) > 0.1  # the state moved


def test_accel_model_runs_with_accel(models_root):
    m = mdl.load_model("tiny-accel", directory=models_root)
    k = 30
    t = 1_000_000_000 + 5_000_000 * np.arange(k, dtype=np.int64)
    out = Engine(m).run([np.array([1.0, 0, 0, 0])], [Samples(t, np.full((k, 3), 0.1), np.tile([0, 0, 9.81], (k, 1)))])
    assert len(out[0]) == k and np.all(np.isfinite(out[0].quat_wxyz))


def test_model_folder_checks(models_root, tmp_path, monkeypatch):
    import shutil

    monkeypatch.setenv("ORINET_MODELS_DIR", str(models_root))
    assert mdl.default_model_name() == "tiny"
    assert [c.name for c in mdl.list_models()] == ["tiny", "tiny-accel"]
    assert mdl.load_model().name == "tiny"
    bad = tmp_path / "bad"
    shutil.copytree(models_root / "tiny", bad)
    with open(bad / "dqnet.onnx", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ModelError, match="dqnet.onnx: sha256 .* does not match"):
        mdl.load_model(bad)
    card = json.loads((models_root / "tiny" / "model.json").read_text())
    del card["window_n"]
    shutil.copy(models_root / "tiny" / "dqnet.onnx", bad / "dqnet.onnx")
    (bad / "model.json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match="lacks window_n"):
        mdl.load_model(bad)
    card["window_n"] = 7  # the graphs say 11
    (bad / "model.json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match="input gyro_t has shape"):
        mdl.load_model(bad)
    with pytest.raises(ModelError, match="not found"):
        mdl.load_model("nope")
    (tmp_path / "DEFAULT").write_text("missing\n")
    with pytest.raises(ModelError, match="holds no model.json"):
        mdl.default_model_name(tmp_path)


def test_every_variant_is_one_spec_and_one_class_that_agree():
    from training.config import model_config
    from training.networks.model import build_model
    from training.networks.variants import VARIANTS

    graph_variants = {v for v in mdl.Variant if mdl.VARIANT_SPECS[v].graphs}
    assert set(VARIANTS) == graph_variants == set(mdl.Variant) - {mdl.Variant.CLASSICAL}
    for v in graph_variants:
        variant, spec = VARIANTS[v], mdl.VARIANT_SPECS[v]
        assert variant.name is v and variant.spec is spec and spec.name is v
        for use_accel in (True,) if spec.requires_accel else (False, True):
            cfg = model_config("tiny", variant=v.value, use_accel=use_accel)
            model, _ = build_model(cfg)
            assert model.variant is variant
            assert variant.card_fields(cfg) == {"variant": v.value, "inputs": spec.inputs(use_accel)}
            assert variant.export_inputs(cfg) == ["gyro_t", "gyro_prev", "dt_s", "q_prev"] + ["accel"] * use_accel
            # a physics path: the LSTM's correction and ΔQ_Net's MLP start at zero
            assert (float(model.fc2.weight.detach().abs().max()) == 0.0) == spec.physics_path == cfg.dqnet_residual
            assert ("accel_align" in model.state_dict()) == (v is mdl.Variant.TILT)


def test_card_checks_ask_the_variant(models_root):
    card = json.loads((models_root / "tiny-accel" / "model.json").read_text())
    assert not mdl.ModelCard.from_dict(card).takes_world_up
    mc = card["model_config"]
    assert mdl.ModelCard.from_dict({**card, "variant": "tilt"}).takes_world_up
    with pytest.raises(ModelError, match="variant 'lstm9' is not one of paper, residual, tilt, classical"):
        mdl.ModelCard.from_dict({**card, "variant": "lstm9"})
    with pytest.raises(ModelError, match="variant 'tilt' needs the input 'accel'"):
        mdl.ModelCard.from_dict({**card, "variant": "tilt", "inputs": card["inputs"][:4]})
    lacking = {k: v for k, v in mc.items() if k not in ("tilt_gain_rad_s", "tilt_sigma_m_s2")}
    with pytest.raises(ModelError, match=r"variant 'tilt' needs model_config\.tilt_gain_rad_s, model_config\.tilt_sigma"):
        mdl.ModelCard.from_dict({**card, "variant": "tilt", "model_config": lacking})
    mdl.ModelCard.from_dict({**card, "model_config": lacking})  # the other variants need none of them


def test_parity_failure_and_incomplete_checkpoint_are_refused(models_root, tmp_path):
    from export.onnx_export import _torch_dqnet, _torch_lstm, random_windows

    model, dqnet, cfg, train_cfg, state = load_checkpoint(models_root / "tiny.run" / "best.pt")
    w = {"random": random_windows(model, 4)}
    with pytest.raises(ModelError, match="parity check failed: lstm.onnx on random windows"):
        check_parity(model, dqnet, lambda f: _torch_lstm(model, f) + 2e-5, lambda e: _torch_dqnet(dqnet, e), w)
    assert max(check_parity(model, dqnet, lambda f: _torch_lstm(model, f), lambda e: _torch_dqnet(dqnet, e), w).values()) == 0
    save_checkpoint(tmp_path / "run" / "best.pt", model, dqnet, cfg, train_cfg, {**state, "stage": "lstm"})
    with pytest.raises(ModelError, match="stage 'lstm'"):
        export_run(tmp_path / "run", tmp_path / "out", real_parity=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(ModelError, match="no best checkpoint"):
        export_run(tmp_path, tmp_path / "out2", real_parity=False)


@pytest.mark.slow
def test_cli_export_calibrate_and_run_model(models_root, tmp_path, monkeypatch, tmp_sequence):
    out = tmp_path / "models" / "again"
    assert cli_main(["export", str(models_root / "tiny.run"), "--out", str(out), "--skip-real-parity"]) == 0
    assert mdl.read_card(out).name == "again"
    assert cli_main(["export", str(tmp_path / "nothing"), "--out", str(out)]) == 4  # ModelError
    monkeypatch.setenv("ORINET_MODELS_DIR", str(models_root))
    imu = tmp_sequence / "mav0" / "imu0" / "data.csv"
    js, png = tmp_path / "bias.json", tmp_path / "ga.png"
    rc = cli_main(["calibrate", str(imu), "--q0", "1,0,0,0", "--seconds", "0.5", "--generations", "3",
                   "--json", str(js), "--plot", str(png)])
    assert rc == 0
    res = json.loads(js.read_text())
    assert len(res["bias"]) == 3 and res["generations"] <= 3 and res["model"] == "tiny"
    assert len(res["best_fitness"]) == len(res["mean_fitness"]) == res["generations"] + 1
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert cli_main(["calibrate", str(imu), "--q0", "1,0,0", "--seconds", "0.5"]) == 2  # bad option
    # evaluation's entry point: one estimate per sequence, aligned with its samples, from q_gt[0]
    from service.workflows.model_runs import run_model, run_model_detailed

    aligned = align_sequence(load_sequence(tmp_sequence))
    short = aligned.head(1.5)
    ests = run_model("orinet", [short, aligned.head(0.8)], 0.0)
    assert [e.shape for e in ests] == [(len(short), 4), (len(aligned.head(0.8)), 4)]
    assert np.allclose(ests[0][0], short.quat_gt_wxyz[0], atol=1e-12)
    run = run_model_detailed("orinet:tiny", [short], 0.3, gate="average")
    assert run.gate == "average" and run.calibrations[0] is not None
    assert np.array_equal(run.gyro_biases_rad_s[0], run.calibrations[0].gyro_bias_rad_s)


def test_the_card_carries_the_validation_curve_of_the_checkpoint_history():
    """`validation_curve`: per epoch with a validation loss, its epoch, Loss1 (6 significant digits) and
    dropout, as parallel lists; an epoch without a finite validation loss is left out, a dropout not
    recorded is None, no history gives {}."""
    from export.onnx_export import validation_curve

    history = [{"epoch": 1, "train_loss": 0.5, "val_loss": 0.0785209909081459, "dropout": 0.25},
               {"epoch": 2, "train_loss": 0.2, "val_loss": None, "dropout": 0.25},
               {"epoch": 3, "train_loss": 0.1, "val_loss": 0.0114474321, "dropout": 0.2},
               {"epoch": 4, "train_loss": 0.1, "val_loss": float("nan"), "dropout": 0.2},
               {"epoch": 5, "train_loss": 0.1, "val_loss": 0.0114}]
    assert validation_curve(history) == {"epoch": [1, 3, 5], "val_loss1": [0.078521, 0.0114474, 0.0114],
                                         "dropout": [0.25, 0.2, None]}
    assert validation_curve([]) == {}
