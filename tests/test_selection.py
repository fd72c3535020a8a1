"""The default's held-out selection (lpvds.selection): on planar data LPVDS() learns each candidate (mixture,
P, layout) with demos held out and keeps the one whose rollouts follow the held-out demos best; given a
mixture, or on more coordinates, it selects nothing."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import make_demos
from lpvds import LPVDS
from lpvds.selection import RESTARTS, SELECT_MAX_N, candidates


@pytest.fixture(scope="module")
def planar():
    return make_demos(2, seed=3)


@pytest.fixture(scope="module")
def selected(planar):
    return LPVDS(n_components=2, check_samples=500).fit_demos(planar)


def test_the_chosen_candidate_has_the_least_held_out_dtw(selected, planar):
    sel = selected.selection_
    assert sel is not None and sel.held_out == (0, planar.n_demos // 2)
    scores = dict(sel.scores)
    assert set(scores) == {label for label, _ in candidates(2, True)}
    assert scores[sel.label] == min(scores.values()) and np.isfinite(scores[sel.label])
    assert selected.certificate_.certified
    assert selected.model_.provenance["mixture"] == sel.chosen["mixture"]
    assert ("one subsystem" in sel.label) == (len(selected.layout_.subsystems) == 1 and "monolithic" in selected.layout_.name)
    assert "held-out rollout DTW" in sel.describe() and "--mixture position|direction" in sel.describe()


def test_the_chosen_candidate_is_learned_from_the_seed_whose_rollouts_stray_least(selected):
    """The restarts: the chosen candidate from RESTARTS mixture seeds on every demo; the kept seed has the least
    rollout DTW, is the model's, and is recorded for an update (which then learns from it too)."""
    sel = selected.selection_
    seeds, dtws = zip(*sel.restarts)
    assert seeds == tuple(range(RESTARTS)) and all(np.isfinite(dtws))
    assert sel.chosen["seed"] == seeds[int(np.argmin(dtws))]
    assert selected.model_.provenance["settings"]["seed"] == sel.chosen["seed"]
    assert LPVDS.settings_of(selected.model_)["seed"] == sel.chosen["seed"]
    assert f"mixture seed {sel.chosen['seed']} of 0, 1, 2" in sel.describe()


def test_no_selection_when_the_mixture_is_given_or_the_data_are_larger(planar):
    assert LPVDS(mixture="position", n_components=2, check_samples=500).fit_demos(planar).selection_ is None
    three = make_demos(SELECT_MAX_N + 1, seed=0)
    assert LPVDS(n_components=2, check_samples=500, layout="per-joint").fit_demos(three).selection_ is None


def test_a_bad_mixture_is_refused_before_any_work(planar):
    from lpvds.errors import SettingsError
    with pytest.raises(SettingsError, match="mixture must be auto, position or direction"):
        LPVDS(mixture="shape").fit_demos(planar)
