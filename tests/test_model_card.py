"""The model card (`service.core.models.ModelCard`, checked by `CardSchema`): the shipped cards read and
written again are the same bytes, and a card that breaks a rule is refused with a `ModelError` naming the
file and the field, in the words the hand-written check used."""

from __future__ import annotations

import copy
import json
from dataclasses import fields
from pathlib import Path
from typing import Annotated

import numpy as np
import pytest
from pydantic import BaseModel, Field, StrictInt

from service.core import catalogue
from service.core import models as mdl
from service.core.card import Says, check_card
from service.errors import ModelError

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "models").glob("*/model.json"))
HEX = "ab" * 32
BASE = ["gyro_t", "gyro_prev", "dt_s", "q_prev"]
NEEDS_CLASSICAL = (f"variant 'classical' needs classical = {{method: one of {', '.join(catalogue.names())}, "
                   "gains: {…}, optional bias_prior: {weight: 0–1, bias_rad_s: 3 numbers}, optional none: "
                   "{method, gains}}, got ")


def _card(variant: str = "paper") -> dict:
    """A valid card of each kind: a paper network, a tilt network, a classical method."""
    d = {"name": "m", "preset": "compact", "variant": variant, "window_n": 11, "inputs": list(BASE),
         "gate_default": "weighting", "gate_weights": {"w1": 0.3, "w2": 0.7}, "scaling": {"dq_scale": 1e-3},
         "training": {"sequences": ["MH_01_easy"], "seed": 1}, "code_version": "test",
         "files": {"lstm.onnx": HEX, "dqnet.onnx": HEX}, "metrics": {}, "notes": "", "format": mdl.CARD_FORMAT,
         "format_version": mdl.CARD_VERSION}
    if variant == "tilt":
        d["inputs"] = [*BASE, "accel"]
        d["model_config"] = {"accel_align_rotvec_rad": [0, 0, 0], "tilt_gain_rad_s": 0.1, "tilt_sigma_m_s2": 0.5}
    if variant == "classical":
        d.update(window_n=1, files={}, classical={"method": "sins-calibrated", "gains": {}})
    return d


def _with(d: dict, **changes) -> dict:
    d = copy.deepcopy(d)
    for path, value in changes.items():
        *parents, key = path.split("__")
        target = d
        for p in parents:
            target = target[p]
        if value is _DROP:
            del target[key]
        else:
            target[key] = value
    return d


_DROP = object()


def _refused(d: dict) -> str:
    with pytest.raises(ModelError) as info:
        mdl.ModelCard.from_dict(d, source="M/model.json")
    return str(info.value)


@pytest.mark.parametrize("path", SHIPPED, ids=[p.parent.name for p in SHIPPED])
def test_a_shipped_card_read_and_written_again_is_the_same_bytes(path, tmp_path):
    card = mdl.read_card(path.parent)
    assert card.to_dict() == json.loads(path.read_text(encoding="utf-8"))
    assert mdl.write_card(tmp_path, card).read_bytes() == path.read_bytes()
    assert mdl.ModelCard.from_dict(card.to_dict()) == card


def test_a_card_keeps_its_values_as_written():
    """Nothing is converted on the way through (an int weight stays an int, extra keys keep their order)."""
    d = _with(_card(), gate_weights={"w1": 1, "w2": 0}, zeta={"a": 1}, alpha=[1, 2])
    card = mdl.ModelCard.from_dict(d)
    assert card.gate_weights == {"w1": 1, "w2": 0} and list(card.extra) == ["zeta", "alpha"]
    assert json.dumps(card.to_dict()) == json.dumps(d)


def test_a_card_is_built_from_its_keywords_and_checked_when_written(tmp_path):
    kw = {k: v for k, v in _card("classical").items() if k not in ("classical", "format", "format_version")}
    card = mdl.ModelCard(**kw, extra={"classical": {"method": "sins-calibrated", "gains": {}}, "learned": False})
    assert card.classical == ("sins-calibrated", {}) and not card.learned and card.calibration_method == "ga"
    assert mdl.read_card(mdl.write_card(tmp_path, card).parent) == card
    card.window_n = 0
    with pytest.raises(ModelError, match=r"^model.json: window_n must be a positive integer, got 0$"):
        mdl.write_card(tmp_path, card)
    with pytest.raises(TypeError):
        mdl.ModelCard(name="m")  # the dataclass's own constructor: the required fields are keywords


def test_every_card_field_is_in_the_schema():
    assert {f.name for f in fields(mdl.ModelCard)} - {"extra"} <= set(mdl.CardSchema.model_fields)


@pytest.mark.parametrize("variant", ["paper", "tilt", "classical"])
def test_the_valid_cards_pass(variant):
    card = mdl.ModelCard.from_dict(_card(variant))
    assert card.variant == variant and card.spec.graphs == (variant != "classical")


# The messages of the hand-written check (what the card is told, after "M/model.json: ").
REFUSALS = [
    ("paper", {"window_n": _DROP, "files": _DROP}, "model card lacks window_n, files"),
    ("paper", {"format": "other"}, "format 'other' is not 'orinet-model-card'"),
    ("paper", {"format_version": 2}, "card version 2 is not supported (want 1)"),
    ("paper", {"name": "a/b"}, "name 'a/b' must be 1–64 letters, digits, '.', '_' or '-'"),
    ("paper", {"name": "x" * 65}, f"name {'x' * 65!r} must be 1–64 letters, digits, '.', '_' or '-'"),
    ("paper", {"window_n": 0}, "window_n must be a positive integer, got 0"),
    ("paper", {"window_n": "11"}, "window_n must be a positive integer, got '11'"),
    ("paper", {"variant": "lstm9"}, "variant 'lstm9' is not one of paper, residual, tilt, classical"),
    ("paper", {"inputs": BASE[:3]}, f"inputs must start with {BASE}, got {BASE[:3]!r}"),
    ("paper", {"inputs": "gyro_t"}, f"inputs must start with {BASE}, got 'gyro_t'"),
    ("paper", {"inputs": [*BASE, "mag"]}, f"inputs may only add 'accel', got {[*BASE, 'mag']!r}"),
    ("tilt", {"inputs": BASE}, f"variant 'tilt' needs the input 'accel', got {BASE!r}"),
    ("tilt", {"model_config": {"accel_align_rotvec_rad": [0, 0, 0]}},
     "variant 'tilt' needs model_config.tilt_gain_rad_s, model_config.tilt_sigma_m_s2"),
    ("paper", {"gate_default": "mean"}, "gate_default 'mean' is not one of average, dq_net, weighting"),
    ("paper", {"gate_weights": {"w1": 1}}, "gate_weights must be {'w1': …, 'w2': …}, got {'w1': 1}"),
    ("paper", {"gate_weights": [1, 1]}, "gate_weights must be {'w1': …, 'w2': …}, got [1, 1]"),
    ("paper", {"gate_weights": {"w1": "x", "w2": 1}}, "gate_weights must be numbers, got {'w1': 'x', 'w2': 1}"),
    ("paper", {"gate_weights": {"w1": None, "w2": 1}}, "gate_weights must be numbers, got {'w1': None, 'w2': 1}"),
    ("paper", {"gate_weights": {"w1": -1, "w2": 2}}, "gate_weights must be ≥ 0 with a positive sum, got {'w1': -1, 'w2': 2}"),
    ("paper", {"gate_weights": {"w1": 0, "w2": 0}}, "gate_weights must be ≥ 0 with a positive sum, got {'w1': 0, 'w2': 0}"),
    ("paper", {"gate_weights": {"w1": float("inf"), "w2": 0}},
     "gate_weights must be ≥ 0 with a positive sum, got {'w1': inf, 'w2': 0}"),
    ("classical", {"classical": _DROP}, NEEDS_CLASSICAL + "None"),
    ("classical", {"classical": {"method": "nope"}}, NEEDS_CLASSICAL + "{'method': 'nope'}"),
    ("classical", {"classical__gains": []}, NEEDS_CLASSICAL + "{'method': 'sins-calibrated', 'gains': []}"),
    ("classical", {"classical__bias_prior": {"weight": 1.5, "bias_rad_s": [0, 0, 0.07]}},
     NEEDS_CLASSICAL + "{'method': 'sins-calibrated', 'gains': {}, 'bias_prior': {'weight': 1.5, 'bias_rad_s': [0, 0, 0.07]}}"),
    ("classical", {"classical__bias_prior": {"weight": 0.5, "bias_rad_s": [0, 0.07]}},
     NEEDS_CLASSICAL + "{'method': 'sins-calibrated', 'gains': {}, 'bias_prior': {'weight': 0.5, 'bias_rad_s': [0, 0.07]}}"),
    ("classical", {"classical__method": "riann"},
     "classical method 'riann' is attitude-only; a model must estimate the full attitude"),
    ("paper", {"files": {"lstm.onnx": HEX}}, "files must list lstm.onnx and dqnet.onnx with their sha256"),
    ("paper", {"files": None}, "files must list lstm.onnx and dqnet.onnx with their sha256"),
    ("classical", {"files": None}, "files must be {file name: sha256}, got None"),  # (the old check crashed)
    ("paper", {"files__dqnet.onnx": "B" * 64}, f"files['dqnet.onnx'] must be a 64-hex-digit sha256, got {'B' * 64!r}"),
    ("classical", {"files": {"x": 5}}, "files['x'] must be a 64-hex-digit sha256, got 5"),
    ("paper", {"files__../x": HEX}, "files may only name files inside the folder, got '../x'"),
    ("paper", {"files__.hidden": HEX}, "files may only name files inside the folder, got '.hidden'"),
    ("paper", {"scaling": []}, "scaling must be an object"),
    ("paper", {"training": None}, "training must be an object"),
    ("paper", {"metrics": "x"}, "metrics must be an object"),
    ("paper", {"training__rest_bias_offset_rad_s": [0.0, float("nan")]},
     "training.rest_bias_offset_rad_s must be 3 finite numbers (rad/s), got [0.0, nan]"),
    ("paper", {"training__rest_bias_offset_rad_s": [0, "a", 0]},
     "training.rest_bias_offset_rad_s must be 3 finite numbers (rad/s), got [0, 'a', 0]"),
    ("paper", {"training__calibration_method": "GA"},
     "training.calibration_method must be 'ga' or 'closed-form', got 'GA'"),
    ("paper", {"imu": None}, "imu must be an object, got NoneType"),
    ("paper", {"imu": {"sample_rate_hz": 0}}, "imu.sample_rate_hz must be a positive number (Hz), got 0"),
]


@pytest.mark.parametrize(("variant", "changes", "message"), REFUSALS, ids=[r[2][:48] for r in REFUSALS])
def test_a_card_that_breaks_a_rule_is_refused_naming_the_file_and_the_field(variant, changes, message):
    assert _refused(_with(_card(variant), **changes)) == f"M/model.json: {message}"


def test_the_card_must_be_an_object():
    assert _refused([1, 2]) == "M/model.json: the model card must be a JSON object"  # type: ignore[arg-type]


def test_what_the_service_does_not_read_is_not_checked():
    """Free text, further keys, and the `classical` block of a card with graphs (ignored there) pass."""
    d = _with(_card(), preset=None, notes=5, code_version=[], zzz={"any": "thing"}, classical=5, learned="yes")
    card = mdl.ModelCard.from_dict(d)
    assert card.classical is None and card.extra["zzz"] == {"any": "thing"}


def test_a_failure_takes_the_message_of_the_deepest_field_that_has_one():
    class Inner(BaseModel):
        n: Annotated[StrictInt, Says("inner.n must be an integer, got {value!r}")]
        m: StrictInt

    class Outer(BaseModel):
        inner: Annotated[Inner, Says("inner must be {{n, m}}, got {value!r}")]
        k: Annotated[StrictInt, Field(ge=0)]

    assert check_card(Outer, {"inner": {"n": 1, "m": 2}, "k": 0}, "F").inner.n == 1
    with pytest.raises(ModelError, match=r"^F: inner.n must be an integer, got 'x'$"):
        check_card(Outer, {"inner": {"n": "x", "m": 2}, "k": 0}, "F")
    with pytest.raises(ModelError, match=r"^F: inner must be \{n, m\}, got \{'n': 1, 'm': 'y'\}$"):
        check_card(Outer, {"inner": {"n": 1, "m": "y"}, "k": 0}, "F")
    with pytest.raises(ModelError, match=r"^F: k: Input should be greater than or equal to 0$"):  # no Says
        check_card(Outer, {"inner": {"n": 1, "m": 2}, "k": -1}, "F")
    with pytest.raises(ModelError, match=r"^F: model card lacks inner, k$"):
        check_card(Outer, {}, "F")


def test_the_paper_size_network_is_shipped_once_trained_to_the_end_of_its_schedule():
    """`models/orinet-paper` is the only shipped card of Table II's size; its training ended by the dropout
    schedule's own patience (`completed`), and the card carries the epochs, the wall time and the
    validation curve, whose lowest point is the epoch it shipped."""
    from training.config import TABLE_II_SIZES

    paper = [c for c in (mdl.read_card(p.parent) for p in SHIPPED) if c.preset == "paper"]
    assert [c.name for c in paper] == ["orinet-paper"]
    d = paper[0].to_dict()
    t = d["training"]
    assert t["completed"] is True and t["epochs"] == 208 and t["minutes"] > 60
    cfg = d["model_config"]
    assert (cfg["lstm_in_units"], tuple(cfg["lstm_fused_units"]), cfg["fc_units"], cfg["dqnet_units"]) == (
        TABLE_II_SIZES["lstm_in_units"], tuple(TABLE_II_SIZES["lstm_fused_units"]), TABLE_II_SIZES["fc_units"],
        TABLE_II_SIZES["dqnet_units"])
    curve = t["validation_curve"]
    assert curve["epoch"] == list(range(1, t["epochs"] + 1))
    assert curve["epoch"][int(np.argmin(curve["val_loss1"]))] == d["best_epoch"]
    assert curve["dropout"][0] == 0.25 and curve["dropout"][-1] < curve["dropout"][0]  # large to small
