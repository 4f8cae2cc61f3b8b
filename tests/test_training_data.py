"""Which recordings `orinet train` reads (`training.data`): split.json's `train` list, its `test` list
optional (a root of one's own recordings keeps none aside), and clear errors for a malformed list."""

from __future__ import annotations

import json

import pytest

from service.errors import DataFormatError
from training.data import read_split, training_names


def _root(tmp_path, split: dict | list, names=("A", "B", "C")):
    for n in names:
        (tmp_path / n / "mav0").mkdir(parents=True)
    (tmp_path / "split.json").write_text(json.dumps(split))
    return tmp_path


def test_a_split_without_a_test_list_trains_on_its_train_list(tmp_path):
    root = _root(tmp_path, {"train": ["A", "C"]})
    assert read_split(root) == {"train": ["A", "C"], "test": []}
    assert training_names(root, None) == ["A", "C"]
    assert training_names(root, ["B"]) == ["B"]  # nothing is kept aside: any recording may be named


def test_a_test_list_is_still_kept_out_of_training(tmp_path):
    root = _root(tmp_path, {"train": ["A"], "test": ["B"]})
    with pytest.raises(Exception, match=r"\['B'\] are in split.json's test list"):
        training_names(root, ["A", "B"])


@pytest.mark.parametrize(("split", "message"), [
    ({"test": ["A"]}, "split.json has no 'train' list"),
    (["A", "B"], "split.json has no 'train' list"),
    ({"train": ["A"], "test": "B"}, "split.json's 'test' must be a list, got str"),
])
def test_a_malformed_split_is_named(tmp_path, split, message):
    root = _root(tmp_path, split)
    with pytest.raises(DataFormatError, match=message):
        read_split(root)
