"""`athena-ros inspect`: streams with counts and rates, facts, sync gaps, the fitting mapping,
and a proposed mapping that reads the bag when none fits."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer

from athena_ros.cli import main as cli
from athena_ros.episodes.mapping import TopicMapping
from athena_ros.episodes.reader import read_episode
from athena_ros.episodes.writer import TYPESTORE, image_cdr, joint_state_cdr
from tests.policy_helpers import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[1]
ARM = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"]


def inspect_json(path: Path, capsys) -> dict:
    capsys.readouterr()
    assert cli(["inspect", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def foreign_bag(path: Path, length: int = 25) -> None:
    """A bag with topics no installed mapping knows: /robot/*_arm/joint_states (state),
    /teleop/*_arm/joint_states (action), one camera at 12.5 Hz starting late."""
    rng = np.random.default_rng(3)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {t: writer.add_connection(t, "sensor_msgs/msg/JointState", typestore=TYPESTORE)
                 for t in ("/robot/left_arm/joint_states", "/robot/right_arm/joint_states",
                           "/teleop/left_arm/joint_states", "/teleop/right_arm/joint_states")}
        cam = writer.add_connection("/wrist_cam/image_raw", "sensor_msgs/msg/Image",
                                    typestore=TYPESTORE)
        events = []
        for t in range(length):
            ts = 1_000_000_000 + t * 20_000_000
            for conn in conns.values():
                events.append((ts, conn, joint_state_cdr(ARM, rng.uniform(0, 1, 7), ts)))
        for ts in range(1_100_000_000, 1_000_000_000 + length * 20_000_000, 80_000_000):
            events.append((ts, cam, image_cdr(np.zeros((8, 8, 3), np.uint8), ts, "cam")))
        for ts, conn, raw in sorted(events, key=lambda e: e[0]):
            writer.write(conn, ts, raw)


def test_our_bag_fits_athena_with_counts_rates_and_facts(tmp_path: Path, capsys) -> None:
    dataset = write_synthetic_dataset(tmp_path, "ds", per_task=1, length=30)
    bag = sorted(dataset.iterdir())[0]
    report = inspect_json(bag, capsys)
    streams = {s["name"]: s for s in report["streams"]}
    assert streams["/action"]["count"] == 30
    assert streams["/action"]["rate_hz"] == pytest.approx(50.0)
    assert streams["/action"]["duration_s"] == pytest.approx(29 * 0.02)
    assert streams["/follower_left/joint_states"]["type"] == "sensor_msgs/msg/JointState"
    assert report["facts"]["athena.task"] == "lift_left"
    fits = {f["mapping"]: f["fits"] for f in report["mappings"]}
    assert fits["athena"] and not fits["interbotix_aloha"]
    assert "proposed_mapping" not in report
    assert all(g["late"] == 0 and g["before_first"] == 0 for g in report["sync_gaps"])
    whole = inspect_json(dataset, capsys)
    assert [e["task"] for e in whole["episodes"]] == ["lift_left", "lift_right"]
    assert whole["first_episode"]["path"] == str(bag)


def test_interbotix_bag_fits_its_mapping_and_camera_gaps_are_found(tmp_path: Path,
                                                                    capsys) -> None:
    script = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(script), str(tmp_path), "1", "--cameras", "12x16"],
                   check=True, timeout=120)
    report = inspect_json(tmp_path / "episode_000", capsys)
    fit = next(f for f in report["mappings"] if f["mapping"] == "interbotix_aloha")
    assert fit["fits"] and len(fit["cameras"]) == 4
    assert report["clock"] == "/leader_left/joint_states"
    cam = next(g for g in report["sync_gaps"] if g["stream"].startswith("/cam_high"))
    assert cam["before_first"] == 3  # the cameras start 50 ms after the joint states
    capsys.readouterr()
    assert cli(["inspect", str(tmp_path / "episode_000")]) == 0
    text = capsys.readouterr().out
    assert "mapping interbotix_aloha: fits" in text and "30.00" in text


def test_no_mapping_fits_and_the_proposed_one_reads_the_bag(tmp_path: Path, capsys) -> None:
    bag = tmp_path / "foreign"
    foreign_bag(bag)
    report = inspect_json(bag, capsys)
    assert not any(f["fits"] for f in report["mappings"])
    proposed = yaml.safe_load(report["proposed_mapping"])
    assert [g["topic"] for g in proposed["action"]] == [
        "/teleop/left_arm/joint_states", "/teleop/right_arm/joint_states"]
    assert [g["topic"] for g in proposed["state"]] == [
        "/robot/left_arm/joint_states", "/robot/right_arm/joint_states"]
    assert proposed["cameras"] == ["/wrist_cam/image_raw"]
    mapping = TopicMapping.from_dict(proposed)
    episode = read_episode(bag, mapping, task="t")
    assert episode.length == 25 and episode.actions.shape == (25, 14)
    gap = next(g for g in report["sync_gaps"] if g["stream"] == "/wrist_cam/image_raw")
    assert gap["before_first"] == 5 and gap["late"] > 0


def test_hdf5_and_bad_paths(tmp_path: Path, capsys) -> None:
    from tests.test_episodes_hdf5 import write_act_episode

    write_act_episode(tmp_path / "episode_0.hdf5", length=20, cameras=("cam_high",))
    report = inspect_json(tmp_path / "episode_0.hdf5", capsys)
    streams = {s["name"]: s for s in report["streams"]}
    assert streams["/action"]["count"] == 20 and streams["/action"]["rate_hz"] == 50.0
    assert streams["/observations/images/cam_high"]["shape"] == [20, 12, 16, 3]
    assert report["mappings"][0]["cameras"] == ["cam_high"]
    (tmp_path / "junk.txt").write_text("x")
    capsys.readouterr()
    assert cli(["inspect", str(tmp_path / "junk.txt")]) == 1
    assert "not a bag directory" in capsys.readouterr().out
