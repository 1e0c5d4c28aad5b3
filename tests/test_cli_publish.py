"""`athena-ros curate --publish` reaches a live graph; `athena-ros label` refuses a
path-like id (its verdicts from a live labeler: tests/test_labels_verdict.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import CurationResult  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.curation.job import CurationOutcome, DemoResult  # noqa: E402
from athena_ros.nodes.common import LATCHED  # noqa: E402
from tests.rosgraph import ros_context, spin_until  # noqa: E402

pytestmark = pytest.mark.ros


def _run_cli(args: list[str]) -> subprocess.Popen:
    code = "import sys; from athena_ros.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parents[1])


def test_label_cli_rejects_a_path_like_id() -> None:
    proc = _run_cli(["label", "../escape", "--success"])
    out, _ = proc.communicate(timeout=30)
    assert "invalid episode id" in out and proc.returncode == 2


def test_publish_result_reaches_a_subscriber() -> None:
    outcome = CurationOutcome(
        dataset="d", method="tss", ratio=0.5, checkpoint_id="", rollouts_used=0,
        demos=[DemoResult("a", "t", 1.0, True), DemoResult("b", "t", 0.0, False)],
        tasks={"t": {"total": 2, "kept": 1}},
    )
    code = (
        "import json, sys; from athena_ros.curation.job import CurationOutcome;"
        "from athena_ros.nodes.publish import publish_result;"
        "publish_result(CurationOutcome.from_dict(json.loads(sys.argv[1])))"
    )
    received: list[CurationResult] = []
    with ros_context() as context:
        node = rclpy.create_node("finetuner_stand_in", context=context)
        node.create_subscription(CurationResult, "/athena/retained_demos", received.append,
                                 LATCHED)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(outcome.to_dict())])
        assert spin_until(executor, lambda: bool(received), 30)
        proc.wait(timeout=30)
        executor.shutdown()
    assert [(d.episode_id, d.kept) for d in received[0].demos] == [("a", True), ("b", False)]
