"""The finetuner refuses a retained list whose demos the curator read with another topic
mapping than its own (``CurationResult.mapping_hash``): the kept ids would be trained on other
columns than the ones they were scored on."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

from athena_msgs.msg import CurationResult, DemoScore  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.episodes.mapping import ATHENA, load_mapping  # noqa: E402
from athena_ros.nodes.common import LATCHED  # noqa: E402
from tests.nodes_harness import NodeProcess, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> Path:
    from athena_ros.sim.record import record_dataset

    root = tmp_path_factory.mktemp("bags")
    record_dataset(root / "ds", ["lift_right"], 2, seed=5)
    return root


def test_a_result_read_with_another_mapping_is_refused(bags: Path, tmp_path: Path) -> None:
    import rclpy

    from athena_ros.episodes.reader import list_episodes

    ids = [i.episode_id for i in list_episodes(bags / "ds")]
    lerobot = load_mapping("lerobot_aloha")
    msg = CurationResult(dataset="ds", method="jerk", ratio=0.5, mapping="lerobot_aloha",
                         mapping_hash=lerobot.digest, source_format="lerobot")
    msg.demos = [DemoScore(episode_id=e, task="lift_right", score=1.0, kept=True) for e in ids]
    node = NodeProcess("finetuner", tmp_path, {
        "bag_root": str(bags), "checkpoint_root": str(tmp_path / "ckpt"), "steps": 2,
        "preset": "tiny", "batch_size": 8})
    statuses: list[str] = []
    try:
        with ros_context() as context:
            client = rclpy.create_node("mapping_test", context=context)
            client.create_subscription(
                DiagnosticArray, "/diagnostics",
                lambda a: statuses.extend(s.message for s in a.status), 50)
            publisher = client.create_publisher(CurationResult, "/athena/retained_demos",
                                                LATCHED)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(client)
            publisher.publish(msg)
            wait_for(executor, lambda: any("set its mapping parameter" in s for s in statuses),
                     "the refusal on /diagnostics", 120, [node])
            executor.shutdown()
    finally:
        node.stop()
    refusal = next(s for s in statuses if "set its mapping parameter" in s)
    assert f"mapping 'lerobot_aloha' (content {lerobot.digest})" in refusal
    assert f"reads with 'athena' (content {ATHENA.digest})" in refusal
    assert not (tmp_path / "ckpt").exists() or not any((tmp_path / "ckpt").iterdir())
