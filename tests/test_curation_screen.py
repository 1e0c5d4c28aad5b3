"""The outlier screen in front of ATHENA (``curation.screen``), against hand-computed ranks."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.curation.screen import min_rank, task_ranks
from athena_ros.curation.select import select


def test_task_ranks_are_mid_ranks_within_each_task() -> None:
    # task a: 0.2 < 0.5 = 0.5 < 0.9 -> ranks 1, 2.5, 2.5, 4 of 4; task b: 3 < 7 -> 1, 2 of 2
    u = task_ranks(np.array([0.5, 7.0, 0.2, 0.5, 3.0, 0.9]), ["a", "b", "a", "a", "b", "a"])
    np.testing.assert_allclose(u, [2 / 4, 1.5 / 2, 0.5 / 4, 2 / 4, 0.5 / 2, 3.5 / 4])


def test_a_demo_low_in_either_scorer_is_removed_first() -> None:
    """Four demos of one task. d0: ATHENA's best, the actions' worst outlier (jitter);
    d1: ATHENA's worst, the most typical actions (the clean-looking kind); d2, d3 between."""
    athena = np.array([0.9, -0.8, 0.1, 0.3])
    outlier = np.array([-40.0, -0.2, -1.0, -1.5])
    # ATHENA ranks 4, 1, 2, 3 -> u = .875, .125, .375, .625; outlier ranks 1, 4, 3, 2 ->
    # .125, .875, .625, .375; min .125, .125, .375, .375; mean .5, .5, .5, .5; n_t = 4
    expected = np.array([0.125, 0.125, 0.375, 0.375]) + 0.5 / 16
    s = min_rank([athena, outlier], ["t"] * 4)
    np.testing.assert_allclose(s, expected)
    removed = select(["d0", "d1", "d2", "d3"], s, ["t"] * 4, 0.5).removed
    assert sorted(removed) == ["d0", "d1"]  # each scorer's own worst, not each one's two worst
    assert sorted(select(["d0", "d1", "d2", "d3"], athena, ["t"] * 4, 0.5).removed) == [
        "d1", "d2"]


def test_ties_of_the_minimum_go_to_the_mean_rank_and_tasks_compare() -> None:
    # one task of 2: d0 (u .25, .75), d1 (.75, .25) tie on min .25, mean .5 -> equal;
    # other task of 4, a demo with u (.125, .875): min .125 is below both
    s = min_rank([np.array([1.0, 2.0, 0.0, 1.0, 2.0, 3.0]),
                  np.array([2.0, 1.0, 3.0, 0.0, 1.0, 2.0])], ["x", "x", "y", "y", "y", "y"])
    assert s[0] == pytest.approx(s[1])
    assert s[2] < s[0] and s[2] == pytest.approx(0.125 + 0.5 / 16)
    # a distinct minimum is never reordered by the tie-break term
    a, b = min_rank([np.array([0.0, 1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0, 0.0])],
                    ["t"] * 4)[[0, 1]]
    assert a < b


def test_min_rank_refuses_mismatched_input() -> None:
    with pytest.raises(ValueError, match="at least one"):
        min_rank([], [])
    with pytest.raises(ValueError, match="scores for 3 task labels"):
        task_ranks(np.zeros(2), ["a", "b", "c"])
