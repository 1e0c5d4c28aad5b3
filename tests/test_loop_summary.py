"""The summary `make demo` prints, from the messages of a round."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from athena_msgs.msg import CurationResult, DemoScore, PolicyUpdate, TaskCount

from athena_ros.nodes.loop import LoopConfig, summary


def test_summary_counts_removed_demos_per_defect() -> None:
    kept = {"d0": True, "d1": False, "d2": False, "d3": True, "d4": True}
    defects = {"d0": "clean", "d1": "jitter", "d2": "clean", "d3": "jitter", "d4": "sloppy"}
    result = CurationResult(
        method="athena", ratio=0.4,
        demos=[DemoScore(episode_id=e, task="lift_left", score=0.0, kept=k)
               for e, k in kept.items()],
        tasks=[TaskCount(task="lift_left", total=5, kept=3)],
    )
    update = PolicyUpdate(checkpoint_path="bags/checkpoints/x")
    before = {"lift_left": [True] + [False] * 9}
    after = {"lift_left": [True, True, True, True] + [False] * 6}
    out = summary(LoopConfig(bag_root=Path("bags"), dataset="sim_demo"), defects,
                  Path("bags/sim_demo_policy"), result, update, before, after)
    assert out["kept_per_task"] == {"lift_left": "3/5"}
    assert out["removed_per_defect"] == {"clean": "1/2", "jitter": "1/2", "sloppy": "0/1"}
    assert (out["success_before"], out["success_after"]) == ({"lift_left": "1/10"},
                                                             {"lift_left": "4/10"})
    assert out["curated_checkpoint"] == "bags/checkpoints/x"
    assert out["success_change"].startswith("1/10 -> 4/10: +30.0 points, paired 95% interval [")


def difference_interval(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float]:
    """Newcombe's (1998a, method 10) interval of k2/n2 - k1/n1 for independent samples: the
    paired interval's reference where the correlation term is 0."""
    from athena_ros.policy.evaluate import wilson_interval

    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson_interval(k1, n1), wilson_interval(k2, n2)
    d = p2 - p1
    return (d - math.sqrt((p2 - l2) ** 2 + (u1 - p1) ** 2),
            d + math.sqrt((u2 - p2) ** 2 + (p1 - l1) ** 2))


def test_paired_interval_is_newcombes() -> None:
    from athena_ros.policy.evaluate import paired_difference_interval

    # the reference itself: Newcombe (1998a), Stat. Med. 17:873, example (a), 56/70 - 48/80
    lo, hi = difference_interval(48, 80, 56, 70)
    assert (round(lo, 4), round(hi, 4)) == (0.0524, 0.3339)

    # Newcombe (1998b), Stat. Med. 17:2635, example (a): 36 pairs succeed in both, 12 only
    # in the first, 2 only in the second, 0 in neither; method 10 gives 0.0569 to 0.3404
    first = [True] * 36 + [True] * 12 + [False] * 2
    second = [True] * 36 + [False] * 12 + [True] * 2
    lo, hi = paired_difference_interval(second, first)
    assert (round(lo, 4), round(hi, 4)) == (0.0569, 0.3404)
    # the other way round: the same interval, negated
    lo2, hi2 = paired_difference_interval(first, second)
    assert (lo2, hi2) == pytest.approx((-hi, -lo))
    # phi = 0 (ad - bc between 0 and n/2 after the correction): the two intervals combine as
    # for independent samples of the same size
    before = [True] * 5 + [False] * 5 + [True] * 5 + [False] * 5
    after = [True] * 5 + [True] * 5 + [False] * 5 + [False] * 5
    assert paired_difference_interval(before, after) == pytest.approx(
        difference_interval(10, 20, 10, 20))
    with pytest.raises(ValueError):
        paired_difference_interval([True], [True, False])


def test_success_change_pairs_the_rounds_episode_by_episode() -> None:
    from athena_ros.nodes.loop import success_change
    from athena_ros.policy.evaluate import paired_difference_interval

    before = {"a": [False, False, True, False], "b": [True, False]}
    after = {"a": [True, True, True, False], "b": [True, True, False]}  # b's third: no pair
    lo, hi = paired_difference_interval([False, False, True, False, True, False],
                                        [True, True, True, False, True, True])
    assert success_change(before, after) == (
        f"2/6 -> 5/6: +50.0 points, paired 95% interval [{100 * lo:+.1f}, {100 * hi:+.1f}]")
    # rounds that agree on most episodes: a narrower interval than independent samples'
    lo, hi = paired_difference_interval([True] * 6 + [False] * 14,
                                        [True] * 10 + [False] * 10)
    ind_lo, ind_hi = difference_interval(6, 20, 10, 20)
    assert hi - lo < 0.9 * (ind_hi - ind_lo)
    assert success_change({"a": [True]}, {}) == "no rollout ran in both rounds"
