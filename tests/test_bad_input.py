"""One bad episode is a named skip or a clear refusal, never a crash or a silently
wrong result; the reader's alignment; ``--out``; what the curator publishes."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from athena_ros.cli import main as cli
from athena_ros.curation.job import CurationError, curate
from athena_ros.episodes import EpisodeWriter, read_episode
from athena_ros.episodes.mapping import TopicMapping
from tests import bad_datasets as B

REPO = Path(__file__).resolve().parents[1]
INTERBOTIX = REPO / "config" / "mappings" / "interbotix_aloha.yaml"


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """Two good demos and two labeled rollouts per task, copied for each case."""
    root = tmp_path_factory.mktemp("good") / "ds"
    B.good_dataset(root, demos_per_task=2, rollouts_per_task=2)
    return root


def _with_bad(good: Path, tmp_path: Path, builder) -> Path:
    ds = tmp_path / "bags" / "ds"
    shutil.copytree(good, ds)
    builder(ds)
    return ds


def _good_demo_ids(good: Path) -> list[str]:
    return sorted(p.name for p in good.iterdir() if p.name.startswith("demo-"))


@pytest.mark.parametrize("case", sorted(B.SKIPPED))
def test_bad_entry_is_a_named_skip(case: str, good: Path, tmp_path: Path) -> None:
    builder, reason = B.SKIPPED[case]
    ds = _with_bad(good, tmp_path, builder)
    before = B.tree_digest(ds)
    outcome = curate(ds, "tss", 0.5)
    assert sorted(d.episode_id for d in outcome.demos) == _good_demo_ids(good)
    assert any(re.search(reason, s) for s in outcome.skipped), outcome.skipped
    assert B.tree_digest(ds) == before


@pytest.mark.parametrize("case", sorted(B.REFUSED))
def test_ambiguous_ids_refuse_the_dataset(case: str, good: Path, tmp_path: Path) -> None:
    builder, reason = B.REFUSED[case]
    ds = _with_bad(good, tmp_path, builder)
    with pytest.raises(CurationError, match=reason):
        curate(ds, "tss", 0.5)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    import torch

    from athena_ros.policy.checkpoint import save_checkpoint
    from athena_ros.policy.model import FlowMatchingPolicy
    from tests.policy_helpers import tiny_config

    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny",
                           FlowMatchingPolicy(tiny_config()), {})


def small_config(store: Path):
    from athena_ros.influence.config import (
        FeaturizeConfig,
        HessianConfig,
        InfluenceConfig,
        ProjectionConfig,
        StoreConfig,
    )

    return InfluenceConfig(projection=ProjectionConfig(k_in=4, k_out=4),
                           featurize=FeaturizeConfig(num_draws=1),
                           hessian=HessianConfig(rank=8, oversampling=4),
                           store=StoreConfig(root=str(store)))


@pytest.mark.parametrize("case", ["NaN in a labeled rollout", "label maybe",
                                  "13 positions for 14 names"])
def test_athena_skips_a_bad_episode(case: str, good: Path, tmp_path: Path,
                                    tiny_checkpoint: Path) -> None:
    builder, reason = B.SKIPPED[case]
    ds = _with_bad(good, tmp_path, builder)
    outcome = curate(ds, "athena", 0.5, tiny_checkpoint, small_config(tmp_path / "features"))
    assert outcome.rollouts_used == 4  # the good ones; `maybe` is not a failure
    assert sorted(d.episode_id for d in outcome.demos) == _good_demo_ids(good)
    assert any(re.search(reason, s) for s in outcome.skipped), outcome.skipped


def test_featurization_failure_is_a_skip(good: Path, tmp_path: Path,
                                         tiny_checkpoint: Path) -> None:
    """Finite but absurd values overflow the gradients: that demo is skipped, not the run."""
    a = B.arrays(99)
    a["actions"][:, :6] = 1e30
    ds = _with_bad(good, tmp_path, lambda root: B.demo(root, "demo-bad", B.TASKS[0], 99,
                                                       arrays=a))
    outcome = curate(ds, "athena", 0.5, tiny_checkpoint, small_config(tmp_path / "features"))
    assert sorted(d.episode_id for d in outcome.demos) == _good_demo_ids(good)
    assert any(re.search(r"demo-bad: training_loss featurization failed: FloatingPointError", s)
               for s in outcome.skipped), outcome.skipped


def test_nothing_usable_left_says_why(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    B.nan_action(ds)
    with pytest.raises(CurationError, match="no readable demo.*non-finite actions"):
        curate(ds, "tss", 0.5)


def test_interbotix_positions_short_is_a_named_skip(tmp_path: Path) -> None:
    import subprocess
    import sys

    from rosbags.rosbag2 import StoragePlugin, Writer

    from tests.scripts import write_interbotix_bags as W

    ds = tmp_path / "aloha"
    ds.mkdir()
    subprocess.run([sys.executable, str(REPO / "tests/scripts/write_interbotix_bags.py"),
                    str(ds), "2"], check=True, timeout=120)
    (ds / "expected.npz").unlink()
    with Writer(ds / "episode_bad", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic in ("/follower_left/joint_states", "/follower_right/joint_states",
                      "/leader_left/joint_states", "/leader_right/joint_states"):
            conn = writer.add_connection(topic, W.JointState.__msgtype__, typestore=W.TS)
            for t in range(10):
                names = W.FOLLOWER
                positions = np.zeros(len(names) - (1 if t == 4 else 0))
                msg = W.joint_state(names, positions, 10**9 + t * 20_000_000)
                msg.velocity = np.zeros(len(positions))
                writer.write(conn, 10**9 + t * 20_000_000,
                             W.TS.serialize_cdr(msg, W.JointState.__msgtype__))
    outcome = curate(ds, "tss", 0.5, mapping=TopicMapping.from_yaml(INTERBOTIX),
                     task="transfer_cube")
    assert sorted(d.episode_id for d in outcome.demos) == ["episode_000", "episode_001"]
    assert any(re.search(r"episode_bad.*joint_states message 4 has 8 positions for 9", s)
               for s in outcome.skipped), outcome.skipped


def test_gripper_outside_its_calibrated_range_warns(good: Path, tmp_path: Path) -> None:
    a = B.arrays(99)
    a["qpos"][3, 6] = 2.02
    ds = _with_bad(good, tmp_path, lambda root: B.demo(root, "demo-bad", B.TASKS[0], 99,
                                                       arrays=a))
    episode = read_episode(ds / "demo-bad")
    (warning,) = episode.warnings
    assert re.search(r"demo-bad.*state left_gripper .*outside its calibrated range \[0, 1\] at 1 "
                     r"samples \(e.g. 2.02 at sample 3\)", warning)
    outcome = curate(ds, "tss", 0.5)
    assert "demo-bad" in [d.episode_id for d in outcome.demos]
    assert outcome.warnings == [warning]


def test_a_warning_on_every_rollout_is_logged_once(good: Path, tmp_path: Path, caplog,
                                                   monkeypatch) -> None:
    from athena_ros.episodes.readers import rosbag2

    monkeypatch.setattr(rosbag2, "_warned", set())

    def two_bad(root: Path) -> None:
        for name, step, value in (("demo-bad1", 3, 2.02), ("demo-bad2", 7, 1.5)):
            a = B.arrays(99)
            a["qpos"][step, 6] = value
            B.demo(root, name, B.TASKS[0], 99, arrays=a)

    ds = _with_bad(good, tmp_path, two_bad)
    with caplog.at_level("DEBUG", logger=rosbag2.__name__):
        first, second = read_episode(ds / "demo-bad1"), read_episode(ds / "demo-bad2")
    levels = {r.getMessage().split(" (episode")[0]: r.levelname for r in caplog.records
              if "calibrated range" in r.getMessage()}
    assert levels == {str(ds / "demo-bad1"): "WARNING", str(ds / "demo-bad2"): "DEBUG"}
    assert "1.5 at sample 7" in second.warnings[0] and "2.02 at sample 3" in first.warnings[0]


def _late_stream_bag(root: Path, late_steps: int, early_steps: int = 0) -> tuple[Path, dict]:
    """The right arm's joint states start ``late_steps`` late and end ``early_steps`` early."""
    a = B.arrays(5)
    right = range(late_steps, B.T - early_steps)
    path = B.raw_bag(root, "demo-late", lambda w, t, ts: B.write_step(
        w, t, ts, a, right=t in right))
    return path, a


def test_late_stream_uses_the_common_window_only(tmp_path: Path) -> None:
    path, a = _late_stream_bag(tmp_path / "ds", late_steps=5, early_steps=3)
    episode = read_episode(path)
    kept = slice(5, B.T - 3)
    assert episode.length == B.T - 8
    np.testing.assert_array_equal(episode.timestamps_ns, B.stamps()[kept])
    np.testing.assert_array_equal(episode.qpos[:, 7:], a["qpos"][kept, 7:])  # never the future
    np.testing.assert_array_equal(episode.actions, a["actions"][kept])
    (warning,) = episode.warnings
    assert "used 12 of 20 samples" in warning
    assert "trimmed 0.100 s at the start and 0.060 s at the end" in warning


def test_nearest_stamp_sync_to_the_action_clock(tmp_path: Path) -> None:
    """States stamped 3 ms after their action belong to that action, not to the next one."""
    a = B.arrays(6)
    with EpisodeWriter(tmp_path, "ds", "demo-offset", kind="demo", task="lift_left") as w:
        for t, ts in enumerate(B.stamps()[: B.T]):
            B.write_step(w, t, int(ts) + 3_000_000, a, action=False)
            w.write_raw("/action", "sensor_msgs/msg/JointState",
                        B.joint_state_cdr(B.JOINT_NAMES, a["actions"][t], int(ts)), int(ts))
    episode = read_episode(tmp_path / "ds" / "demo-offset")
    np.testing.assert_array_equal(episode.qpos, a["qpos"][: B.T])


def test_out_decides_where_every_output_goes(good: Path, tmp_path: Path, monkeypatch) -> None:
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    ds = tmp_path / "bags" / "ds"
    shutil.copytree(good, ds)
    out = tmp_path / "out" / "result.json"
    assert cli(["curate", "--bags", str(ds), "--method", "tss", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["method"] == "tss"
    assert (out.parent / "curation_tss_scores.png").is_file()
    assert not (tmp_path / "bags" / "ds_report").exists()
    outdir = tmp_path / "reportdir"
    assert cli(["curate", "--bags", str(ds), "--method", "random", "--out", str(outdir)]) == 0
    assert (outdir / "curation_random.json").is_file()
    assert not (tmp_path / "bags" / "ds_report").exists()
    assert list(work.iterdir()) == []


def test_curation_result_message_lists_the_skipped(good: Path, tmp_path: Path) -> None:
    pytest.importorskip("rclpy", reason="ROS 2 wheels are installed by `make setup`")
    from builtin_interfaces.msg import Time

    from athena_ros.nodes.curator import result_msg

    ds = _with_bad(good, tmp_path, B.kind_teleop)
    outcome = curate(ds, "tss", 0.5)
    msg = result_msg(outcome, Time())
    assert list(msg.skipped) == outcome.skipped and "teleop" in msg.skipped[0]
