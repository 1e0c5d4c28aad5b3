"""The loop round with the vision policy on a real graph: sim_robot renders
and publishes its cameras, the recorder records them, the policy trains on images,
policy_runner acts from live camera frames, the curator featurizes the conv encoder, and the
finetuner trains a vision policy on the retained demos."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

from athena_ros.episodes.mapping import ATHENA  # noqa: E402
from athena_ros.episodes.reader import list_episodes, read_episode  # noqa: E402
from athena_ros.nodes.loop import CurationLoop, LoopConfig  # noqa: E402
from athena_ros.policy.checkpoint import read_config, read_spec  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_loop_round_with_the_vision_policy(tmp_path: Path) -> None:
    cfg = LoopConfig(
        bag_root=tmp_path / "bags", dataset="vision", tasks=("lift_right",),
        demos_per_task=3, rollouts_per_task=2, ratio=0.34, preset="tiny", train_steps=20,
        finetune_steps=10, real_time_factor=50.0, log_dir=tmp_path / "logs", obs="images",
        image_size=(12, 16), batch_size=8,
    )
    with CurationLoop(cfg, say=lambda _: None) as loop:
        loop.record_demos()
        loop.train_initial()
        spec = read_spec(loop.checkpoint)
        assert spec.cameras == ("cam_high", "cam_left_wrist", "cam_right_wrist")
        loop.start_curation_nodes()
        before = loop.run_rollouts()
        result, update = loop.curate_and_finetune()
    assert sum(len(v) for v in before.values()) == 2
    rollout = read_episode(loop.labeled()[0].path, ATHENA, spec=spec)
    assert rollout.image_stack(spec).shape[1:] == (3, 3, 12, 16)  # policy_runner's rollouts
    assert len(result.demos) == 3 and result.rollouts_used == 2
    trained = read_config(update.checkpoint_path)
    assert trained["policy"]["observation"]["cameras"] == list(spec.cameras)
    assert trained["train"]["batch_size"] == 8  # the loop's batch reaches the finetuner
    assert read_config(loop.checkpoint)["train"]["batch_size"] == 8
    assert set(trained["episodes"]) == {d.episode_id for d in result.demos if d.kept}
    assert len(list_episodes(cfg.bag_root / cfg.dataset)) == 5
