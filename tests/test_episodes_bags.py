"""Episode bags: round trips through rosbags, the mcap library and rclpy; labels; bad input."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer

from athena_ros.episodes import (
    EpisodeError,
    EpisodeWriter,
    InvalidNameError,
    episode_dir,
    list_episodes,
    load_episodes,
    new_episode_id,
    read_episode,
    set_label,
    write_episode,
)
from athena_ros.episodes import facts as F
from athena_ros.episodes.topics import (
    ACTION,
    JOINT_NAMES,
    JOINT_STATE_TYPE,
    LEFT_JOINT_NAMES,
    LEFT_JOINT_STATES,
    OBJECT_POSE,
    RIGHT_JOINT_STATES,
    sensor_data_qos,
)
from athena_ros.episodes.writer import TYPESTORE, joint_state_cdr
from tests.ros_required import require

T = 25


def _arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "qpos": rng.normal(size=(T + 1, 14)),
        "qvel": rng.normal(size=(T + 1, 14)),
        "actions": rng.normal(size=(T, 14)),
        "object_pose": rng.normal(size=(T + 1, 7)),
    }


def _write(root: Path, eid: str = "demo-lift_right-0000", seed: int = 0, **kw) -> Path:
    return write_episode(
        root, "ds", eid, kind=kw.pop("kind", "demo"), task="lift_right", **_arrays(seed), **kw
    )


def test_round_trip_rosbags(tmp_path: Path) -> None:
    arr = _arrays()
    path = _write(tmp_path, ground_truth={"defect": "jitter", "seed": 3})
    assert path == tmp_path / "ds" / "demo-lift_right-0000"
    ep = read_episode(path)
    assert (ep.episode_id, ep.dataset, ep.kind, ep.task, ep.length) == (
        "demo-lift_right-0000",
        "ds",
        "demo",
        "lift_right",
        T,
    )
    np.testing.assert_array_equal(ep.actions, arr["actions"])
    np.testing.assert_array_equal(ep.qpos, arr["qpos"][:T])
    np.testing.assert_array_equal(ep.qvel, arr["qvel"][:T])
    np.testing.assert_array_equal(ep.object_pose, arr["object_pose"][:T])
    assert ep.observations().shape == (T, 35)
    np.testing.assert_array_equal(ep.timestamps_ns, np.arange(T) * 20_000_000)
    assert ep.ground_truth == {"defect": "jitter", "seed": 3}
    assert ep.label is None and ep.success is None
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["custom_data"][F.KEY_LENGTH] == str(T)
    for topic in meta["topics_with_message_count"]:
        assert topic["topic_metadata"]["offered_qos_profiles"][0]["reliability"] == "reliable"


def _mcap_file(path: Path) -> Path:
    (mcap,) = path.glob("*.mcap")
    return mcap


def test_same_arrays_from_mcap_library_and_rclpy(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rclpy_serialization = require("rclpy.serialization")
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState

    path = _write(tmp_path)
    ep = read_episode(path)
    mcap = _mcap_file(path)

    # mcap library with its ROS 2 decoder (schemas embedded in the file)
    by_topic: dict[str, list] = {}
    with mcap.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, channel, _, ros_msg in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append(ros_msg)
            assert "offered_qos_profiles" in channel.metadata
    actions = np.array([m.position for m in by_topic[ACTION]])
    left = np.array([m.position for m in by_topic[LEFT_JOINT_STATES]])[:T]
    right_vel = np.array([m.velocity for m in by_topic[RIGHT_JOINT_STATES]])[:T]
    pose = by_topic[OBJECT_POSE][3].pose
    np.testing.assert_array_equal(actions, ep.actions)
    np.testing.assert_array_equal(left, ep.qpos[:, :7])
    np.testing.assert_array_equal(right_vel, ep.qvel[:, 7:])
    np.testing.assert_array_equal(
        [pose.position.x, pose.orientation.w, pose.orientation.z], ep.object_pose[3, [0, 3, 6]]
    )
    assert list(by_topic[ACTION][0].name) == list(JOINT_NAMES)

    # raw CDR bytes from the mcap reader, deserialized by rclpy
    rcl: dict[str, list] = {}
    with mcap.open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            cls = PoseStamped if channel.topic == OBJECT_POSE else JointState
            rcl.setdefault(channel.topic, []).append(
                rclpy_serialization.deserialize_message(message.data, cls)
            )
    np.testing.assert_array_equal(np.array([m.position for m in rcl[ACTION]]), ep.actions)
    np.testing.assert_array_equal(
        np.array([m.position for m in rcl[RIGHT_JOINT_STATES]])[:T], ep.qpos[:, 7:]
    )
    assert list(rcl[LEFT_JOINT_STATES][0].name) == list(LEFT_JOINT_NAMES)
    assert rcl[ACTION][2].header.stamp.nanosec == 40_000_000
    np.testing.assert_array_equal(
        [m.pose.position.z for m in rcl[OBJECT_POSE]][:T], ep.object_pose[:, 2]
    )


def test_incremental_write_raw_sample_and_hold(tmp_path: Path) -> None:
    """Recorder-style use: raw CDR as it arrives, joint states at 2x the action rate."""
    writer = EpisodeWriter(
        tmp_path, "live", "rollout-lift_left-x1", kind="rollout", task="lift_left"
    )
    writer.open()
    qos = [sensor_data_qos()]
    for k in range(10):
        t = k * 10_000_000
        for topic, names in (
            (LEFT_JOINT_STATES, JOINT_NAMES[:7]),
            (RIGHT_JOINT_STATES, JOINT_NAMES[7:]),
        ):
            writer.write_raw(
                topic, JOINT_STATE_TYPE, joint_state_cdr(names, np.full(7, k), t), t, qos=qos
            )
        if k % 2 == 1:
            writer.write_raw(
                ACTION, JOINT_STATE_TYPE, joint_state_cdr(JOINT_NAMES, np.full(14, -k), t), t + 1
            )
    assert writer.length == 5
    path = writer.close(success=False)
    ep = read_episode(path)
    np.testing.assert_array_equal(ep.qpos[:, 0], [1, 3, 5, 7, 9])
    np.testing.assert_array_equal(ep.actions[:, 13], [-1, -3, -5, -7, -9])
    assert ep.object_pose is None and ep.success is False
    with pytest.raises(EpisodeError, match="object_pose"):
        ep.observations()
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos_by_topic = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"][0]["reliability"]
        for t in meta["topics_with_message_count"]
    }
    assert qos_by_topic == {
        LEFT_JOINT_STATES: "best_effort",
        RIGHT_JOINT_STATES: "best_effort",
        ACTION: "reliable",
    }


def test_abort_and_context_manager(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with EpisodeWriter(tmp_path, "ds", "demo-a", kind="demo", task="lift_left") as writer:
            writer.write_step(0, np.zeros(14), np.zeros(14), np.zeros(14), np.zeros(7))
            raise RuntimeError("boom")
    assert not (tmp_path / "ds" / "demo-a").exists()
    writer = EpisodeWriter(tmp_path, "ds", "demo-b", kind="demo", task="lift_left").open()
    writer.write_step(0, np.zeros(14))
    with pytest.raises(EpisodeError, match="no /action"):
        writer.close()
    assert not (tmp_path / "ds" / "demo-b").exists()
    _write(tmp_path, "demo-c")
    with pytest.raises(EpisodeError, match="exists"):
        _write(tmp_path, "demo-c")


def test_labels_atomic_history_and_precedence(tmp_path: Path) -> None:
    path = _write(tmp_path, "rollout-lift_right-0001", kind="rollout", success=True)
    assert read_episode(path).label == F.LABEL_SUCCESS
    assert set_label(path, False, source="operator", note="dropped the cube")
    assert not set_label(path, True, source="auto")  # operator label is final
    ep = read_episode(path)
    assert ep.label == F.LABEL_FAILURE and ep.success is False
    history = json.loads(ep.custom_data[F.KEY_LABEL_HISTORY])
    assert [(h["label"], h["source"], h["applied"]) for h in history] == [
        ("success", "auto", True),
        ("failure", "operator", True),
        ("success", "auto", False),
    ]
    assert sorted(p.name for p in path.iterdir()) == [
        "metadata.yaml",
        "rollout-lift_right-0001.mcap",
    ]
    assert oct((path / "metadata.yaml").stat().st_mode & 0o777) == "0o644"
    assert list_episodes(tmp_path / "ds")[0].label == "failure"
    demo = _write(tmp_path, "demo-x")
    with pytest.raises(EpisodeError, match="only rollouts"):
        set_label(demo, True)


@pytest.mark.parametrize("bad", ["../x", "a/b", "..", "", ".hidden", "a..b", "x" * 200, "a b"])
def test_invalid_names(tmp_path: Path, bad: str) -> None:
    with pytest.raises(InvalidNameError):
        episode_dir(tmp_path, "ds", bad)
    with pytest.raises(InvalidNameError):
        episode_dir(tmp_path, bad, "ok")


def test_new_episode_id_is_valid(tmp_path: Path) -> None:
    eid = new_episode_id("rollout", "transfer_cube")
    assert episode_dir(tmp_path, "ds", eid).parent == (tmp_path / "ds").resolve()


def _zero_length_bag(root: Path) -> Path:
    """A bag with joint states but no action (not writable through EpisodeWriter)."""
    path = root / "ds" / "demo-empty"
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    for topic in (LEFT_JOINT_STATES, RIGHT_JOINT_STATES):
        conn = writer.add_connection(topic, JOINT_STATE_TYPE, typestore=TYPESTORE)
        writer.write(conn, 0, joint_state_cdr(LEFT_JOINT_NAMES, np.zeros(7), 0))
    writer.add_connection(ACTION, JOINT_STATE_TYPE, typestore=TYPESTORE)
    writer.set_custom_data(F.KEY_KIND, "demo")
    writer.close()
    return path


def test_bad_inputs_named_and_rest_readable(tmp_path: Path) -> None:
    good = _write(tmp_path, "demo-good")
    truncated = _write(tmp_path, "demo-truncated", seed=1)
    mcap = _mcap_file(truncated)
    os.truncate(mcap, mcap.stat().st_size // 2)
    missing = EpisodeWriter(tmp_path, "ds", "demo-missing", kind="demo", task="lift_right").open()
    missing.write_raw(
        LEFT_JOINT_STATES, JOINT_STATE_TYPE, joint_state_cdr(LEFT_JOINT_NAMES, np.zeros(7), 0), 0
    )
    missing.write_raw(ACTION, JOINT_STATE_TYPE, joint_state_cdr(JOINT_NAMES, np.zeros(14), 0), 0)
    missing.close()
    empty = _zero_length_bag(tmp_path)
    (tmp_path / "ds" / "demo-incomplete").mkdir()  # recorder crashed: no metadata.yaml

    with pytest.raises(EpisodeError, match=str(mcap)):
        read_episode(truncated)
    with pytest.raises(
        EpisodeError, match=f"{tmp_path / 'ds' / 'demo-missing'}.*{RIGHT_JOINT_STATES}"
    ):
        read_episode(tmp_path / "ds" / "demo-missing")
    with pytest.raises(EpisodeError, match=f"{empty}.*length zero"):
        read_episode(empty)
    with pytest.raises(EpisodeError, match="metadata.yaml: missing"):
        read_episode(tmp_path / "ds" / "demo-incomplete")

    catalog = {i.episode_id: i for i in list_episodes(tmp_path / "ds", verify=True)}
    assert [k for k, v in catalog.items() if v.ok] == ["demo-good"]
    assert len(catalog) == 5
    episodes, bad = load_episodes(tmp_path / "ds", ["demo-good", "demo-truncated", "nope"])
    assert [e.path for e in episodes] == [good]
    assert {b.episode_id for b in bad} == {"demo-truncated", "nope"}
    assert all(b.error for b in bad)
