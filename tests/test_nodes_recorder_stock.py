"""The recorder beside publishers that we do not configure: a load generator on the stock Jazzy
Fast DDS settings (as a camera driver's launch leaves them) in its own process, the recorder
as `ros2 run` starts it. With the stock settings the recorder warns on /diagnostics and the
loss in the bag equals the truth from the generator's sequence numbers (the episode's tail
included), or is marked as a floor where a camera went silent; with the documented publisher
step (README "Recording an ALOHA") nothing is lost and the control topics arrive before the
recorder's latency warning (p99 under 50 ms)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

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
    KEY_REPORTED_PREFIX,
    KEY_SILENT_PREFIX,
    SILENT_MIN_S,
    lost_key,
)
from athena_ros.episodes.watch import latency_key  # noqa: E402
from tests.nodes_harness import NodeProcess, call, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
DATASET = "stock"
N_CAMERAS = 2
#: The publisher step the README documents for camera drivers' launch files.
DOCUMENTED_STEP = "drivers"
#: The recorder's latency_warn_ms as shipped, which these tests keep.
LATENCY_WARN_MS = float(yaml.safe_load(
    (Path(__file__).parents[1] / "config" / "recorder.yaml").read_text()
)["recorder"]["ros__parameters"]["latency_warn_ms"])


def _params(bags: Path, cam_qos: str, **extra) -> dict:
    cams = list(CAMERAS[:N_CAMERAS])
    return {"bag_root": str(bags), "dataset": DATASET, "topics": [*CONTROL, *cams],
            "types": ["sensor_msgs/msg/JointState"] * 3 + ["sensor_msgs/msg/Image"] * len(cams),
            "qos": ["reliable"] * 3 + [cam_qos] * len(cams), "min_free_mb": 1.0, **extra}


def _record(tmp_path: Path, publishers: str, cam_qos: str = "reliable", seconds: float = 7.0,
            **params) -> tuple[dict, dict, list]:
    """One episode of ``seconds`` while the generator (``publishers``' DDS settings) keeps
    publishing 3 s past the stop: (what was published, the bag, the recorder's statuses)."""
    out = tmp_path / "published.json"
    statuses: list[DiagnosticStatus] = []
    with ros_context() as context:
        node = rclpy.create_node("stock_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda a: statuses.extend(s for s in a.status if "recorder" in s.name), 100)
        recorder = NodeProcess("recorder", tmp_path, _params(tmp_path / "bags", cam_qos,
                                                             **params))
        gen = None
        try:
            wait_for(executor, lambda: "recording 5 topics" in recorder.output(), "recorder",
                     60, [recorder])
            time.sleep(1.0)  # discovery settles: the first response is matched
            started = call(node, executor, StartEpisode, "/recorder/start_episode",
                           StartEpisode.Request(task="stock", kind="demo"))
            assert started.success, started.message
            gen = subprocess.Popen(
                [sys.executable, "-m", "athena_ros.bench.loadgen", "--rate", "30", "--qos",
                 cam_qos, "--cameras", str(N_CAMERAS), "--seconds", str(seconds + 3.0),
                 "--out", str(out)],
                stdout=subprocess.PIPE, text=True, env=publisher_env(dict(os.environ),
                                                                     publishers))
            assert gen.stdout.readline().strip() == "publishing", "load generator did not start"
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            stopped = call(node, executor, StopEpisode, "/recorder/stop_episode",
                           StopEpisode.Request(episode_id=started.episode_id))
            assert stopped.success, stopped.message
            assert gen.wait(timeout=60) == 0
            time.sleep(1.5)  # the recorder's 1 Hz timer adds what came after the save
        finally:
            if gen is not None and gen.poll() is None:
                gen.kill()
            recorder.stop()
            executor.shutdown()
    seqs, latency, custom, _ = read_bag(Path(stopped.message))
    bag = {"path": Path(stopped.message), "seqs": seqs, "latency": latency, "custom": custom}
    return json.loads(out.read_text())["published"], bag, statuses


def _assert_counted(published: dict, bag: dict) -> dict[str, int]:
    """The bag's per-topic loss equals the truth where the recorder had evidence of it, and
    says where it is a floor. Exactly on control topics (reliable: what is lost across the stop
    shows up as a gap when the stream resumes); within one frame on a best-effort camera, where
    frames are lost right across the stop and a lost frame's publication time can only be
    placed between its neighbours'; within 5% where the count came from the middleware's
    reports (those of the last frames before the stop come after it). A camera that went
    silent (on a loaded machine the stock publisher's frames may stop arriving at all) leaves
    no gap for what it published since: the bag marks the silence, its length is right, and
    what the count misses was published within it. No count exceeds the truth."""
    truth = _truth(published, bag)
    custom = bag["custom"]
    counted = {t: int(custom.get(lost_key(t), "0")) for t in published}
    assert {t: counted[t] for t in CONTROL} == {t: truth[t] for t in CONTROL}
    start, stop = int(custom["athena.start_ns"]), int(custom["athena.stop_ns"])
    for topic, times in published.items():
        tolerance = (max(2, math.ceil(0.05 * truth[topic]))
                     if KEY_REPORTED_PREFIX + topic in custom else 1)
        assert counted[topic] <= truth[topic] + tolerance, (topic, counted, truth)
        unexplained = truth[topic] - counted[topic]
        if (silent := custom.get(KEY_SILENT_PREFIX + topic)) is not None:
            received = [times[k] for k in bag["seqs"].get(topic, []) if start <= times[k] <= stop]
            quiet_ns = stop - max(received, default=start)
            assert SILENT_MIN_S <= float(silent) <= quiet_ns / 1e9 + 0.01, (topic, silent)
            unexplained -= sum(stop - float(silent) * 1e9 < t <= stop for t in times)
        assert unexplained <= tolerance, (topic, counted, truth, custom.get(KEY_SILENT_PREFIX
                                                                             + topic))
    return truth


def _truth(published: dict, bag: dict) -> dict[str, int]:
    """Per topic: messages published within the episode's span that are not in the bag."""
    start, stop = int(bag["custom"]["athena.start_ns"]), int(bag["custom"]["athena.stop_ns"])
    return {topic: len({k for k, t in enumerate(times) if start <= t <= stop}
                       - set(bag["seqs"].get(topic, [])))
            for topic, times in published.items()}


def test_stock_publishers_are_warned_of_and_their_loss_counted_to_the_message(tmp_path):
    published, bag, statuses = _record(tmp_path, "stock", "sensor_data")
    truth = _assert_counted(published, bag)
    # The bag holds what was published within the span, whenever it arrived
    start, stop = int(bag["custom"]["athena.start_ns"]), int(bag["custom"]["athena.stop_ns"])
    for topic, seqs in bag["seqs"].items():
        assert all(start <= published[topic][k] <= stop for k in seqs), topic
    late = {t: json.loads(bag["custom"][latency_key(t)])["p99"] for t in CONTROL}
    # Stock settings cost messages or control latency: warned of during the episode ...
    warns = [s for s in statuses if s.level == DiagnosticStatus.WARN and "recording" in s.message]
    assert warns, f"no WARN on /diagnostics; lost {truth}, control p99 {late} ms"
    assert "latency p99" in warns[-1].message or "lost" in warns[-1].message
    # ... and in the bag, which the catalog flags
    assert bag["custom"]["athena.warnings"]
    (info,) = list_episodes(tmp_path / "bags" / DATASET)
    assert info.flagged and "recorder warned" in info.flagged


def test_documented_publisher_step_loses_nothing_and_control_is_on_time(tmp_path):
    published, bag, _ = _record(tmp_path, DOCUMENTED_STEP)
    assert _truth(published, bag) == dict.fromkeys(published, 0)
    # On time is what the recorder promises: no control topic's p99 (header stamp -> the
    # recorder's reception) reaches its warning threshold, so the episode is not flagged. How
    # fast on an idle machine (p99 4-5 ms) is bench recorder's figure (RESULTS.md); a loaded
    # one (the tests beside a busy loop and a benchmark: 27 ms) is not a failure of the step.
    for topic in CONTROL:
        lat = sorted(bag["latency"][topic])
        p99_ms = lat[int(0.99 * (len(lat) - 1))] / 1e6
        assert p99_ms < LATENCY_WARN_MS, f"{topic}: latency p99 {p99_ms:.1f} ms"
    assert all(bag["custom"][lost_key(t)] == "0" for t in published)
    assert "athena.warnings" not in bag["custom"], bag["custom"]["athena.warnings"]


def test_a_stop_that_cannot_wait_counts_the_rest_as_lost_exactly(tmp_path):
    published, bag, _ = _record(tmp_path, "stock", "sensor_data", seconds=5.0,
                                stop_timeout_s=0.0)
    # The topics still delivering had their tails estimated at the save, then recounted from
    # the messages of the episode's span that arrived after it.
    assert any(k.startswith("athena.tail_cut.") for k in bag["custom"]), bag["custom"]
    _assert_counted(published, bag)
