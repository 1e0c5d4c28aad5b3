"""recorder: one episode bag per episode, from serialized messages as they arrive.

Services (node-private, as rosbag2's recorder): ``~/start_episode``, ``~/stop_episode``,
``~/discard_episode``. Events on ``/athena/episodes``. Messages are taken raw (CDR bytes, no
deserialization) and written by the core :class:`RecordingSession` on its own thread; a full
queue drops and counts. On start-up, episodes left by a crash are recovered from their journal.
"""

from __future__ import annotations

import threading
import time

from athena_msgs.msg import EpisodeEvent
from athena_msgs.srv import DiscardEpisode, StartEpisode, StopEpisode
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, new_episode_id, validate_name
from athena_ros.episodes.recording import RecordingSession, recover_interrupted
from athena_ros.nodes.common import Diagnostics, events_qos, message_type, qos_by_name, run, to_time

DEFAULT_TOPICS = [
    "/follower_left/joint_states",
    "/follower_right/joint_states",
    "/action",
    "/sim/object_pose",
]
DEFAULT_TYPES = [
    "sensor_msgs/msg/JointState",
    "sensor_msgs/msg/JointState",
    "sensor_msgs/msg/JointState",
    "geometry_msgs/msg/PoseStamped",
]


class Recorder(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        self.bag_root = self.declare_parameter("bag_root", "bags").value
        self.dataset = validate_name(self.declare_parameter("dataset", "sim_demo").value, "dataset")
        topics = list(self.declare_parameter("topics", DEFAULT_TOPICS).value)
        types = list(self.declare_parameter("types", DEFAULT_TYPES).value)
        qos = list(self.declare_parameter("qos", ["reliable"] * len(topics)).value)
        self.queue_size = int(self.declare_parameter("queue_size", 2000).value)
        events_topic = self.declare_parameter("events_topic", "/athena/episodes").value
        # On stop, keep recording until the topics are quiet this long (messages still in
        # flight when the operator hits stop belong to the episode), at most stop_timeout_s.
        self.settle_s = float(self.declare_parameter("stop_settle_s", 0.3).value)
        self.stop_timeout_s = float(self.declare_parameter("stop_timeout_s", 3.0).value)
        if not (len(topics) == len(types) == len(qos)):
            raise ValueError("parameters topics, types and qos must have the same length")

        self.diagnostics = Diagnostics(self)
        self.events = self.create_publisher(EpisodeEvent, events_topic, events_qos())
        self._lock = threading.Lock()
        self.session: RecordingSession | None = None
        self._last_message = time.monotonic()
        self.lost = 0
        messages = MutuallyExclusiveCallbackGroup()  # apart from the services, so both run
        self.qos = dict(zip(topics, qos, strict=True))
        for topic, type_name, qos_name in zip(topics, types, qos, strict=True):
            self.create_subscription(
                message_type(type_name),
                topic,
                lambda data, t=topic, m=type_name: self._on_message(t, m, data),
                qos_by_name(qos_name),
                raw=True,
                callback_group=messages,
                event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost),
            )
        self.create_service(StartEpisode, "~/start_episode", self._start)
        self.create_service(StopEpisode, "~/stop_episode", self._stop)
        self.create_service(DiscardEpisode, "~/discard_episode", self._discard)
        for path, outcome in recover_interrupted(self.bag_root, self.dataset):
            self.get_logger().warning(f"interrupted episode {path}: {outcome}")
        self._update_diagnostics()
        self.create_timer(1.0, self._update_diagnostics)
        self.get_logger().info(
            f"recording {len(topics)} topics into {self.bag_root}/{self.dataset}/<episode_id>"
        )

    def _on_lost(self, status) -> None:
        """Messages the middleware dropped before they reached us count as dropped too."""
        self.lost += status.total_count_change
        if self.session is not None:
            self.session.stats.dropped += status.total_count_change
        self.get_logger().warning(f"{status.total_count_change} message(s) lost by the middleware")

    def _on_message(self, topic: str, msgtype: str, data: bytes) -> None:
        self._last_message = time.monotonic()
        session = self.session
        if session is not None:
            session.offer(topic, msgtype, data, self.get_clock().now().nanoseconds)

    def _start(self, request: StartEpisode.Request, response: StartEpisode.Response):
        try:
            task = validate_name(request.task, "task")
            if request.kind not in F.KINDS:
                raise ValueError(f"kind must be one of {sorted(F.KINDS)}, got {request.kind!r}")
            with self._lock:
                if self.session is not None:
                    raise ValueError(f"episode {self.session.episode_id} is still recording")
                session = RecordingSession(
                    self.bag_root, self.dataset, new_episode_id(request.kind, task),
                    request.kind, task, qos=self.qos, queue_size=self.queue_size,
                )
                session.start()
                self.session = session
        except (ValueError, InvalidNameError, EpisodeError) as exc:
            self.diagnostics.reject(f"start_episode: {exc}")
            response.success, response.message = False, str(exc)
            return response
        self._announce(session, EpisodeEvent.EVENT_STARTED, str(session.path))
        self.get_logger().info(f"started {session.kind} episode {session.episode_id}")
        response.success, response.episode_id = True, session.episode_id
        response.message = str(session.path)
        return response

    def _take(self, episode_id: str) -> RecordingSession:
        deadline = time.monotonic() + self.stop_timeout_s
        while time.monotonic() < deadline:
            if time.monotonic() - self._last_message >= self.settle_s:
                break
            time.sleep(0.02)
        with self._lock:
            session = self.session
            if session is None:
                raise ValueError("no episode is recording")
            if episode_id and episode_id != session.episode_id:
                raise ValueError(f"episode {episode_id!r} is not recording")
            self.session = None
            return session

    def _take_or_reject(self, service: str, episode_id: str, response) -> RecordingSession | None:
        """The session to stop or discard; None (response filled, rejection logged) if none."""
        try:
            return self._take(episode_id)
        except ValueError as exc:
            self.diagnostics.reject(f"{service}: {exc}")
            response.success, response.message = False, str(exc)
            return None

    def _stop(self, request: StopEpisode.Request, response: StopEpisode.Response):
        session = self._take_or_reject("stop_episode", request.episode_id, response)
        if session is None:
            return response
        try:
            path = session.stop()
        except EpisodeError as exc:
            self._announce(session, EpisodeEvent.EVENT_DISCARDED, str(session.path))
            response.success, response.message = False, str(exc)
            self.get_logger().error(str(exc))
            return response
        self._announce(session, EpisodeEvent.EVENT_SAVED, str(path))
        stats = session.stats
        self.get_logger().info(
            f"saved episode {session.episode_id}: {session.length} samples, {stats.written} "
            f"messages, {stats.dropped} dropped, {stats.write_errors} write errors"
        )
        response.success, response.message, response.length = True, str(path), session.length
        return response

    def _discard(self, request: DiscardEpisode.Request, response: DiscardEpisode.Response):
        session = self._take_or_reject("discard_episode", request.episode_id, response)
        if session is None:
            return response
        session.discard()
        self._announce(session, EpisodeEvent.EVENT_DISCARDED, str(session.path))
        response.success, response.message = True, f"discarded {session.episode_id}"
        return response

    def _announce(self, session: RecordingSession, event: str, path: str) -> None:
        msg = EpisodeEvent(
            episode_id=session.episode_id, dataset=self.dataset, task=session.task,
            kind=session.kind, event=event, path=path, length=session.length,
            stamp=to_time(self.get_clock().now().nanoseconds),
        )
        self.events.publish(msg)

    def _update_diagnostics(self) -> None:
        session = self.session
        d = self.diagnostics
        if session is None:
            d.values = {"recording": "none", "lost_by_middleware": self.lost}
            d.message, d.level = "idle", DiagnosticStatus.OK
            return
        s = session.stats
        d.values = {
            "recording": session.episode_id, "samples": session.length, "written": s.written,
            "dropped": s.dropped, "write_errors": s.write_errors, "last_error": s.last_error,
            "lost_by_middleware": self.lost,
        }
        bad = s.dropped or s.write_errors
        d.level = DiagnosticStatus.WARN if bad else DiagnosticStatus.OK
        d.message = f"recording {session.episode_id}" + (
            f" ({s.dropped} dropped, {s.write_errors} write errors)" if bad else ""
        )

    def close(self) -> None:
        """On shutdown, a recording in progress is saved, not lost."""
        session, self.session = self.session, None
        if session is not None:
            try:
                session.stop()
            except EpisodeError as exc:
                self.get_logger().error(str(exc))


def main() -> None:
    run(Recorder)


if __name__ == "__main__":
    main()
