"""The recorder's write path: mcap-library bags readable by rosbags and the mcap library, crash
repair that keeps every complete chunk (idempotent), sequence-gap loss accounting, stop time."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from athena_ros.episodes import facts as F
from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.mcap_bag import mcap_path
from athena_ros.episodes.mcap_repair import repair
from athena_ros.episodes.reader import list_episodes, read_episode
from athena_ros.episodes.recording import (
    MARKER,
    RecordingSession,
    lost_key,
)
from athena_ros.episodes.recovery import recover_interrupted
from athena_ros.episodes.topics import (
    ACTION,
    JOINT_NAMES,
    JOINT_STATE_TYPE,
    LEFT_JOINT_STATES,
    RIGHT_JOINT_STATES,
)
from athena_ros.episodes.watch import SequenceTracker
from athena_ros.episodes.writer import EpisodeWriter, joint_state_cdr

IMAGE = "/cam_high"
IMAGE_TYPE = "sensor_msgs/msg/Image"


def _image_cdr(k: int) -> bytes:
    from athena_ros.episodes.writer import TYPESTORE

    msg = TYPESTORE.types[IMAGE_TYPE](
        header=TYPESTORE.types["std_msgs/msg/Header"](
            stamp=TYPESTORE.types["builtin_interfaces/msg/Time"](sec=k, nanosec=0), frame_id="c"),
        height=120, width=160, encoding="rgb8", is_bigendian=0, step=480,
        data=np.full(120 * 160 * 3, k % 251, dtype=np.uint8),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, IMAGE_TYPE))


def _step(writer: EpisodeWriter, k: int) -> None:
    t = 1_000_000_000 + k * 20_000_000
    for topic, names in ((LEFT_JOINT_STATES, JOINT_NAMES[:7]),
                         (RIGHT_JOINT_STATES, JOINT_NAMES[7:])):
        writer.write_raw(topic, JOINT_STATE_TYPE, joint_state_cdr(names, np.full(7, k), t), t)
    writer.write_raw(ACTION, JOINT_STATE_TYPE, joint_state_cdr(JOINT_NAMES, np.full(14, k), t), t)
    writer.write_raw(IMAGE, IMAGE_TYPE, _image_cdr(k), t)


def _mcap_topics(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_bag_is_rosbag2_v9_and_reads_with_rosbags_and_mcap(tmp_path: Path) -> None:
    writer = EpisodeWriter(tmp_path, "ds", "demo-a", kind="demo", task="lift_left").open()
    for k in range(30):
        _step(writer, k)
    path = writer.close()
    meta = read_metadata(path)
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["message_count"] == 120
    expected = {LEFT_JOINT_STATES: 30, RIGHT_JOINT_STATES: 30, ACTION: 30, IMAGE: 30}
    assert {t["topic_metadata"]["name"]: t["message_count"]
            for t in meta["topics_with_message_count"]} == expected
    assert all(t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
               for t in meta["topics_with_message_count"])
    assert _mcap_topics(mcap_path(path)) == expected
    ep = read_episode(path)  # rosbags AnyReader
    np.testing.assert_array_equal(ep.actions[:, 0], np.arange(30))


def _unfinished(tmp_path: Path, flushed: int, extra: int) -> tuple[Path, Path]:
    """A bag with ``flushed`` steps flushed to disk and ``extra`` more written after, copied
    as the disk holds it (what a SIGKILL leaves)."""
    writer = EpisodeWriter(tmp_path / "live", "ds", "demo-x", kind="demo", task="lift_left")
    writer.open()
    for k in range(flushed):
        _step(writer, k)
    writer.flush()
    for k in range(flushed, flushed + extra):
        _step(writer, k)
    copy = tmp_path / "crashed.mcap"
    shutil.copyfile(mcap_path(writer.path), copy)
    writer.abort()
    return copy, writer.path


def test_repair_keeps_every_flushed_message_and_is_idempotent(tmp_path: Path) -> None:
    copy, _ = _unfinished(tmp_path, flushed=40, extra=3)
    with pytest.raises(Exception):  # noqa: B017 - no footer: the mcap reader refuses
        with open(copy, "rb") as f:
            list(make_reader(f).iter_messages())
    first = repair(copy)
    counts = _mcap_topics(copy)
    assert counts[ACTION] >= 40 and counts[LEFT_JOINT_STATES] >= 40 and counts[IMAGE] >= 40
    assert sum(first.counts.values()) == sum(counts.values())
    size = copy.stat().st_size
    again = repair(copy)  # a second repair (or one retried after failing) changes nothing
    assert copy.stat().st_size == size and again.counts == first.counts


def test_repair_cuts_a_torn_chunk_and_a_half_written_summary(tmp_path: Path) -> None:
    copy, _ = _unfinished(tmp_path, flushed=20, extra=0)
    whole = copy.read_bytes()
    good = repair(copy)
    repaired = copy.read_bytes()
    # A chunk cut short at every possible point of its last 3 kB keeps the chunks before it.
    for cut in range(len(whole) - 3000, len(whole), 97):
        copy.write_bytes(whole[:cut] + b"\x06" + b"\xff" * 20)
        done = repair(copy)
        assert sum(done.counts.values()) <= sum(good.counts.values())
        assert _mcap_topics(copy) == {
            k: v for k, v in _mcap_topics_from(done).items() if v}
    copy.write_bytes(repaired[: len(repaired) - 40])  # footer lost: summary half written
    assert repair(copy).counts == good.counts


def _mcap_topics_from(done) -> dict[str, int]:
    return {done.channels[c].topic: n for c, n in done.counts.items()}


CONTROL = (LEFT_JOINT_STATES, RIGHT_JOINT_STATES, ACTION)


def _session(tmp_path: Path, **kw) -> RecordingSession:
    s = RecordingSession(tmp_path, "ds", "demo-lift_left-s1", "demo", "lift_left",
                         control=frozenset(CONTROL), **kw)
    s.start()
    return s


def _offer_step(s: RecordingSession, stamp: int) -> bool:
    ok = True
    for topic, names in zip(CONTROL, (JOINT_NAMES[:7], JOINT_NAMES[7:], JOINT_NAMES),
                            strict=True):
        cdr = joint_state_cdr(names, np.zeros(len(names)), stamp)
        ok = s.offer(topic, JOINT_STATE_TYPE, cdr, stamp) and ok
    return ok


def test_session_stop_time_losses_and_queue_limit_spare_control(tmp_path: Path) -> None:
    s = _session(tmp_path, max_queue_mb=0.0, start_ns=100)  # no room for bulk topics
    assert not _offer_step(s, 99)  # received before the start: not part of the episode
    for k in range(10):
        assert _offer_step(s, 100 + k)
    assert not s.offer(IMAGE, IMAGE_TYPE, _image_cdr(0), 105)  # bulk dropped, counted
    s.lose(ACTION, 2)
    s.end_at(109)
    assert not _offer_step(s, 110)  # after the stop time: not part of the episode
    path = s.stop()
    ep = read_episode(path)
    assert ep.length == 10 and list(ep.timestamps_ns) == list(range(100, 110))
    assert ep.custom_data[lost_key(ACTION)] == "2"
    assert ep.custom_data[lost_key(IMAGE)] == "1"
    flagged = "2 /action messages lost; recorder warned: /cam_high: 1 lost"
    assert ep.flagged == flagged  # any loss flags the demo
    assert [i.flagged for i in list_episodes(tmp_path / "ds")] == [flagged]
    assert not (path / MARKER).exists()


def test_sequence_tracker_counts_gaps_and_restarts() -> None:
    t = SequenceTracker()
    assert [t.observe("/a", s) for s in (1, 2, 5, 6, 1, 2, 4)] == [0, 0, 2, 0, 0, 0, 1]
    assert t.observe("/b", 7) == 0
    # Two publishers on one topic, taking turns (teleop, then the policy, then teleop again).
    t = SequenceTracker()
    teleop, policy = [1, 2, 3, 4], [1, 2, 3]
    assert [t.observe("/action", s) for s in teleop + policy] == [0] * 7
    assert [t.observe("/action", s) for s in (5, 6, 8, 4, 9)] == [0, 0, 1, 0, 0]


def test_recover_interrupted_session(tmp_path: Path) -> None:
    s = _session(tmp_path, flush_s=0.01)
    for k in range(25):
        _offer_step(s, 1000 + k)
    import time

    time.sleep(0.3)  # the writer thread flushes every 10 ms
    # As after SIGKILL: the file stays as it is on disk, the marker is left.
    crashed = tmp_path / "crashed"
    shutil.copytree(s.path, crashed)
    s.discard()
    shutil.copytree(crashed, s.path)
    assert recover_interrupted(tmp_path, "ds") == [(s.path, "recovered")]
    ep = read_episode(s.path)
    assert ep.length == 25 and ep.custom_data[F.KEY_INCOMPLETE] == "true"
    assert ep.flagged == "incomplete recording"
    assert recover_interrupted(tmp_path, "ds") == []  # nothing left to do


def test_curation_can_exclude_flagged_demos(tmp_path: Path) -> None:
    from athena_ros.curation.job import curate
    from tests.policy_helpers import write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path, "flagged", per_task=3)
    lossy = EpisodeWriter(tmp_path, "flagged", "demo-lift_left-lossy", kind="demo",
                          task="lift_left").open()
    for k in range(30):
        _step(lossy, k)
    lossy.set_fact(lost_key(ACTION), "3")
    lossy.close()
    every = curate(dataset, "random", 0.0)
    assert "demo-lift_left-lossy" in {d.episode_id for d in every.demos}
    kept = curate(dataset, "random", 0.0, exclude_flagged=True)
    assert "demo-lift_left-lossy" not in {d.episode_id for d in kept.demos}
    assert len(kept.demos) == 6 and any("3 /action messages lost" in s for s in kept.skipped)


def test_stop_behind_the_robot_estimates_and_flags_the_cut_tail(tmp_path: Path) -> None:
    s = _session(tmp_path)
    for k in range(51):  # 1 s at 50 Hz
        _offer_step(s, 1_000_000_000 + k * 20_000_000)
    s.end_at(2_500_000_000)  # the stop came 0.5 s after the last message taken
    assert s.cut_tail(ACTION) == 25
    ep = read_episode(s.stop())
    assert ep.custom_data[lost_key(ACTION)] == "25"
    assert ep.custom_data["athena.tail_cut./action"] == "0.500"
    assert ep.flagged == "25 /action messages lost; recording stopped behind the robot"


def _fs_type(path: Path) -> str:
    """Filesystem type of the mount holding ``path`` (longest mount point prefix)."""
    best, kind = "", ""
    for line in Path("/proc/self/mounts").read_text().splitlines():
        _, mount, fstype, *_ = line.split()
        if str(path.resolve()).startswith(mount.rstrip("/") + "/") and len(mount) > len(best):
            best, kind = mount, fstype
    return kind


def _resident(path: Path) -> int:
    """Bytes of ``path`` in the page cache (util-linux fincore)."""
    out = subprocess.run(["fincore", "--bytes", "--noheadings", "--output", "RES", str(path)],
                         capture_output=True, text=True, check=True).stdout
    return int(out.split()[0])


@pytest.mark.skipif(shutil.which("fincore") is None, reason="needs util-linux fincore")
def test_flush_writes_the_bag_back_and_drops_it_from_the_page_cache(tmp_path):
    from athena_ros.episodes.mcap_bag import BagFile
    from athena_ros.episodes.topics import reliable_qos
    from athena_ros.episodes.writer import TYPESTORE

    if _fs_type(tmp_path) in ("tmpfs", "ramfs", "overlay"):
        pytest.skip(f"{tmp_path} is on {_fs_type(tmp_path)}: its pages cannot leave memory")
    frames = [os.urandom(921_664) for _ in range(4)]
    resident = {}
    for writeback in (4 << 20, 0):  # 0: the kernel's own write-back, the pages stay cached
        bag = BagFile(tmp_path / f"bag{writeback}", TYPESTORE, writeback_bytes=writeback)
        bag.open()
        index = bag.add_topic(IMAGE, IMAGE_TYPE, [reliable_qos()])
        for k in range(40):
            bag.write(index, k + 1, frames[k % 4])
            if k % 5 == 4:
                bag.flush()
        resident[writeback] = _resident(bag.file), bag.file.stat().st_size
        bag.finish({})
        resident[writeback] += (_resident(bag.file),)
        with open(bag.file, "rb") as f:  # what was written is all there, in order
            data = [bytes(m.data) for _, _, m in make_reader(f).iter_messages()]
        assert data == [frames[k % 4] for k in range(40)]
    on_the_way, size, closed = resident[4 << 20]
    assert size > 36e6 and on_the_way <= 5 * 921_664 + (1 << 20)  # at most since the last sync
    assert closed == 0
    assert resident[0][0] > 0.9 * resident[0][1]  # the counterpart: all of it still cached
