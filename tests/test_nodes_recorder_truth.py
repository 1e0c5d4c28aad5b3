"""The bag's count of lost messages against the publisher's own truth, where the sequence
numbers cannot tell: a camera driver whose writer drops frames itself, and a stop that comes
behind a backlog. The load generator (athena_ros.bench.loadgen) is the driver, in its own
process with a driver's DDS settings; it stops when the operator ends the demo (a fraction of
a second after the stop request, or at it, as a teleop leader does), and writes down every
message it published or dropped. The recorder runs as `ros2 run` starts it. A slowed or frozen
transport is a relay process between them (tests/slow_transport.py): it carries control topics
a fixed delay late, their DDS publication times kept, and can be frozen with SIGSTOP."""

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
from tests.slow_transport import DelayRelay, Freezes, remaps  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
DATASET = "truth"
N_CAMERAS = 2


def _params(bags: Path, cameras: int = N_CAMERAS) -> dict:
    cams = list(CAMERAS[:cameras])
    return {"bag_root": str(bags), "dataset": DATASET, "topics": [*CONTROL, *cams],
            "types": ["sensor_msgs/msg/JointState"] * 3 + ["sensor_msgs/msg/Image"] * len(cams),
            "qos": ["reliable"] * (3 + len(cams)), "min_free_mb": 1.0}


def _stop_with_the_publisher(node, executor, episode_id: str, stop_file: Path, tick):
    """Request the stop, then tell the publisher (it stops --linger seconds later); the
    response, once the recorder has waited for what was in flight, and the wall-clock times
    (ns) of the request and the response. ``tick``: called while waiting."""
    client = node.create_client(StopEpisode, "/recorder/stop_episode")
    try:
        assert client.wait_for_service(timeout_sec=30)
        requested = time.time_ns()
        future = client.call_async(StopEpisode.Request(episode_id=episode_id))
        stop_file.touch()  # the operator ended the demo: the teleop leader stops too
        deadline = time.monotonic() + 60
        while not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
            tick()
        assert future.done(), "stop_episode did not answer"
        return future.result(), requested, time.time_ns()
    finally:
        node.destroy_client(client)


def _record(tmp_path: Path, publishers: str, seconds: float, *loadgen: str,
            cameras: int = N_CAMERAS, params: dict | None = None, delayed=(),
            delay_s: float = 0.0, freezes=(), relay_dies: bool = False
            ) -> tuple[dict, dict, list]:
    """One episode of about ``seconds`` from a load generator with ``publishers'`` DDS settings
    (``loadgen``: its extra arguments; ``cameras``: how many publish; ``params``: the
    recorder's, besides the topics): (what it published and dropped, the bag with the stop's
    request and response times, the recorder's /diagnostics statuses). ``delayed`` topics
    reach the recorder through the relay, ``delay_s`` late, the relay frozen within each of
    ``freezes`` (seconds from the first message: (from, to)), killed 0.3 s after the stop
    request where ``relay_dies`` (what it holds then is lost); the stop is at ``seconds``."""
    out, stop_file = tmp_path / "published.json", tmp_path / "stop"
    statuses: list[DiagnosticStatus] = []
    with ros_context() as context:
        node = rclpy.create_node("truth_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda a: statuses.extend(s for s in a.status if "recorder" in s.name), 100)
        recorder = NodeProcess("recorder", tmp_path, {**_params(tmp_path / "bags", cameras),
                                                      **(params or {})})
        gen = relay = None
        try:
            wait_for(executor, lambda: f"recording {3 + cameras} topics" in recorder.output(),
                     "recorder", 60, [recorder])
            if delayed:
                relay = DelayRelay(dict.fromkeys(delayed, "sensor_msgs/msg/JointState"), delay_s,
                                   tmp_path / "relay.log")
                relay.wait_ready()
            frozen = Freezes(relay, freezes, seconds + 0.3 if relay_dies else None)
            time.sleep(1.0)  # discovery settles: the first response is matched
            started = call(node, executor, StartEpisode, "/recorder/start_episode",
                           StartEpisode.Request(task="truth", kind="demo"))
            assert started.success, started.message
            gen = subprocess.Popen(
                [sys.executable, "-m", "athena_ros.bench.loadgen", "--rate", "30",
                 "--cameras", str(cameras), "--seconds", str(seconds + 30), "--stop-file",
                 str(stop_file), "--out", str(out), *remaps(delayed), *loadgen],
                stdout=subprocess.PIPE, text=True,
                env=publisher_env(dict(os.environ), publishers))
            lines = [gen.stdout.readline()]
            while lines[-1] and lines[-1].strip() != "publishing" and len(lines) < 50:
                lines.append(gen.stdout.readline())  # past the middleware's log lines
            assert lines[-1].strip() == "publishing", f"load generator did not start: {lines}"
            frozen.begin()
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.02)
                frozen.tick()
            stopped, requested, answered = _stop_with_the_publisher(
                node, executor, started.episode_id, stop_file, frozen.tick)
            assert stopped.success, stopped.message
            frozen.finish()  # a freeze across the stop runs its course
            assert gen.wait(timeout=60) == 0
            # the recorder's 1 Hz timer adds what came after the save (the relay's last
            # messages come delay_s after the publisher's)
            time.sleep(1.5 + delay_s)
        finally:
            if gen is not None and gen.poll() is None:
                gen.kill()
            if relay is not None:
                relay.stop()
            recorder.stop()
            executor.shutdown()
    seqs, latency, custom, _ = read_bag(Path(stopped.message))
    bag = {"seqs": seqs, "latency": latency, "custom": custom, "requested_ns": requested,
           "answered_ns": answered}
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


#: The control topics the relay carries late; /follower_right/joint_states comes on time.
SLOW = ("/action", "/follower_left/joint_states")
DELAY_S = 1.2  # the slowed transport's delay
EPISODE_S = 6.0


def _through_the_relay(tmp_path: Path, delay_s: float, freezes=(), relay_dies=False,
                       **params):
    """An episode of the control topics alone (a leader's /action and both arms' joint states
    at 50 Hz, the drivers' DDS settings) with :data:`SLOW` through the relay; the publisher
    stops 0.3 s after the stop request (the recorder's stop time can be ~0.1 s after the
    request on a loaded machine: its service callback's). (sent, bag, truth, counted)."""
    sent, bag, _ = _record(tmp_path, "drivers", EPISODE_S, "--linger", "0.3",
                           *(["--ack-wait", "0"] if relay_dies else []), cameras=0,
                           params=params, delayed=SLOW, delay_s=delay_s, freezes=freezes,
                           relay_dies=relay_dies)
    truth = _truth(sent, bag)
    counted = _counted(bag, truth)
    stop = int(bag["custom"]["athena.stop_ns"])
    in_span = {t: sum(int(bag["custom"]["athena.start_ns"]) <= p <= stop for p in times)
               for t, times in sent["published"].items()}
    print(f"published in the span {in_span}; lost (truth) {truth}; counted {counted}; stop "
          f"time {(stop - bag['requested_ns']) / 1e6:.0f} ms and answer "
          f"{(bag['answered_ns'] - bag['requested_ns']) / 1e9:.2f} s after the request; "
          + "; ".join(f"{t}: p99 {json.loads(bag['custom'][latency_key(t)])['p99']:.0f} ms, "
                      f"{bag['custom'].get(KEY_METHOD_PREFIX + t)}, tail "
                      f"{bag['custom'].get(KEY_TAIL_PREFIX + t)}" for t in CONTROL))
    assert all(n > 40 * (EPISODE_S - 1) for n in in_span.values()), in_span
    # Every message published in the span is in the bag or counted in athena.lost.<topic>.
    _assert_counted(truth, counted, bag["custom"])
    assert truth["/follower_right/joint_states"] == 0  # the topic on time lost nothing
    return sent, bag, truth, counted


def _p99_ms(bag: dict, topic: str) -> float:
    return json.loads(bag["custom"][latency_key(topic)])["p99"]


@pytest.mark.parametrize(("stop_timeout_s", "relay_dies"),
                         [(10.0, False), (0.5, False), (4.0, True)],
                         ids=["kept", "counted_late", "counted_never_arrived"])
def test_a_stop_behind_a_slow_transport_keeps_or_counts_the_tail(tmp_path, stop_timeout_s,
                                                                relay_dies):
    # /action and the left arm reach the recorder 1.2 s after their publication. The leader
    # stops 0.3 s after the stop request: its last 1.2 s before the stop are still in flight.
    # With the default stop_timeout_s the stop waits them out. With 0.5 s it cannot: what had
    # not come is counted from the stamps' cadence (and, as it comes after the save, from the
    # sequence numbers). Where the transport dies with its backlog (the relay killed 0.3 s
    # after the stop request), it never comes: only the stamps count it (the stop waits out
    # stop_timeout_s then: a control topic silent since a second before the stop may be a
    # stalled publisher, and nothing tells the two apart).
    sent, bag, truth, counted = _through_the_relay(tmp_path, DELAY_S, relay_dies=relay_dies,
                                                   stop_timeout_s=stop_timeout_s)
    custom = bag["custom"]
    for topic in SLOW:  # the recorder saw a transport a second and more late
        assert _p99_ms(bag, topic) >= 1000 * DELAY_S - 50, (topic, _p99_ms(bag, topic))
    # The stop's time is the request's, not the end of its wait.
    stop = int(custom["athena.stop_ns"])
    assert 0 <= stop - bag["requested_ns"] < 0.5e9, (stop - bag["requested_ns"]) / 1e9
    waited_s = (bag["answered_ns"] - bag["requested_ns"]) / 1e9
    assert waited_s < stop_timeout_s + 1.0, waited_s  # bounded by stop_timeout_s
    (info,) = list_episodes(tmp_path / "bags" / DATASET)
    if stop_timeout_s > DELAY_S:
        assert waited_s >= DELAY_S, waited_s  # it waited for the backlog it had seen
    else:
        assert waited_s < DELAY_S, waited_s
    if stop_timeout_s > DELAY_S and not relay_dies:
        assert truth == dict.fromkeys(CONTROL, 0) and counted == truth, (truth, counted)
        assert "messages lost" not in (info.flagged or ""), info.flagged
        return
    # What was in flight at the stop's end (counted_late) or the relay's death: ~0.7 s of 50 Hz
    # or ~0.9 s.
    expected = 50 * (DELAY_S - (0.3 if relay_dies else stop_timeout_s))
    for topic in SLOW:
        assert abs(truth[topic] - expected) <= 10, (truth, expected)
        assert {KEY_TAIL_PREFIX + topic, KEY_TAIL_CUT_PREFIX + topic} & set(custom), topic
        if relay_dies:  # no sequence gap shows them
            assert custom[KEY_METHOD_PREFIX + topic] == "stamps", topic
    assert info.flagged and "/action messages lost" in info.flagged, info.flagged


def test_a_frozen_transport_keeps_the_tail(tmp_path):
    # The relay carries the slow topics at once, and is frozen (SIGSTOP) for 1.5 s in the
    # middle of the episode and again from 1.2 s before the stop request to 0.3 s after it:
    # nothing of them comes meanwhile, then the backlog at once.
    freezes = [(2.0, 3.5), (EPISODE_S - 1.2, EPISODE_S + 0.3)]
    sent, bag, truth, counted = _through_the_relay(tmp_path, 0.0, freezes)
    for topic in SLOW:
        assert _p99_ms(bag, topic) >= 1000, (topic, _p99_ms(bag, topic))
    # The stop waited for the stalled topics (default stop_timeout_s): all of it is kept.
    assert truth == dict.fromkeys(CONTROL, 0) and counted == truth, (truth, counted)
