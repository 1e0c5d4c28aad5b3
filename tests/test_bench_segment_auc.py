"""The frame-level location AUC (athena_ros.bench.segment_auc) on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.bench.segment_auc import frame_auc, frame_mask, location_auc
from athena_ros.curation.stretches import Timesteps


def _timesteps(demos: dict[str, tuple[list[float], list[float]]]) -> Timesteps:
    ids = list(demos)
    lengths = [len(demos[i][0]) for i in ids]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    local = np.concatenate([demos[i][0] for i in ids]).astype(np.float64)
    cross = np.concatenate([demos[i][1] for i in ids]).astype(np.float64)
    return Timesteps(ids, offsets, local, cross)


def test_perfect_inverted_and_tied_locators():
    truth = [[1, 3]]
    assert frame_auc([5.0, -1.0, -2.0, 4.0, 6.0], truth) == 1.0  # defective frames lowest
    assert frame_auc([-5.0, 1.0, 2.0, -4.0, -6.0], truth) == 0.0  # highest
    assert frame_auc([0.3] * 5, truth) == 0.5  # every pair tied
    # two ranges, frames 0 and 3 of [1, 2, 3, 4, 5]: 1 beats 2, 3, 5 (3 wins); 4 beats 5 only
    # (1 win): 4 of the 2 x 3 pairs
    assert frame_auc([1.0, 2.0, 3.0, 4.0, 5.0], [[0, 1], [3, 4]]) == pytest.approx(4 / 6)
    # a tie counts one half: frame 0 (2) vs 2 (tie), 3, 3 -> (0.5 + 1 + 1) / 3
    assert frame_auc([2.0, 2.0, 3.0, 3.0], [[0, 1]]) == pytest.approx(2.5 / 3)


def test_nothing_to_tell_apart_and_bad_ranges():
    assert frame_auc([1.0, 2.0], [[0, 2]]) is None  # all defective
    assert frame_auc([1.0, 2.0], []) is None  # none
    with pytest.raises(ValueError, match="not inside"):
        frame_auc([1.0, 2.0, 3.0], [[2, 4]])  # past the demo's end: a truth of other frames
    with pytest.raises(ValueError, match="not inside"):
        frame_mask(3, [[2, 2]])  # empty
    with pytest.raises(ValueError, match="one score per frame"):
        frame_auc(np.zeros((3, 2)), [[0, 1]])
    np.testing.assert_array_equal(frame_mask(5, [[0, 1], [3, 5]]), [1, 0, 0, 1, 1])


def test_location_auc_scores_local_plus_cross_per_demo_then_per_kind():
    ts = _timesteps({
        # local alone points at frame 0, the cross part moves the lowest sum to frames 2-3:
        # sums [2, 1, -1, -1] -> perfect on [2, 4)
        "a": ([0.0, 1.0, 1.0, 1.0], [2.0, 0.0, -2.0, -2.0]),
        # sums [-1, 0, 1]: the defective frame 2 is the highest -> 0
        "b": ([-1.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
        # sums [3, 1, 2]: the defective frame 1 is below both others -> 1
        "c": ([3.0, 1.0, 2.0], [0.0, 0.0, 0.0]),
        "d": ([1.0, 2.0], [0.0, 0.0]),  # every frame defective: no AUC
        "clean": ([0.0, 0.0], [0.0, 0.0]),  # scored, not in the truth: ignored
    })
    truth = {"a": [[2, 4]], "b": [[2, 3]], "c": [[1, 2]], "d": [[0, 2]], "gone": [[0, 1]]}
    kinds = {"a": "pause", "b": "pause", "c": "regrasp", "d": "regrasp", "gone": "pause"}
    out = location_auc(ts, truth, kinds)
    assert out["per_demo"] == {"a": 1.0, "b": 0.0, "c": 1.0}
    assert out["per_kind"] == {"pause": {"auc": 0.5, "demos": 2},
                               "regrasp": {"auc": 1.0, "demos": 1}}
    assert out["auc"] == pytest.approx(0.75)  # the mean of the kinds' means
    assert out["demo_mean"] == pytest.approx(2 / 3)  # the mean over demos differs
    assert out["skipped"] == ["d"] and out["missing"] == ["gone"]

    # another score: the local contribution only; demo a's frame 0 is now its lowest
    local = location_auc(ts, truth, kinds, score=lambda loc, cross: loc)
    # a: local [0, 1, 1, 1], defective frames 2, 3 (1, 1) vs 0 (0) lose, vs 1 (1) tie -> 1/4
    assert local["per_demo"]["a"] == pytest.approx(0.25)
    # without kinds: one kind
    assert set(location_auc(ts, truth)["per_kind"]) == {"all"}
    assert location_auc(ts, {"gone": [[0, 1]]})["auc"] is None
