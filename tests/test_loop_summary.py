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
