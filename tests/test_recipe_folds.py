"""The recipe's folds (`training.filters.recipe.fold_groups`): leave one recording out up to `MAX_FOLDS`
recordings, then `MAX_FOLDS` folds (recording i in fold i mod `MAX_FOLDS`), so that the learned candidates
fit once per fold and the cost grows with the samples, not with recordings × samples. Folds by hand, a
choice by hand that differs from leave-one-out, and the fits a learned candidate really makes; past
`FIT_MAX_SAMPLES` a fit takes whole recordings spread over its fold (`fit_subset`)."""

from __future__ import annotations

import numpy as np

from service.core import simulate as sim
from service.core.alignment import align_sequence
from training.filters import learned, recipe
from training.filters.recipe import (
    MAX_FOLDS,
    _choose_per_fold,
    fit_subset,
    fold_groups,
    learned_filter_candidate,
)


def test_one_recording_a_fold_up_to_the_limit_then_the_limit():
    assert MAX_FOLDS == 6
    assert fold_groups(2) == [[0], [1]]
    assert fold_groups(6) == [[0], [1], [2], [3], [4], [5]]
    assert fold_groups(8) == [[0, 6], [1, 7], [2], [3], [4], [5]]
    assert fold_groups(13) == [[0, 6, 12], [1, 7], [2, 8], [3, 9], [4, 10], [5, 11]]
    for n in (1, 5, 7, 30):
        assert sorted(i for g in fold_groups(n) for i in g) == list(range(n))


def test_recordings_held_out_together_are_chosen_without_each_other():
    # two gain points, seven recordings; point 1 is good only on recording 6
    scores = np.array([[1.0] * 6 + [10.0], [2.0] * 6 + [0.0]])
    names = [f"R{i}" for i in range(7)]
    folds, chosen, final = _choose_per_fold(names, scores, ["p0", "p1"])
    # recordings 0 and 6 share a fold: chosen on 1..5, where p0 scores 1 against p1's 2
    assert chosen["R0"] == chosen["R6"] == "p0"
    assert folds["R0"] == 1.0 and folds["R6"] == 10.0
    # recording 1 alone: on 0, 2..6 p0 has (5·1 + 10)/6 = 2.5, p1 (5·2 + 0)/6 = 1.67
    assert chosen["R1"] == "p1" and folds["R1"] == 2.0
    assert final == "p1"  # on all seven: p0 (6 + 10)/7 = 2.29, p1 12/7 = 1.71


def test_the_learned_filter_fits_once_per_fold_on_the_folds_other_recordings(monkeypatch):
    seqs = [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=50.0, seed=40 + i,
                                        name=f"R{i}")) for i in range(7)]
    sizes = []
    real_fit = learned.fit

    def counting_fit(rollouts, *args, **kwargs):
        sizes.append(len(rollouts))
        return real_fit(rollouts, *args, **kwargs)

    monkeypatch.setattr(learned, "fit", counting_fit)
    res = learned_filter_candidate(seqs, 2.0, log=lambda _m: None, iterations=1)
    assert sizes == [5, 6, 6, 6, 6, 6, 7]  # six folds (R0 and R6 out together), then the final fit on all
    assert res.chosen["R0"] == res.chosen["R6"] != res.chosen["R1"]
    assert sorted(res.folds) == sorted(a.name for a in seqs)


class _Rec:
    """A stand-in recording for `fit_subset`, which reads only the length and keeps the objects."""

    def __init__(self, name: str, n: int):
        self.name, self.n = name, n

    def __len__(self) -> int:
        return self.n


def test_a_fit_takes_whole_recordings_spread_over_its_fold_up_to_the_cap():
    five = [_Rec(f"R{i}", 10) for i in range(5)]
    assert fit_subset(five, 50) == five  # all fit
    # 4 recordings: round(linspace(0, 4, 4)) = 0, 1, 3, 4 → 40 samples, over 30; 3: 0, 2, 4 → 30
    assert [r.name for r in fit_subset(five, 30)] == ["R0", "R2", "R4"]
    assert [r.name for r in fit_subset(five, 39)] == ["R0", "R2", "R4"]
    assert [r.name for r in fit_subset(five, 40)] == ["R0", "R1", "R3", "R4"]
    # two at least, even over the cap; two or fewer are never cut
    assert [r.name for r in fit_subset(five, 5)] == ["R0", "R4"]
    assert fit_subset(five[:2], 5) == five[:2]
    # lengths count, not the number of recordings: the long one in the middle is left out first
    mixed = [_Rec("a", 10), _Rec("b", 10), _Rec("long", 100), _Rec("c", 10), _Rec("d", 10)]
    assert [r.name for r in fit_subset(mixed, 100)] == ["a", "b", "c", "d"]  # 0, 1, 3, 4
    assert recipe.FIT_MAX_SAMPLES == 150_000
    assert fit_subset(five) == five


def test_past_the_cap_each_fit_takes_part_of_its_fold_and_says_so(monkeypatch):
    seqs = [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=50.0, seed=40 + i,
                                        name=f"R{i}")) for i in range(7)]
    n = len(seqs[0])
    assert all(len(a) == n for a in seqs)
    monkeypatch.setattr(recipe, "FIT_MAX_SAMPLES", 4 * n)  # four recordings' worth
    sizes, lines = [], []
    real_fit = learned.fit

    def counting_fit(rollouts, *args, **kwargs):
        sizes.append(len(rollouts))
        return real_fit(rollouts, *args, **kwargs)

    monkeypatch.setattr(learned, "fit", counting_fit)
    res = learned_filter_candidate(seqs, 2.0, log=lines.append, iterations=1)
    assert sizes == [4, 4, 4, 4, 4, 4, 4]  # every fold (5 or 6 others) and the final fit (7) cut to four
    said = [m for m in lines if "fitted on 4 of" in m]
    assert len(said) == 7 and f"the fits' cap is {4 * n} samples" in said[-1]
    assert sorted(res.folds) == sorted(a.name for a in seqs)  # every recording is still scored held out
