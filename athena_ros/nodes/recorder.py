"""recorder: one episode bag per episode, from serialized messages as they arrive.

Services (node-private, as rosbag2's recorder): ``~/start_episode``, ``~/stop_episode``,
``~/discard_episode``. Events on ``/athena/episodes``. Messages are taken raw (CDR bytes, no
deserialization) by a second node, ``recorder_topics``, on its own single-threaded executor
thread (a third of the multi-threaded executor's CPU per message), control topics subscribed
first so that in every wait cycle joint states and ``/action`` are taken before camera
frames; services, diagnostics and the stop wait run beside it on this node's executor. The
core :class:`RecordingSession` writes on a third thread. Messages are stamped with their
middleware reception time; gaps in each publisher's sequence numbers count as lost
(/diagnostics, the bag's ``athena.lost.<topic>``). A control topic whose latency (publication
to reception) p99 over the last second passes ``latency_warn_ms``, or any loss, turns
/diagnostics to WARN during the episode and goes into the bag's ``athena.warnings`` (which
flags it in the catalog; :mod:`~athena_ros.episodes.watch`).

On topics with a steady rate the header stamps count too (frames a publisher's writer
dropped before numbering them leave no sequence gap): the bag's count is the larger of the two,
``athena.lost_method.<topic>`` says which (:mod:`~athena_ros.episodes.recording_stamps`). A
camera that lost more than ``max_camera_gap_s`` in one stretch warns and flags the episode.

An episode holds the messages published (DDS source timestamp) between the start and stop
requests, however late they arrive (a publisher on a slow transport can be seconds behind):
``stop_episode`` waits (at most ``stop_timeout_s``) until every topic has delivered a message
published after the stop, or the latency it has shown (its episode p99 or its last message's,
plus a margin) has passed since the stop and it has been quiet ``stop_settle_s``; lost
messages around it are placed in time by their neighbours'. What had not arrived by then is
counted from the stamps' cadence (``athena.lost_tail.<topic>``); a topic still behind has its
tail estimated (``athena.tail_cut.<topic>``), recounted exactly from what arrives after the
save. A write error (full disk) ends the episode, keeping what was written; start refuses below
``min_free_mb``. On start-up (and before each start) crashed episodes are recovered.
"""

from __future__ import annotations

import contextlib
import functools
import shutil
import threading
import time
from pathlib import Path

from athena_msgs.msg import EpisodeEvent
from athena_msgs.srv import DiscardEpisode, StartEpisode, StopEpisode
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, new_episode_id, validate_name
from athena_ros.episodes.recording import RecordingSession
from athena_ros.episodes.recording_stamps import (
    TailRecount,
    has_header,
    header_stamp_ns,
    membership_ns,
)
from athena_ros.episodes.recovery import recover_interrupted
from athena_ros.episodes.watch import ClosedSpan, SequenceTracker, missing_in_span
from athena_ros.influence.store_budget import MIN_FREE_MB
from athena_ros.nodes.common import (
    Diagnostics,
    ReplyCache,
    events_qos,
    message_type,
    qos_by_name,
    run,
    set_nice,
    to_time,
)
from athena_ros.nodes.recorder_status import RecorderStatus

DEFAULT_TOPICS = ["/follower_left/joint_states", "/follower_right/joint_states", "/action",
                  "/sim/object_pose"]
DEFAULT_TYPES = ["sensor_msgs/msg/JointState"] * 3 + ["geometry_msgs/msg/PoseStamped"]
DEFAULT_CONTROL = DEFAULT_TOPICS[:3]
NEVER = 2**63 - 1
STALLED_NS = 1_000_000_000
# A new publisher's first number counts what it published before: as lost only when that many
# could have been sent since the start at this rate (else it was matched late, not lossy).
NEW_PUBLISHER_HZ = 100.0
#: The stop waits for a topic's backlog as long as the latency it has shown times this, plus
#: TAIL_MARGIN_S: a reliable retransmission can come later than the p99.
TAIL_FACTOR = 1.5
TAIL_MARGIN_S = 0.2


class Recorder(RecorderStatus, Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        p = self.declare_parameter
        self.bag_root = p("bag_root", "bags").value
        self.dataset = validate_name(p("dataset", "sim_demo").value, "dataset")
        topics = list(p("topics", DEFAULT_TOPICS).value)
        types = list(p("types", DEFAULT_TYPES).value)
        qos = list(p("qos", ["reliable"] * len(topics)).value)
        self.control = frozenset(p("control_topics", DEFAULT_CONTROL).value)
        self.max_queue_mb = float(p("max_queue_mb", 512.0).value)
        nice = int(p("nice", 0).value)
        self.flush_s = float(p("flush_s", 0.2).value)
        # the same reserve the feature store keeps free (a curation never takes it)
        self.min_free_mb = float(p("min_free_mb", MIN_FREE_MB).value)
        events_topic = p("events_topic", "/athena/episodes").value
        self.settle_s = float(p("stop_settle_s", 0.3).value)
        self.stop_timeout_s = float(p("stop_timeout_s", 10.0).value)
        self.latency_warn_ms = float(p("latency_warn_ms", 50.0).value)
        self.max_camera_gap_s = float(p("max_camera_gap_s", 0.5).value)
        if not (len(topics) == len(types) == len(qos)):
            raise ValueError("parameters topics, types and qos must have the same length")

        self.diagnostics = Diagnostics(self)
        self.events = self.create_publisher(EpisodeEvent, events_topic, events_qos())
        self._lock = threading.Lock()
        self.session: RecordingSession | None = None
        self.sequences = SequenceTracker()
        self._last_rx: dict[str, float] = {}  # monotonic time of the last message per topic
        self._last_stamp: dict[str, int] = {}  # publication stamp of the last message per topic
        self._lag_s: dict[str, float] = {}  # its latency
        self._last_header: dict[str, int] = {}  # its header stamp (0: none)
        self._last_any_rx = 0.0
        self.lost_outside = 0  # lost while no episode was recording
        self._middleware_lost: dict[str, int] = {}  # reported by the middleware, per topic
        self.last_episode: dict[str, object] = {}
        # The episode ended last: messages of its span taken only after it ended (the recorder
        # was behind) are added to the bag's athena.lost.<topic> by the timer once it is saved.
        self._closed: ClosedSpan | None = None
        self._closed_tails = TailRecount(0, 0, {})  # its tails counted from the stamps
        self._late_lock = threading.Lock()
        self.qos = dict(zip(topics, qos, strict=True))
        self.topics_node = Node("recorder_topics", context=self.context)
        # Control topics first: the executor serves ready subscriptions in creation order.
        order = sorted(range(len(topics)), key=lambda i: topics[i] not in self.control)
        for i in order:
            topic, type_name = topics[i], types[i]
            self.topics_node.create_subscription(
                message_type(type_name), topic,
                functools.partial(self._on_message, topic, type_name),
                qos_by_name(qos[i]), raw=True,
                event_callbacks=SubscriptionEventCallbacks(
                    message_lost=functools.partial(self._on_lost, topic)
                ),
            )
        self._topics_executor = SingleThreadedExecutor(context=self.context)
        self._topics_executor.add_node(self.topics_node)
        self._topics_thread = threading.Thread(target=self._spin_topics, daemon=True)
        self._topics_thread.start()
        if nice:
            set_nice(self, nice)
        services = MutuallyExclusiveCallbackGroup()
        # A retried request (its reply lost) gets the first answer: one episode per request id,
        # one stop or discard per episode.
        log = self.get_logger()
        self.create_service(StartEpisode, "~/start_episode", ReplyCache(
            lambda r: r.request_id, logger=log).wrap(self._start), callback_group=services)
        self.create_service(StopEpisode, "~/stop_episode", ReplyCache(
            lambda r: r.episode_id, logger=log).wrap(self._stop), callback_group=services)
        self.create_service(DiscardEpisode, "~/discard_episode", ReplyCache(
            lambda r: r.episode_id, logger=log).wrap(self._discard), callback_group=services)
        self._recover()
        self._update_diagnostics()
        self.create_timer(1.0, self._tick, callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(
            f"recording {len(topics)} topics ({len(self.control & set(topics))} control) into "
            f"{self.bag_root}/{self.dataset}/<episode_id>"
        )

    def _spin_topics(self) -> None:
        with contextlib.suppress(Exception):  # shutdown of the context ends the spin
            self._topics_executor.spin()

    def _recover(self) -> None:
        for path, outcome in recover_interrupted(self.bag_root, self.dataset):
            self.get_logger().warning(f"interrupted episode {path}: {outcome}")

    # ---- messages --------------------------------------------------------------------
    def _on_lost(self, topic: str, status) -> None:
        """The middleware reports messages it lost. The sequence numbers count them exactly once
        a later message arrives; where none does, the reports are the episode's floor."""
        count = int(status.total_count_change)
        session = self.session
        if session is not None:
            session.report_lost(topic, count, self.get_clock().now().nanoseconds)
        self._middleware_lost[topic] = self._middleware_lost.get(topic, 0) + count
        self.get_logger().warning(
            f"{self._middleware_lost[topic]} message(s) of {topic} lost by the middleware so far",
            throttle_duration_sec=5.0)

    def _on_message(self, topic: str, msgtype: str, data: bytes, info: dict) -> None:
        stamp = int(info.get("received_timestamp") or 0) or self.get_clock().now().nanoseconds
        source = int(info.get("source_timestamp") or 0)
        sequence = int(info.get("publication_sequence_number", 0))
        header = header_stamp_ns(data) if has_header(msgtype) else 0
        self._last_header[topic] = header
        # publication time (or an earlier header stamp): what decides the episode it belongs to
        when = membership_ns(source or stamp, header)
        gap, prev, new_run = self.sequences.observe_span(topic, sequence, when)
        self._last_rx[topic] = self._last_any_rx = time.monotonic()
        self._last_stamp[topic] = when
        self._lag_s[topic] = (time.time_ns() - when) / 1e9  # how far behind the publisher
        with self._lock:  # not beside _take: in the bag before its stamps' count, or late after
            session = self.session
            if new_run:  # a publisher's first messages: lost only if it started in the episode
                gap = gap if session is not None and session.in_span(when) and (
                    gap <= (when - session.start_ns) * NEW_PUBLISHER_HZ / 1e9) else 0
            if session is not None:
                inside = missing_in_span(gap, prev, when, session.start_ns, NEVER
                                         if session.cutoff_ns is None else session.cutoff_ns)
                if inside:
                    session.lose(topic, inside)
                self.lost_outside += gap - inside
                session.offer(topic, msgtype, data, stamp, source, sequence, header)
                return
        inside = 0
        with self._late_lock:
            if self._closed is not None:  # lost or late messages of the episode just ended
                inside = self._closed.observe(topic, gap, prev, when)
                self._closed_tails.observe(topic, header, when)
        self.lost_outside += gap - inside

    # ---- services --------------------------------------------------------------------
    def _start(self, request: StartEpisode.Request, response: StartEpisode.Response):
        start_ns = self.get_clock().now().nanoseconds
        try:
            task = validate_name(request.task, "task")
            if request.kind not in F.KINDS:
                raise ValueError(f"kind must be one of {sorted(F.KINDS)}, got {request.kind!r}")
            if self.session is not None:
                raise ValueError(f"episode {self.session.episode_id} is still recording")
            self._check_space()
            self._recover()
            session = RecordingSession(
                Path(self.bag_root), self.dataset, new_episode_id(request.kind, task),
                request.kind, task, qos=self.qos, control=self.control,
                max_queue_mb=self.max_queue_mb, flush_s=self.flush_s, start_ns=start_ns,
                latency_warn_ms=self.latency_warn_ms, max_camera_gap_s=self.max_camera_gap_s,
                stamps_before={t: h for t, h in self._last_header.items() if h},
            )
            session.start()
            with self._lock:
                self.session = session
        except (ValueError, InvalidNameError, EpisodeError, OSError) as exc:
            self.diagnostics.reject(f"start_episode: {exc}")
            response.success, response.message = False, str(exc)
            return response
        self._announce(session, EpisodeEvent.EVENT_STARTED, str(session.path))
        self.get_logger().info(f"started {session.kind} episode {session.episode_id}")
        response.success, response.episode_id = True, session.episode_id
        response.message = str(session.path)
        return response

    def _check_space(self) -> None:
        root = Path(self.bag_root)
        root.mkdir(parents=True, exist_ok=True)
        free_mb = shutil.disk_usage(root).free / 1e6
        if free_mb < self.min_free_mb:
            raise ValueError(
                f"only {free_mb:.0f} MB free under {root} (min_free_mb is {self.min_free_mb:g})"
            )

    def _current(self, episode_id: str) -> RecordingSession:
        session = self.session
        if session is None:
            raise ValueError("no episode is recording")
        if episode_id and episode_id != session.episode_id:
            raise ValueError(f"episode {episode_id!r} is not recording")
        return session

    def _await_tail(self, session: RecordingSession, cutoff_ns: int) -> tuple[float, list[str]]:
        """Wait until every topic delivered a message published after ``cutoff_ns``, or the
        latency it has shown passed since the stop (:meth:`_tail_wait_s`) and it was quiet
        ``settle_s`` (at most ``stop_timeout_s``); returns the seconds waited and the topics
        still behind."""
        begin = time.monotonic()
        p99_s = {t: session.watch.episode_p99_ms(t) / 1e3 for t in self.qos}
        while True:
            now = time.monotonic()
            # A quiet topic may still have its backlog in flight: its messages so far took up
            # to its latency to come, so silence means it is done only once that has passed
            # since the stop. A control topic whose last message was published a second
            # before the stop is stalled (a publisher's whole process can stall), not quiet.
            behind = [t for t in self.qos if (last := self._last_stamp.get(t, 0)) <= cutoff_ns
                      and (now - self._last_rx.get(t, -1e9) < self.settle_s
                           or now - begin < self._tail_wait_s(t, p99_s[t])
                           or (t in self.control and 0 < last < cutoff_ns - STALLED_NS))]
            if not behind or now - begin >= self.stop_timeout_s:
                return now - begin, behind
            time.sleep(0.01)

    def _tail_wait_s(self, topic: str, p99_s: float) -> float:
        """How long after the stop a quiet topic may still deliver: the larger of its episode
        latency p99 and its last message's, times TAIL_FACTOR plus TAIL_MARGIN_S; 0 where that
        is within ``settle_s`` (its quiet ``settle_s`` covers it)."""
        wait = TAIL_FACTOR * max(p99_s, self._lag_s.get(topic, 0.0)) + TAIL_MARGIN_S
        return wait if wait > self.settle_s else 0.0

    def _take(self, session: RecordingSession) -> bool:
        with self._lock:
            if self.session is not session:
                return False
            session.count_stamps()  # before the late accounting takes over the estimates
            stop_ns = session.cutoff_ns if session.cutoff_ns is not None else NEVER
            with self._late_lock:  # from now on, its messages count as late
                self._closed_tails = TailRecount(session.start_ns, stop_ns, session.stamp_tails())
                self._closed = ClosedSpan(
                    session.episode_id, session.path, session.start_ns,
                    session.cutoff_ns if session.cutoff_ns is not None else NEVER,
                    estimates=dict(session.tail_estimates),
                    surplus={t: v.reported_surplus for t, v in session.stats.topics.items()
                             if v.reported_surplus})
            self.session = None
            return True

    def _stop(self, request: StopEpisode.Request, response: StopEpisode.Response):
        cutoff = self.get_clock().now().nanoseconds
        try:
            session = self._current(request.episode_id)
        except ValueError as exc:
            self.diagnostics.reject(f"stop_episode: {exc}")
            response.success, response.message = False, str(exc)
            return response
        session.end_at(cutoff)
        waited, behind = self._await_tail(session, cutoff)
        for topic in behind:  # the recorder is behind the robot: say what is cut off
            session.cut_tail(topic)
        if not self._take(session):
            response.success, response.message = False, "the episode ended on its own"
            return response
        return self._close(session, response, waited)

    def _close(self, session: RecordingSession, response=None, waited: float = 0.0):
        try:
            path = session.stop()
        except EpisodeError as exc:
            self._remember(session, str(exc))
            self._announce(session, EpisodeEvent.EVENT_DISCARDED, str(session.path))
            self.get_logger().error(f"{exc} ({session.stats.offered} messages offered)")
            if response is not None:
                response.success, response.message = False, str(exc)
            return response
        self._remember(session, "saved incomplete" if session.failed else "saved")
        with self._late_lock:
            if self._closed is not None and self._closed.episode_id == session.episode_id:
                self._closed.path, self._closed.saved = Path(path), True
        self._announce(session, EpisodeEvent.EVENT_SAVED, str(path))
        s = session.stats
        lost = {t: v.missing for t, v in sorted(s.topics.items()) if v.missing}
        self.get_logger().info(
            f"saved episode {session.episode_id}: {session.length} samples, {s.written} "
            f"messages ({s.bytes_written / 1e6:.1f} MB), lost {lost or 'none'}, tail wait "
            f"{waited:.2f} s" + (f", write error: {session.failed}" if session.failed else "")
        )
        if response is not None:
            response.success, response.message = True, str(path)
            response.length = session.length
        return response

    def _discard(self, request: DiscardEpisode.Request, response: DiscardEpisode.Response):
        try:
            session = self._current(request.episode_id)
        except ValueError as exc:
            self.diagnostics.reject(f"discard_episode: {exc}")
            response.success, response.message = False, str(exc)
            return response
        if self._take(session):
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

    def close(self) -> None:
        """On shutdown, a recording in progress is saved, not lost."""
        session, self.session = self.session, None
        if session is not None:
            try:
                session.stop()
            except EpisodeError as exc:
                self.get_logger().error(str(exc))
        self._topics_executor.shutdown(timeout_sec=1.0)
        # a thread still in rcl_wait at exit aborts ("terminate called without an active ...")
        self._topics_thread.join(timeout=5.0)
        self.topics_node.destroy_node()


def main() -> None:
    # Two threads for services and the diagnostics timer (a stop waits without silencing
    # diagnostics); the topics have their own executor thread, the writer its own.
    run(Recorder, threads=2)


if __name__ == "__main__":
    main()
