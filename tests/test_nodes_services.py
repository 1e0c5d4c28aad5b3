"""Service calls that cannot hang: :func:`athena_ros.nodes.common.call_service` waits with a
deadline, retries a request whose reply did not come, and the server answers the retry of a
request id with its first answer (one episode per id); an absent server is a clear error
naming the service. Real node processes on the session's DDS graph."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.srv import DiscardEpisode, StartEpisode, StopEpisode  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.nodes.common import ServiceCallError, call_service  # noqa: E402
from tests.nodes_harness import NodeProcess, call  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture
def client():
    with ros_context() as context:
        node = rclpy.create_node("services_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        yield node, executor
        executor.shutdown()


def test_a_lost_reply_is_retried_and_the_recorder_starts_one_episode(
        tmp_path: Path, client) -> None:
    """The recorder is frozen (SIGSTOP) while the client asks: the first attempt gets no
    answer, the client asks again with the same request id, and once the recorder runs on it
    takes both requests; it starts one episode and answers the retry with that episode."""
    node, executor = client
    bags = tmp_path / "bags"
    recorder = NodeProcess("recorder", tmp_path, {"bag_root": str(bags), "dataset": "svc",
                                                  "min_free_mb": 1.0})
    try:
        # Up and answering first (so the freeze below hits a recorder that serves).
        first = call(node, executor, StartEpisode, "/recorder/start_episode",
                     StartEpisode.Request(task="lift_right", kind="demo"))
        assert first.success, first.message
        assert call(node, executor, DiscardEpisode, "/recorder/discard_episode",
                    DiscardEpisode.Request(episode_id=first.episode_id)).success
        start_client = node.create_client(StartEpisode, "/recorder/start_episode")
        os.killpg(recorder.proc.pid, signal.SIGSTOP)
        frozen_at = time.monotonic()
        thawed: list[float] = []

        def spin(seconds: float) -> None:  # thaw the recorder 2.5 s after the first attempt
            if not thawed and time.monotonic() - frozen_at > 2.5:
                os.killpg(recorder.proc.pid, signal.SIGCONT)
                thawed.append(time.monotonic())
            executor.spin_once(timeout_sec=seconds)

        request = StartEpisode.Request(task="lift_right", kind="rollout", request_id="rq-1")
        try:
            answer = call_service(start_client, request, timeout_s=2.0, attempts=5, spin=spin,
                                  logger=node.get_logger())
        finally:
            os.killpg(recorder.proc.pid, signal.SIGCONT)
        assert thawed, "answered while the recorder was frozen"
        assert answer.success, answer.message
        # A request with the same id later still gets that episode, not a second one...
        again = call(node, executor, StartEpisode, "/recorder/start_episode",
                     StartEpisode.Request(task="lift_right", kind="rollout", request_id="rq-1"))
        assert (again.success, again.episode_id) == (True, answer.episode_id)
        # ...while a new request id is a new request: refused, an episode is recording.
        other = call(node, executor, StartEpisode, "/recorder/start_episode",
                     StartEpisode.Request(task="lift_right", kind="rollout"))
        assert not other.success and answer.episode_id in other.message
        rollouts = sorted(p.name for p in (bags / "svc").iterdir() if "rollout" in p.name)
        assert rollouts == [answer.episode_id], rollouts
        discard = DiscardEpisode.Request(episode_id=answer.episode_id)
        discarded = call(node, executor, DiscardEpisode, "/recorder/discard_episode", discard)
        assert discarded.success, discarded.message
        # A repeated discard of that episode (a retry) gets the same answer, not "not
        # recording"; a stop naming it is refused (it is not recording).
        assert call(node, executor, DiscardEpisode, "/recorder/discard_episode",
                    discard) == discarded
        stop = StopEpisode.Request(episode_id=answer.episode_id)
        assert not call(node, executor, StopEpisode, "/recorder/stop_episode", stop).success
        log = recorder.output()
        # the frozen attempts taken after the thaw and the later repeat: all answered as before
        assert log.count("repeated request rq-1: answered as before") >= 2, log[-3000:]
    finally:
        recorder.stop()


def test_an_absent_service_is_a_clear_error_naming_it(client) -> None:
    node, executor = client
    absent = node.create_client(StartEpisode, "/nobody/start_episode")
    began = time.monotonic()
    with pytest.raises(ServiceCallError, match=r"service /nobody/start_episode did not "
                                               r"appear within 1.5 s"):
        call_service(absent, StartEpisode.Request(), timeout_s=1.0, wait_s=1.5,
                     spin=lambda s: executor.spin_once(timeout_sec=s))
    assert time.monotonic() - began < 10.0
