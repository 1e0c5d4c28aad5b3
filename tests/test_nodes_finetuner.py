"""The finetuner node fine-tunes from a pretrained base (parameter ``init``), or hands the
retained list to the user's own trainer (parameter ``trainer``, a command), and announces the
new checkpoint on /athena/policy_updates either way."""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.ros_required import require

require("rclpy")

from athena_msgs.msg import CurationResult, DemoScore, PolicyUpdate  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.nodes.common import LATCHED  # noqa: E402
from athena_ros.policy.checkpoint import read_config  # noqa: E402
from tests.nodes_harness import NodeProcess, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RECIPE = {"name": "tiny", "corpus": {"tasks": ["lift_right"], "episodes_per_task": 2,
                                     "seed": 902},
          "vocabulary": ["lift_left", "lift_right"], "policy": {"preset": "tiny"},
          "train": {"steps": 6, "batch_size": 8, "seed": 1, "warmup_steps": 2}}

# A tiny trainer of the user's: it copies the retained list it was given into the checkpoint
# directory it was asked for, with a config.json giving its steps and loss.
TRAINER = """
import json, pathlib, sys
listing, out = json.loads(pathlib.Path(sys.argv[1]).read_text()), pathlib.Path(sys.argv[2])
out.mkdir(parents=True)
(out / "retained.json").write_text(json.dumps(listing))
(out / "config.json").write_text(json.dumps({"step": 7, "loss_ema": 0.25}))
"""


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> Path:
    from athena_ros.sim.record import record_dataset

    root = tmp_path_factory.mktemp("bags")
    record_dataset(root / "ds", ["lift_right"], 3, seed=5)
    return root


def _result(kept: list[str], dropped: list[str]) -> CurationResult:
    msg = CurationResult(dataset="ds", method="athena", ratio=0.34)
    msg.demos = [DemoScore(episode_id=e, task="lift_right", score=1.0, kept=True) for e in kept]
    msg.demos += [DemoScore(episode_id=e, task="lift_right", score=-1.0, kept=False)
                  for e in dropped]
    return msg


def _update_for(node: NodeProcess, msg: CurationResult, timeout: float = 240.0,
                after: str = "") -> PolicyUpdate:
    """Publish ``msg`` to the running finetuner; the PolicyUpdate it announces (with
    ``after``, the first whose checkpoint is not that one: the update topic is latched)."""
    import rclpy

    updates: list[PolicyUpdate] = []
    with ros_context() as context:
        client = rclpy.create_node("finetuner_test", context=context)
        client.create_subscription(
            PolicyUpdate, "/athena/policy_updates",
            lambda u: updates.append(u) if u.checkpoint_path != after else None, LATCHED)
        publisher = client.create_publisher(CurationResult, "/athena/retained_demos", LATCHED)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(client)
        publisher.publish(msg)
        wait_for(executor, lambda: bool(updates), "PolicyUpdate", timeout, [node])
        executor.shutdown()
    return updates[0]


def test_a_user_trainer_command_gets_the_retained_list(bags: Path, tmp_path: Path) -> None:
    script = tmp_path / "trainer.py"
    script.write_text(TRAINER)
    command = f"{shlex.quote(sys.executable)} {shlex.quote(str(script))} {{retained}} {{out}}"
    node = NodeProcess("finetuner", tmp_path, {
        "bag_root": str(bags), "checkpoint_root": str(tmp_path / "ckpt"), "trainer": command})
    try:
        update = _update_for(node, _result(["demo-lift_right-0000", "demo-lift_right-0002"],
                                           ["demo-lift_right-0001"]))
    finally:
        node.stop()
    out = Path(update.checkpoint_path)
    assert out.parent == (tmp_path / "ckpt").resolve()
    listing = json.loads((out / "retained.json").read_text())
    assert listing["kept"] == ["demo-lift_right-0000", "demo-lift_right-0002"]
    assert listing["dataset_dir"] == str((bags / "ds").resolve())
    assert listing["method"] == "athena" and listing["request"]["init"] == "scratch"
    assert (update.steps, update.final_loss) == (7, 0.25)
    assert update.retained_ids == ["demo-lift_right-0000", "demo-lift_right-0002"]


def test_the_finetuner_fine_tunes_from_a_base(bags: Path, tmp_path: Path) -> None:
    from athena_ros.policy.base import build_base, load_recipe

    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(RECIPE))
    cache = tmp_path / "bases"
    base = build_base(load_recipe(recipe), cache, progress=False)
    node = NodeProcess("finetuner", tmp_path, {
        "bag_root": str(bags), "checkpoint_root": str(tmp_path / "ckpt"), "init": base.key,
        "cache_dir": str(cache), "steps": 4, "batch_size": 8})
    try:
        update = _update_for(node, _result(["demo-lift_right-0001"],
                                           ["demo-lift_right-0000", "demo-lift_right-0002"]))
    finally:
        node.stop()
    config = read_config(update.checkpoint_path)
    assert config["lineage"]["base"] == base.key and config["lineage"]["steps_from_base"] == 4
    assert config["episodes"] == ["demo-lift_right-0001"] and update.steps == 4
    assert config["policy"] == read_config(base.path)["policy"]


def test_a_segment_result_in_the_report_trains_on_its_kept_stretches(bags: Path,
                                                                     tmp_path: Path) -> None:
    """The curator's result file of the message handed (its report beside the dataset) is a
    segment curation: the finetuner trains on the kept stretches only, through the request's
    curation field; a message that is not that file's result trains its kept demos whole."""
    from athena_ros.curation.job import CurationOutcome, DemoResult
    from athena_ros.curation.stretches import DemoFrames, Stretch
    from athena_ros.episodes.reader import load_episodes

    episodes, _ = load_episodes(bags / "ds")
    ids = [e.episode_id for e in episodes]
    n, ts = episodes[0].length, episodes[0].timestamps_ns
    cut = [(0, 40, True), (40, 60, False), (60, n, True)]
    frames = DemoFrames(ids[0], n, [Stretch(a, b, k, 0.0, int(ts[a]), int(ts[b - 1]))
                                    for a, b, k in cut])
    msg = _result([ids[0], ids[2]], [ids[1]])
    outcome = CurationOutcome(
        dataset="ds", method="athena", ratio=0.34, checkpoint_id="", tasks={}, rollouts_used=0,
        demos=[DemoResult(d.episode_id, d.task, d.score, d.kept) for d in msg.demos],
        granularity="segment", frames=[frames.to_dict()])
    report = bags / "ds_report"
    report.mkdir(exist_ok=True)
    (report / "curation_athena.json").write_text(json.dumps(outcome.to_dict()))
    node = NodeProcess("finetuner", tmp_path, {
        "bag_root": str(bags), "checkpoint_root": str(tmp_path / "ckpt"), "preset": "tiny",
        "steps": 2, "batch_size": 8})
    try:
        first = _update_for(node, msg).checkpoint_path
        trimmed = read_config(first)
        other = _result([ids[0], ids[2]], [ids[1]])
        other.demos[0].score = 0.5  # another curation than the file's
        time.sleep(1.1)  # checkpoint directories are named to the second
        whole_update = _update_for(node, other, after=first).checkpoint_path
        whole = read_config(whole_update)
        # The message names its result file (a curator writing elsewhere): read when it lies
        # under the bag root, never when it lies outside.
        (report / "curation_athena.json").rename(moved := bags / "moved.json")
        named = _result([ids[0], ids[2]], [ids[1]])
        named.granularity, named.result_file = "segment", str(moved)
        time.sleep(1.1)
        by_name = _update_for(node, named, after=whole_update).checkpoint_path
        outside = tmp_path / "outside.json"
        outside.write_text(moved.read_text())
        named.result_file = str(outside)
        time.sleep(1.1)
        not_read = read_config(_update_for(node, named, after=by_name).checkpoint_path)
        by_name = read_config(by_name)
    finally:
        node.stop()
    assert by_name["num_samples"] == trimmed["num_samples"] and "curation" in by_name
    assert "curation" not in not_read
    lengths = {e.episode_id: e.length for e in episodes}
    assert trimmed["episodes"] == whole["episodes"] == [ids[0], ids[2]]
    assert trimmed["num_samples"] == (n - 20) + lengths[ids[2]]
    assert trimmed["curation"]["granularity"] == "segment"
    assert trimmed["trimmed_episodes"] == [ids[0]]
    assert whole["num_samples"] == n + lengths[ids[2]] and "curation" not in whole
