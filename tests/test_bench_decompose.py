"""``bench decompose``'s bookkeeping on hand-made inputs: which draw sets are united, which
rollouts form each set, bootstrap resamples stay within each task's set, the summary of
identical members, and the refusal of evaluation seeds."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from athena_ros.bench import decompose
from athena_ros.bench.decompose_stats import _summary, bootstrap_rows, rollout_set, union_names


def test_draw_set_unions_are_disjoint_pairs_and_all() -> None:
    assert union_names([0, 1, 2, 3]) == ["01", "23", "0123"]
    assert union_names([0, 1]) == ["01"]
    assert union_names([0, 1, 2]) == ["01", "012"]
    assert union_names([0]) == []


def test_rollout_sets_split_each_task_by_index() -> None:
    ids = [f"rollout-{t}-{i:04d}" for t in ("lift_left", "lift_right") for i in range(4)]
    assert rollout_set(ids, 2, "A").tolist() == [1, 1, 0, 0, 1, 1, 0, 0]
    assert rollout_set(ids, 2, "B").tolist() == [0, 0, 1, 1, 0, 0, 1, 1]
    assert rollout_set(ids, 2, "AB").all()


def test_bootstrap_resamples_each_tasks_rollouts_within_the_set() -> None:
    tasks = np.array(["a"] * 4 + ["b"] * 4)
    base = np.array([1, 1, 0, 0, 1, 1, 1, 0], dtype=bool)
    for b in range(20):
        idx = bootstrap_rows(tasks, base, 7, b)
        assert base[idx].all()
        assert (tasks[idx] == "a").sum() == 2 and (tasks[idx] == "b").sum() == 3
    assert bootstrap_rows(tasks, base, 7, 3).tolist() == bootstrap_rows(tasks, base, 7, 3).tolist()


def test_summary_of_identical_and_reversed_members() -> None:
    x = np.arange(6.0)

    def quality(scores: np.ndarray) -> dict[str, float]:
        return {"auc_strata": float(scores[0] < scores[-1])}

    same = _summary([x, x, x], quality)
    assert same["spearman"] == pytest.approx(1.0) and same["auc_range"] == 0.0
    assert len(same["spearman_pairs"]) == 3
    flipped = _summary([x, -x], quality)
    assert flipped["spearman"] == pytest.approx(-1.0) and flipped["auc_range"] == 1.0


def test_evaluation_seeds_are_refused() -> None:
    parser = argparse.ArgumentParser()
    decompose.add_arguments(parser)
    with pytest.raises(SystemExit, match="evaluation seeds"):
        decompose.settings(parser.parse_args(["--dev-seeds", "100", "3"]))
    assert decompose.settings(parser.parse_args(["--dev-seeds", "101"]))["seeds"] == [101]
