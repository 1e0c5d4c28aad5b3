"""The summary `make demo` prints, from the messages of a round."""

from __future__ import annotations

from pathlib import Path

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
    out = summary(LoopConfig(bag_root=Path("bags"), dataset="sim_demo"), defects,
                  Path("bags/sim_demo_policy"), result, update, {"lift_left": "1/10"},
                  {"lift_left": "4/10"})
    assert out["kept_per_task"] == {"lift_left": "3/5"}
    assert out["removed_per_defect"] == {"clean": "1/2", "jitter": "1/2", "sloppy": "0/1"}
    assert (out["success_before"], out["success_after"]) == ({"lift_left": "1/10"},
                                                             {"lift_left": "4/10"})
    assert out["curated_checkpoint"] == "bags/checkpoints/x"
    assert out["success_change"].startswith("1/10 -> 4/10: +30.0 points, 95% interval [")


def test_success_change_interval_is_newcombes() -> None:
    from athena_ros.nodes.loop import success_change
    from athena_ros.policy.evaluate import difference_interval

    # Newcombe (1998), Stat. Med. 17:873, example (a): 56/70 - 48/80 = 0.2, method 10
    lo, hi = difference_interval(48, 80, 56, 70)
    assert (round(lo, 4), round(hi, 4)) == (0.0524, 0.3339)
    text = success_change({"a": "20/40", "b": "28/40"}, {"a": "30/35", "b": "26/35"})
    assert text == "48/80 -> 56/70: +20.0 points, 95% interval [+5.2, +33.4]"
