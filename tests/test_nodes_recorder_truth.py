"""The bag's count of lost messages against the publisher's own truth, where the sequence
numbers cannot tell: a camera driver whose writer drops frames itself, and a stop that comes
behind a backlog. The load generator (athena_ros.bench.loadgen) is the driver, in its own
process with a driver's DDS settings; it stops when the operator ends the demo (a fraction of
a second after the stop request, as a teleop leader does), and writes down every message it
published or dropped. The recorder runs as `ros2 run` starts it."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.srv import StartEpisode, StopEpisode  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.bench.loadgen import CAMERAS, CONTROL, publisher_env  # noqa: E402
from athena_ros.bench.recorder_topics import read_bag  # noqa: E402
from athena_ros.episodes.reader import list_episodes  # noqa: E402
from athena_ros.episodes.recording import (  # noqa: E402
    KEY_GAP_PREFIX,
    KEY_METHOD_PREFIX,
    KEY_TAIL_CUT_PREFIX,
    KEY_TAIL_PREFIX,
    lost_key,
)
from athena_ros.episodes.watch import latency_key  # noqa: E402
from tests.nodes_harness import NodeProcess, call, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
DATASET = "truth"
N_CAMERAS = 2


def _params(bags: Path) -> dict:
    cams = list(CAMERAS[:N_CAMERAS])
    return {"bag_root": str(bags), "dataset": DATASET, "topics": [*CONTROL, *cams],
            "types": ["sensor_msgs/msg/JointState"] * 3 + ["sensor_msgs/msg/Image"] * len(cams),
            "qos": ["reliable"] * (3 + len(cams)), "min_free_mb": 1.0}


def _stop_with_the_publisher(node, executor, episode_id: str, stop_file: Path):
    """Request the stop, then tell the publisher (it stops --linger seconds later); the
    response, once the recorder has waited for what was in flight."""
    client = node.create_client(StopEpisode, "/recorder/stop_episode")
    try:
        assert client.wait_for_service(timeout_sec=30)
        future = client.call_async(StopEpisode.Request(episode_id=episode_id))
        stop_file.touch()  # the operator ended the demo: the teleop leader stops too
        deadline = time.monotonic() + 60
        while not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert future.done(), "stop_episode did not answer"
        return future.result()
    finally:
        node.destroy_client(client)


def _record(tmp_path: Path, publishers: str, seconds: float, *loadgen: str
            ) -> tuple[dict, dict, list]:
    """One episode of about ``seconds`` from a load generator with ``publishers``' DDS settings
    (``loadgen``: its extra arguments): (what it published and dropped, the bag, the
    recorder's /diagnostics statuses)."""
    out, stop_file = tmp_path / "published.json", tmp_path / "stop"
    statuses: list[DiagnosticStatus] = []
    with ros_context() as context:
        node = rclpy.create_node("truth_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda a: statuses.extend(s for s in a.status if "recorder" in s.name), 100)
        recorder = NodeProcess("recorder", tmp_path, _params(tmp_path / "bags"))
        gen = None
        try:
            wait_for(executor, lambda: "recording 5 topics" in recorder.output(), "recorder",
                     60, [recorder])
            time.sleep(1.0)  # discovery settles: the first response is matched
            started = call(node, executor, StartEpisode, "/recorder/start_episode",
                           StartEpisode.Request(task="truth", kind="demo"))
            assert started.success, started.message
            gen = subprocess.Popen(
                [sys.executable, "-m", "athena_ros.bench.loadgen", "--rate", "30",
                 "--cameras", str(N_CAMERAS), "--seconds", str(seconds + 30), "--stop-file",
                 str(stop_file), "--out", str(out), *loadgen],
                stdout=subprocess.PIPE, text=True,
                env=publisher_env(dict(os.environ), publishers))
            assert gen.stdout.readline().strip() == "publishing", "load generator did not start"
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            stopped = _stop_with_the_publisher(node, executor, started.episode_id, stop_file)
            assert stopped.success, stopped.message
            assert gen.wait(timeout=60) == 0
            time.sleep(1.5)  # the recorder's 1 Hz timer adds what came after the save
        finally:
            if gen is not None and gen.poll() is None:
                gen.kill()
            recorder.stop()
            executor.shutdown()
    seqs, latency, custom, _ = read_bag(Path(stopped.message))
    bag = {"seqs": seqs, "latency": latency, "custom": custom}
    return json.loads(out.read_text()), bag, statuses


def _truth(sent: dict, bag: dict) -> dict[str, int]:
    """Per topic, what the publisher sent or its writer dropped within the episode's span
    that is not in the bag."""
    start, stop = int(bag["custom"]["athena.start_ns"]), int(bag["custom"]["athena.stop_ns"])
    truth = {}
    for topic, times in sent["published"].items():
        missing = {k for k, t in enumerate(times) if start <= t <= stop} - set(
            bag["seqs"].get(topic, []))
        dropped = sum(start <= t <= stop for t in sent.get("writer_dropped", {}).get(topic, []))
        truth[topic] = len(missing) + dropped
    return truth


def _counted(bag: dict, topics) -> dict[str, int]:
    return {t: int(bag["custom"].get(lost_key(t), "0")) for t in topics}


def _assert_counted(truth: dict[str, int], counted: dict[str, int], custom: dict) -> None:
    """The bag's count is the truth on every topic; where the tail never arrived (counted from
    the stamps' cadence, or from the rate where a blocked publisher's stamps kept none) within
    one message: whether the message due at the stop was stamped before it or (its publisher
    a few ms late) after it, neither it nor a later one is there to tell."""
    for topic in truth:
        slack = 1 if {KEY_TAIL_PREFIX + topic, KEY_TAIL_CUT_PREFIX + topic} & set(custom) else 0
        assert abs(counted[topic] - truth[topic]) <= slack, (topic, truth, counted, {
            k: v for k, v in custom.items() if k.startswith(("athena.lost", "athena.tail"))})


def test_frames_the_publishers_writer_drops_are_counted_tail_included(tmp_path):
    # The documented drivers' step: the transport loses nothing, the writer drops 5% of the
    # frames, every frame for 1.2 s in the middle and, from 5.5 s on, every frame up to the
    # stop (a camera that hangs at the end).
    sent, bag, statuses = _record(tmp_path, "drivers", 6.5, "--height", "240", "--width", "320",
                                  "--drop-frames", "0.05", "--drop-window", "3.0:4.2",
                                  "--drop-window", "5.5:")
    truth = _truth(sent, bag)
    print(f"writer drops: lost (truth) {truth}")
    cams = CAMERAS[:N_CAMERAS]
    assert all(truth[c] > 60 for c in cams), truth  # the two stretches alone: 2 s
    custom = bag["custom"]
    _assert_counted(truth, _counted(bag, truth), custom)
    for cam in cams:  # no sequence gap shows them: the stamps gave the count
        assert custom[KEY_METHOD_PREFIX + cam] == "stamps"
        assert int(custom[KEY_TAIL_PREFIX + cam]) >= 28  # 5.5 s to the stop at 6.5 s: ~30
        assert float(custom[KEY_GAP_PREFIX + cam]) > 1.0
    (info,) = list_episodes(tmp_path / "bags" / DATASET)
    assert info.flagged and "max_camera_gap_s" in info.flagged, info.flagged
    # The middle stretch was warned of while recording.
    warns = [s.message for s in statuses if s.level == DiagnosticStatus.WARN]
    assert any(re.search(r"/cam_\w+ lost 1\.\d+ s in one stretch > max_camera_gap_s", m)
               for m in warns), warns[-3:]


def test_a_stop_behind_a_slow_transport_keeps_or_counts_the_tail(tmp_path):
    # Stock DDS settings with 480x640 frames in the same process: the control topics reach
    # the recorder a second or more late, in bursts with silence between them. The publisher
    # stops with the demo and its process ends at once: what was still in flight then never
    # arrives, leaves no sequence gap, and only the stamps' cadence can count it.
    sent, bag, _ = _record(tmp_path, "stock", 8.0, "--ack-wait", "-1")
    custom = bag["custom"]
    p99 = {t: json.loads(custom[latency_key(t)])["p99"] for t in CONTROL}
    if max(p99.values()) < 1000:  # an idle machine keeps up with two stock cameras
        pytest.skip(f"the stock transport delayed control by a p99 of only "
                    f"{max(p99.values()):.0f} ms here: the slow-transport case needs >= 1 s")
    truth = _truth(sent, bag)
    stop = int(custom["athena.stop_ns"])
    print(f"slow transport: control p99 {p99} ms; lost (truth) {truth}; counted "
          f"{_counted(bag, truth)}; " + "; ".join(
              f"{t}: {custom.get(KEY_METHOD_PREFIX + t)}, tail {custom.get(KEY_TAIL_PREFIX + t)},"
              f" last sent {(max(sent['published'][t]) - stop) / 1e6:.0f} ms after the stop"
              for t in truth))
    _assert_counted(truth, _counted(bag, truth), custom)
    # The tail is in the bag or counted: nothing published before the stop was dropped
    # silently, and what the recorder counted lost says so in the catalog.
    (info,) = list_episodes(tmp_path / "bags" / DATASET)
    if any(truth.values()):
        assert info.flagged, truth
