"""Selection at a filtering ratio: counts, per-task counts, deterministic tie-breaking."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.curation.select import select


def test_keeps_top_one_minus_rho():
    ids = ["d0", "d1", "d2", "d3", "d4", "d5", "d6", "d7", "d8", "d9"]
    scores = np.arange(10.0)
    tasks = ["A"] * 5 + ["B"] * 5
    sel = select(ids, scores, tasks, rho=0.3)
    assert sel.kept == ["d9", "d8", "d7", "d6", "d5", "d4", "d3"]
    assert sel.removed == ["d2", "d1", "d0"]
    assert sel.per_task_kept == {"A": 2, "B": 5} and sel.per_task_total == {"A": 5, "B": 5}
    assert select(ids, scores, tasks, rho=0.0).removed == []
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):  # the one bound of every door
        select(ids, scores, tasks, rho=1.0)
    assert len(select(ids, scores, tasks, rho=0.25).removed) == 3  # 2.5 rounds half up


def test_ties_break_by_id_independent_of_input_order():
    ids = ["c", "a", "d", "b"]
    scores = np.array([1.0, 1.0, 2.0, 1.0])
    sel = select(ids, scores, ["t"] * 4, rho=0.5)
    assert sel.kept == ["d", "a"]
    perm = [3, 2, 1, 0]
    again = select([ids[i] for i in perm], scores[perm], ["t"] * 4, rho=0.5)
    assert again.kept == sel.kept and again.removed == sel.removed


def test_bad_input():
    with pytest.raises(ValueError, match="ratio"):
        select(["a"], np.ones(1), ["t"], rho=1.5)
    with pytest.raises(ValueError, match="not unique"):
        select(["a", "a"], np.ones(2), ["t", "t"], rho=0.5)
    with pytest.raises(FloatingPointError, match="'b'"):
        select(["a", "b"], np.array([1.0, np.nan]), ["t", "t"], rho=0.5)
    with pytest.raises(ValueError, match="differ"):
        select(["a", "b"], np.ones(3), ["t", "t"], rho=0.5)
