"""The recorder under camera load, with the bench's load generator in its own process:
every /action kept (sequence-checked), stop by time while the robot keeps publishing, SIGKILL
under load recovers every message that reached the disk, a full disk (small tmpfs) keeps the
node alive and the data."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import EpisodeEvent  # noqa: E402
from athena_msgs.srv import StartEpisode, StopEpisode  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.bench.loadgen import CAMERAS, CONTROL, frame_seq  # noqa: E402
from athena_ros.episodes import facts as F  # noqa: E402
from athena_ros.episodes.mcap_bag import mcap_path  # noqa: E402
from athena_ros.episodes.reader import read_episode  # noqa: E402
from athena_ros.episodes.recording import KEY_WRITE_ERROR, MARKER, lost_key  # noqa: E402
from athena_ros.nodes.common import events_qos  # noqa: E402
from tests.nodes_harness import NodeProcess, call, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
DATASET = "load"


def _params(bags: Path, **extra) -> dict:
    return {"bag_root": str(bags), "dataset": DATASET, "topics": [*CONTROL, *CAMERAS],
            "types": ["sensor_msgs/msg/JointState"] * 3 + ["sensor_msgs/msg/Image"] * 4,
            "qos": ["reliable"] * 3 + ["sensor_data"] * 4, "min_free_mb": 1.0, **extra}


def _loadgen(tmp_path: Path, seconds: float, rate: float = 30.0, height: int = 480,
             width: int = 640) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / f"published_{time.monotonic_ns()}.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "athena_ros.bench.loadgen", "--rate", str(rate), "--qos",
         "sensor_data", "--seconds", str(seconds), "--height", str(height), "--width",
         str(width), "--out", str(out)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "publishing", "load generator did not start"
    return proc, out


def _bag_seqs(path: Path) -> dict[str, list[int]]:
    from mcap.reader import make_reader

    seqs: dict[str, list[int]] = {}
    with open(mcap_path(path), "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            seqs.setdefault(channel.topic, []).append(frame_seq(message.data))
    return seqs


@pytest.fixture
def client():
    with ros_context() as context:
        node = rclpy.create_node("load_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        events: list[EpisodeEvent] = []
        node.create_subscription(EpisodeEvent, "/athena/episodes", events.append, events_qos())
        try:
            yield node, executor, events
        finally:
            executor.shutdown()


def _ready(executor, recorder: NodeProcess) -> None:
    """The recorder is up; give discovery a moment so that its first response is matched
    (Fast DDS drops a service response whose client reader is not matched yet)."""
    wait_for(executor, lambda: "recording 7 topics" in recorder.output(), "recorder", 60,
             [recorder])
    time.sleep(1.0)


def _start(node, executor) -> str:
    started = call(node, executor, StartEpisode, "/recorder/start_episode",
                   StartEpisode.Request(task="load", kind="demo"))
    assert started.success, started.message
    return started.episode_id


def test_camera_burst_keeps_every_action_and_stop_ends_at_the_request(tmp_path, client) -> None:
    node, executor, _ = client
    recorder = NodeProcess("recorder", tmp_path, _params(tmp_path / "bags"))
    try:
        _ready(executor, recorder)
        episode_id = _start(node, executor)
        gen, published = _loadgen(tmp_path, seconds=8.0)  # 4 x 480x640 at 30 Hz, 50 Hz control
        time.sleep(4.0)
        request_ns = time.time_ns()
        t0 = time.monotonic()
        stopped = call(node, executor, StopEpisode, "/recorder/stop_episode",
                       StopEpisode.Request(episode_id=episode_id))
        stop_s = time.monotonic() - t0
        assert stopped.success, stopped.message
        assert gen.wait(timeout=60) == 0
        assert recorder.alive()
    finally:
        recorder.stop()
    # The robot kept publishing: the stop did not wait for it to go quiet (bounded by
    # stop_timeout_s = 10 s; how fast it returns is measured by `bench recorder`).
    assert stop_s < 12.0, f"stop_episode took {stop_s:.1f} s while the robot kept publishing"
    times = json.loads(published.read_text())["published"]
    seqs = _bag_seqs(Path(stopped.message))
    for topic in CONTROL:
        before = [k for k, t in enumerate(times[topic]) if t <= request_ns - 20_000_000]
        got = seqs[topic]
        # Every control message published before the stop request is there, in order,
        # none twice; nothing published well after the request is.
        assert set(before) <= set(got), f"{topic}: {len(set(before) - set(got))} lost"
        assert got == sorted(set(got))
        # The episode ends when the recorder gets the request (the service carries no
        # stamp); on a loaded machine that can be a few hundred ms after it was sent.
        assert all(times[topic][k] <= request_ns + 1_000_000_000 for k in got), topic
    ep = read_episode(Path(stopped.message))
    # (camera frames lost or control late on a loaded machine would flag it: not this test's)
    assert ep.custom_data[lost_key("/action")] == "0"
    assert "athena.tail_cut./action" not in ep.custom_data
    assert sum(len(seqs.get(c, [])) for c in CAMERAS) > 0


def test_sigkill_under_load_recovers_every_message_on_disk(tmp_path, client) -> None:
    import struct

    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    node, executor, _ = client
    bags = tmp_path / "bags"
    recorder = NodeProcess("recorder", tmp_path, _params(bags))
    gen = None
    try:
        _ready(executor, recorder)
        episode_id = _start(node, executor)
        gen, _ = _loadgen(tmp_path, seconds=6.0, height=240, width=320)
        time.sleep(3.0)
        recorder.kill()  # SIGKILL under load: no handler runs, the MCAP has no summary
        episode = bags / DATASET / episode_id
        crashed = tmp_path / "crashed.mcap"
        shutil.copyfile(mcap_path(episode), crashed)  # what reached the disk
        assert (episode / MARKER).exists() and not (episode / "metadata.yaml").exists()
        gen.wait(timeout=60)
    finally:
        if gen is not None and gen.poll() is None:
            gen.kill()
        recorder.stop()
    # Independent count with the mcap library's stream reader: messages in complete chunks.
    on_disk: dict[int, int] = {}
    with open(crashed, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Message):
                    on_disk[record.channel_id] = on_disk.get(record.channel_id, 0) + 1
        except (McapError, ValueError, struct.error):
            pass  # the cut-off end
    restarted = NodeProcess("recorder", tmp_path, _params(bags))
    try:
        wait_for(executor, lambda: (episode / "metadata.yaml").exists(), "recovery", 60,
                 [restarted])
    finally:
        restarted.stop()
    ep = read_episode(episode)
    assert ep.custom_data[F.KEY_INCOMPLETE] == "true" and ep.length > 50
    seqs = _bag_seqs(episode)
    assert sum(len(v) for v in seqs.values()) == sum(on_disk.values()) > 0
    for topic in CONTROL:  # what was recovered is a gap-free run of the publisher's messages
        got = seqs[topic]
        assert got == list(range(got[0], got[0] + len(got))), topic


def _mount_tmpfs(path: Path, megabytes: int) -> None:
    path.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs",
                           str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root and mount rights): {proc.stderr.strip()}")


def test_disk_full_ends_the_episode_keeps_the_data_and_the_node(tmp_path, client) -> None:
    node, executor, events = client
    small = tmp_path / "small"
    _mount_tmpfs(small, 24)
    try:
        recorder = NodeProcess("recorder", tmp_path, _params(small))
        try:
            _ready(executor, recorder)
            episode_id = _start(node, executor)
            gen, _ = _loadgen(tmp_path, seconds=4.0, height=240, width=320)  # ~28 MB/s
            wait_for(executor, lambda: any(e.episode_id == episode_id and e.event in (
                EpisodeEvent.EVENT_SAVED, EpisodeEvent.EVENT_DISCARDED) for e in events),
                "the episode to end on the write error", 60, [recorder])
            gen.wait(timeout=60)
            assert recorder.alive()
            refused = call(node, executor, StartEpisode, "/recorder/start_episode",
                           StartEpisode.Request(task="load", kind="demo"))
            assert not refused.success and "free" in refused.message
        finally:
            recorder.stop()
        assert "Traceback" not in recorder.log_path.read_text()
        episode = small / DATASET / episode_id
        ep = read_episode(episode)  # kept, readable, marked
        assert ep.length > 0 and ep.custom_data[F.KEY_INCOMPLETE] == "true"
        assert "No space left" in ep.custom_data[KEY_WRITE_ERROR]
        assert not (episode / MARKER).exists()
        again = NodeProcess("recorder", tmp_path, _params(small))  # start-up on a full disk
        try:
            wait_for(executor, lambda: "recording 7 topics" in again.output(), "restart", 60,
                     [again])
        finally:
            again.stop()
    finally:
        subprocess.run(["umount", "-l", str(small)], check=False)
