"""Issue 6: bag-replay curation offline gives what the curator node publishes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from athena_ros.cli import main as cli

TASKS = ["lift_right", "lift_left"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, Path]:
    """Demos recorded in simulation, a tiny policy, and its labeled rollouts in one dataset."""
    root = tmp_path_factory.mktemp("offline")
    bags, ckpt = root / "bags" / "tiny", root / "tiny_policy"
    assert cli(["record-sim", "--tasks", *TASKS, "--episodes", "3", "--out", str(bags)]) == 0
    assert cli(["train", "--bags", str(bags), "--out", str(ckpt), "--preset", "tiny",
                "--steps", "40", "--no-progress"]) == 0
    assert cli(["eval", "--checkpoint", str(ckpt), "--tasks", *TASKS, "--episodes", "2",
                "--workers", "1", "--save-rollouts", str(bags), "--no-progress"]) == 0
    return bags, ckpt


@pytest.mark.slow
@pytest.mark.parametrize("method", ["athena", "cupid", "demo_score"])
def test_curate_cli_json_matches_the_curator_node(dataset, tmp_path: Path, method: str) -> None:
    pytest.importorskip("rclpy", reason="ROS 2 wheels are installed by `make setup`")
    import rclpy
    from athena_msgs.msg import CurationResult
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import LATCHED
    from tests.nodes_harness import NodeProcess, wait_for
    from tests.rosgraph import ros_context

    bags, ckpt = dataset
    out = tmp_path / "result.json"
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--ratio", "0.5",
                "--method", method, "--out", str(out)]) == 0
    offline = json.loads(out.read_text())
    assert len(offline["demos"]) == 6 and offline["rollouts_used"] == 4
    offline_kept = sorted(d["episode_id"] for d in offline["demos"] if d["kept"])
    assert len(offline_kept) == 3

    curator = NodeProcess("curator", tmp_path, {
        "bag_root": str(bags.parent), "dataset": bags.name, "checkpoint": str(ckpt),
        "method": method, "ratio": 0.5, "influence_config": "config/influence.yaml",
    })
    try:
        with ros_context() as context:
            node = rclpy.create_node("listener", context=context)
            received: list[CurationResult] = []
            node.create_subscription(CurationResult, "/athena/retained_demos", received.append,
                                     LATCHED)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            wait_for(executor, lambda: bool(received), "CurationResult", 300, [curator])
            executor.shutdown()
    finally:
        curator.stop()
    live = received[0]
    assert sorted(d.episode_id for d in live.demos if d.kept) == offline_kept
    assert live.checkpoint_id == offline["checkpoint_id"]
    by_id = {d["episode_id"]: d["score"] for d in offline["demos"]}
    for d in live.demos:
        assert d.score == pytest.approx(by_id[d.episode_id], rel=1e-6)


def test_curate_refuses_without_enough_labeled_rollouts(dataset, tmp_path: Path, capsys) -> None:
    bags, ckpt = dataset
    code = cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--ratio", "0.5",
                "--min-rollouts", "50", "--out", str(tmp_path / "r.json")])
    assert code == 1
    message = capsys.readouterr().out
    assert "4 of 4 rollouts are labeled, at least 50 needed" in message
    assert "athena-ros label" in message


def test_curate_baselines_and_bad_inputs(dataset, tmp_path: Path, capsys) -> None:
    bags, ckpt = dataset
    for method in ("random", "oracle", "tss", "distillation"):
        out = tmp_path / f"{method}.json"
        assert cli(["curate", "--bags", str(bags), "--method", method, "--ratio", "0.5",
                    "--out", str(out)]) == 0
        assert sum(d["kept"] for d in json.loads(out.read_text())["demos"]) == 3
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli(["curate", "--bags", str(empty), "--method", "random"]) == 1
    assert "no readable demo episodes" in capsys.readouterr().out
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(tmp_path / "nope")]) == 1
    assert "weights.pt" in capsys.readouterr().out
