"""Live recording of one episode: a byte-bounded queue, a writer thread, crash-safe chunks.

The recorder node hands every serialized message to :meth:`RecordingSession.offer` from its
subscription callbacks; offering never blocks on disk I/O. Control topics (joint states,
``/action``: small, the training signal) are always queued; other topics (cameras) are
dropped and counted when the queued bytes exceed ``max_queue_mb``. One writer thread drains
the queue into the episode bag (:class:`~athena_ros.episodes.writer.EpisodeWriter`, the mcap
library's writer) and ends the open MCAP chunk every ``flush_s``, so after a crash every
message older than that is in a complete chunk on disk. A ``.recording`` marker holds the
episode facts until the bag is closed.

A write error (a full disk) ends the episode: the writer stops, the file is repaired in place
(:func:`~athena_ros.episodes.mcap_repair.repair`: keep every complete chunk) and saved with
``athena.incomplete``. :func:`~athena_ros.episodes.recovery.recover_interrupted` does the
same at start-up for episodes a crash left behind (a marker); a recovery that fails (still no
space) leaves the marker and is retried later with the same result; an episode with nothing
usable moves to ``<dataset>/.incomplete/``, which no catalog lists.

Loss accounting: ``lose(topic, n)`` counts messages a publisher sent that never arrived
(sequence gaps, :class:`~athena_ros.episodes.watch.SequenceTracker`). The bag's
``custom_data`` (:mod:`~athena_ros.episodes.recording_facts`) holds per topic everything
lost or dropped (``athena.lost.<topic>``) and the latency percentiles
(``athena.latency_ms.<topic>``), losses and late control topics (``athena.warnings``) and the
span (``athena.start_ns`` / ``athena.stop_ns``). A message belongs to the episode when it was
published (DDS source timestamp, else its reception time) within that span, however late it
arrives.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import episode_dir
from athena_ros.episodes.mcap_repair import RepairError
from athena_ros.episodes.recording_facts import (  # noqa: F401 - the keys, re-exported
    KEY_LOST_PREFIX,
    KEY_REPORTED_PREFIX,
    KEY_SILENT_PREFIX,
    KEY_START_NS,
    KEY_STOP_NS,
    KEY_TAIL_CUT_PREFIX,
    SILENT_MIN_S,
    SILENT_PERIODS,
    loss_facts,
    lost_key,
    silent_before_stop,
)
from athena_ros.episodes.recording_repair import (  # noqa: F401 - recovery imports them here
    KEY_INCOMPLETE,
    KEY_RECOVERED_FROM,
    MARKER,
)
from athena_ros.episodes.recording_repair import finish_repaired as _finish_repaired
from athena_ros.episodes.recording_repair import write_marker as _write_marker
from athena_ros.episodes.recording_stamps import (  # noqa: F401 - the keys, re-exported
    KEY_EXACT_PREFIX,
    KEY_GAP_PREFIX,
    KEY_METHOD_PREFIX,
    KEY_STAMPS_PREFIX,
    KEY_TAIL_PREFIX,
    StampCount,
    apply_stamp_counts,
    gaps_so_far,
    membership_ns,
)
from athena_ros.episodes.recording_stats import OFFSETS_KEPT, RecordingStats
from athena_ros.episodes.topics import reliable_qos, sensor_data_qos
from athena_ros.episodes.watch import KEY_WARNINGS, LatencyWatch, warnings_text
from athena_ros.episodes.writer import EpisodeWriter

log = logging.getLogger(__name__)

INCOMPLETE_DIR = ".incomplete"
KEY_WRITE_ERROR = "athena.write_error"
QOS_PRESETS = {"reliable": reliable_qos, "sensor_data": sensor_data_qos}


@dataclass
class RecordingSession:
    """Record one episode: ``start()``, ``offer()`` from any thread, ``end_at()``, then
    ``stop()`` or ``discard()``. ``qos`` maps topic -> QoS preset name (:data:`QOS_PRESETS`);
    ``control`` topics are never dropped for lack of queue space, and warned about (``watch``)
    when their latency p99 passes ``latency_warn_ms``."""

    bag_root: Path
    dataset: str
    episode_id: str
    kind: str
    task: str
    qos: dict[str, str] = field(default_factory=dict)
    control: frozenset[str] = frozenset()
    max_queue_mb: float = 512.0
    flush_s: float = 0.2
    start_ns: int = 0  # messages published before this are not part of the episode
    latency_warn_ms: float = 50.0
    max_camera_gap_s: float = 0.5  # a camera that lost more in one stretch flags the episode
    stats: RecordingStats = field(default_factory=RecordingStats)
    # per topic the header stamp of the last message seen before the start (stamp count)
    stamps_before: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.path = episode_dir(self.bag_root, self.dataset, self.episode_id)
        self._writer = EpisodeWriter(
            self.bag_root, self.dataset, self.episode_id, kind=self.kind, task=self.task
        )
        self._queue: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.cutoff_ns: int | None = None
        self.failed: str | None = None  # the write error that ended the episode
        self.watch = LatencyWatch(self.control, self.latency_warn_ms)
        self.tail_estimates: dict[str, int] = {}  # topic -> lost estimated by cut_tail
        self.images: set[str] = set()  # camera topics (their gaps are watched)
        self.tails: dict[str, StampCount] = {}  # topics missing messages after their last one
        self.stamps_counted = False
        self.gaps_seen: dict[str, float] = {}  # camera -> longest stretch lost, once past the limit
        for topic, stamp in self.stamps_before.items():
            self.stats.topic(topic).before_ns = stamp

    @property
    def length(self) -> int:
        """Samples (``/action`` messages) written so far."""
        return self._writer.length

    def start(self) -> None:
        """Create the bag and the marker, and start the writer thread."""
        if self.path.exists():
            raise EpisodeError(f"episode {self.path} already exists")
        self._writer.open()
        try:
            _write_marker(self.path, self.dataset, self.episode_id, self.kind, self.task)
        except OSError as exc:
            self._writer.abort()
            raise EpisodeError(f"cannot create episode {self.path}: {exc}") from exc
        self._thread = threading.Thread(
            target=self._drain, name=f"writer-{self.episode_id}", daemon=True
        )
        self._thread.start()

    def offer(
        self, topic: str, msgtype: str, data: bytes, stamp_ns: int, publish_ns: int = 0,
        sequence: int = 0, header_ns: int = 0,
    ) -> bool:
        """Queue one serialized message received at ``stamp_ns``, published at ``publish_ns``
        (0: unknown, the reception time stands for it), with ``header_ns`` its header stamp (0:
        none; counted by :mod:`~athena_ros.episodes.recording_stamps`, and the message's time
        where earlier on the same clock: ``membership_ns``); False if it is not
        recorded (published before the start or after the stop time: not counted; queue full
        or writing failed: counted dropped)."""
        when = membership_ns(publish_ns or stamp_ns, header_ns)
        if not self.in_span(when):
            if header_ns:  # a neighbour of the span: places the losses across its ends
                st = self.stats.topic(topic)
                if when < self.start_ns:
                    st.before_ns = max(st.before_ns, header_ns)
                elif not st.after_ns or header_ns < st.after_ns:
                    st.after_ns = header_ns
            return False
        if publish_ns:  # publication to the middleware's reception: the transport's latency
            self.watch.add(topic, stamp_ns - publish_ns)
        self.stats.offered += 1
        st = self.stats.topic(topic)
        st.received += 1
        st.first_ns, st.first_seq = (st.first_ns, st.first_seq) if st.first_ns else (when, sequence)
        st.last_ns, st.last_seq = when, sequence
        if header_ns:
            st.stamps.append(header_ns)
            if len(st.offsets) < OFFSETS_KEPT:
                st.offsets.append(when - header_ns)
            if "Image" in msgtype:
                self.images.add(topic)
        size = len(data)
        with self._cond:
            full = self._queued_bytes + size > self.max_queue_mb * 1e6 and topic not in self.control
            if full or self.failed or self._stopping:
                self.stats.dropped += 1
                self.stats.topic(topic).dropped += 1
                return False
            self._queue.append((topic, msgtype, data, stamp_ns, publish_ns, sequence))
            self._queued_bytes += size
            self._cond.notify()
        return True

    def in_span(self, publish_ns: int) -> bool:
        """Whether a message published at ``publish_ns`` belongs to the episode."""
        return self.start_ns <= publish_ns and (self.cutoff_ns is None
                                                or publish_ns <= self.cutoff_ns)

    def lose(self, topic: str, count: int) -> None:
        """Count ``count`` messages of ``topic`` that were published but never received."""
        self.stats.topic(topic).lost += count

    def report_lost(self, topic: str, count: int, now_ns: int) -> None:
        """The middleware lost ``count`` messages of ``topic`` (reported at ``now_ns``, before
        the stop): the topic's loss is at least what it reported."""
        if self.cutoff_ns is None or now_ns <= self.cutoff_ns:
            self.stats.topic(topic).reported_lost += count

    def end_at(self, cutoff_ns: int) -> None:
        """The episode ends at ``cutoff_ns``: messages received later are not part of it."""
        self.cutoff_ns = cutoff_ns

    def silent_topics(self) -> dict[str, float]:
        """Per topic (configured, or seen), the seconds before the stop without a message
        published in them, where longer than ``SILENT_PERIODS`` of its own periods and
        ``SILENT_MIN_S``; a topic whose tail was cut is behind, not silent."""
        return silent_before_stop(self.stats.topics, self.qos, self.tail_estimates,
                                  self.start_ns, self.cutoff_ns)

    def cut_tail(self, topic: str) -> int:
        """The stop could not wait for ``topic`` to catch up with the stop time: count the
        messages it would have sent since its last one (at its rate so far) as lost, and mark
        the episode. Returns that estimate."""
        st = self.stats.topic(topic)
        behind_s = max(0.0, (self.cutoff_ns - st.last_ns) / 1e9) if st.last_ns else 0.0
        estimate = round(behind_s * st.rate_hz())
        st.lost += estimate
        self.tail_estimates[topic] = estimate
        self._writer.set_fact(KEY_TAIL_CUT_PREFIX + topic, f"{behind_s:.3f}")
        log.warning("episode %s: %s was %.2f s behind at the stop (about %d messages lost)",
                    self.episode_id, topic, behind_s, estimate)
        return estimate

    def camera_gaps(self) -> dict[str, float]:
        """Cameras that lost more than ``max_camera_gap_s`` in one stretch so far (their
        stamps): topic -> seconds."""
        return gaps_so_far(self.stats.topics, self.images, self.max_camera_gap_s)

    def count_stamps(self) -> None:
        """At the stop: each steady topic's count from its stamps (the larger count wins). A
        tail the stop could not wait for is counted by its stamps' cadence, not estimated from
        the topic's rate (:meth:`cut_tail`): the estimate is withdrawn, and what arrives after
        the save still corrects the sequence numbers' count."""
        self.stamps_counted = True
        self.tails = apply_stamp_counts(self.stats.topics, self.start_ns, self.cutoff_ns)
        for topic in [t for t in self.tail_estimates
                      if self.stats.topic(t).stamp_lost is not None]:
            self.stats.topic(topic).lost -= self.tail_estimates.pop(topic)
        for topic, count in sorted(self.tails.items()):
            log.warning("episode %s: %d message(s) of %s published before the stop had not "
                        "arrived (counted lost from its stamps)", self.episode_id,
                        count.tail_lost, topic)

    def stamp_tails(self) -> dict[str, tuple[int, float, int]]:
        """Per topic whose tail was counted from its stamps: (its last stamp, its period, the
        count), for recounting once its stream's first message after the stop arrives."""
        return {t: (c.last_ns, c.period_ns, c.tail_lost) for t, c in self.tails.items()}

    @property
    def queued_bytes(self) -> int:
        return self._queued_bytes

    def stop(self) -> Path:
        """Write what is queued, close the bag (facts and losses into ``custom_data``), return
        its path. After a write error the bag is repaired and saved as incomplete.

        Raises :class:`EpisodeError` if not one ``/action`` message arrived (bag removed), or
        if the bag could not be finished (it stays, marked, for :func:`recover_interrupted`).
        """
        self._finish_thread()
        if not self.stamps_counted:
            self.count_stamps()
        for key, value in loss_facts(self.stats.topics, self.images, self.tails).items():
            self._writer.set_fact(key, value)
        for topic, quiet_s in self.silent_topics().items():
            self._writer.set_fact(KEY_SILENT_PREFIX + topic, f"{quiet_s:.3f}")
            log.warning("episode %s: nothing of %s published in the last %.2f s before the stop "
                        "reached the recorder; its lost count is a floor", self.episode_id,
                        topic, quiet_s)
        for key, value in self.summary_facts().items():
            self._writer.set_fact(key, value)
        if self.failed is None:
            try:
                path = self._writer.close()
            except OSError as exc:
                self.failed = f"closing the bag: {exc}"
                self.stats.last_error = self.failed
            else:
                (self.path / MARKER).unlink(missing_ok=True)
                return path
        self._writer.abandon()
        self._writer.set_fact(KEY_WRITE_ERROR, self.failed)
        try:
            return _finish_repaired(self.path, self._writer.facts(), "write_error")
        except (OSError, RepairError) as exc:
            raise EpisodeError(
                f"episode {self.episode_id} hit a write error ({self.failed}) and could not be "
                f"finished ({exc}); it is kept at {self.path} and recovered at the next start"
            ) from exc

    def summary_facts(self) -> dict[str, str]:
        """The span, the latency percentiles and, when any, the warnings (losses; control
        topics whose episode latency p99 passed ``latency_warn_ms``) for ``custom_data``."""
        facts = {KEY_START_NS: str(self.start_ns), **self.watch.percentiles()}
        if self.cutoff_ns is not None:
            facts[KEY_STOP_NS] = str(self.cutoff_ns)
        late = {t: p for t in sorted(self.control)
                if (p := self.watch.episode_p99_ms(t)) > self.latency_warn_ms}
        text = warnings_text({t: v.missing for t, v in self.stats.topics.items()}, late,
                             self.latency_warn_ms, self.silent_topics())
        gaps = [f"{t}: {v.max_gap_s:.2f} s lost in one stretch > max_camera_gap_s "
                f"{self.max_camera_gap_s:g} s" for t, v in sorted(self.stats.topics.items())
                if t in self.images and v.max_gap_s > self.max_camera_gap_s]
        tails = [f"{t}: {c.tail_lost} published before the stop had not arrived"
                 for t, c in sorted(self.tails.items())]
        text = "; ".join(filter(None, [text, *gaps, *tails]))
        if text:
            facts[KEY_WARNINGS] = text
        return facts

    def discard(self) -> None:
        """Stop and delete the episode."""
        self._finish_thread()
        self._writer.abort()

    def _finish_thread(self) -> None:
        if self._thread is None:
            raise EpisodeError(f"episode {self.episode_id} is not recording")
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join()
        self._thread = None

    def _drain(self) -> None:
        last_flush = time.monotonic()
        while True:
            with self._cond:
                if not self._queue and not self._stopping:
                    self._cond.wait(self.flush_s)
                batch, self._queue = self._queue, collections.deque()
                self._queued_bytes = 0
                stopping = self._stopping
            for i, item in enumerate(batch):
                if not self._write(item):
                    for topic, *_ in list(batch)[i:]:
                        self.stats.dropped += 1
                        self.stats.topic(topic).dropped += 1
                    break
            if self.failed is None and (stopping or time.monotonic() - last_flush >= self.flush_s):
                try:
                    self._writer.flush()
                except OSError as exc:
                    self._fail(f"flush: {exc}")
                last_flush = time.monotonic()
            if stopping and not self._queue:
                return

    def _write(self, item: tuple) -> bool:
        topic, msgtype, data, stamp_ns, publish_ns, sequence = item
        if self.failed is not None:
            return False
        try:
            preset = QOS_PRESETS[self.qos.get(topic, "reliable")]
            self._writer.write_raw(topic, msgtype, data, stamp_ns, qos=[preset()],
                                   publish_ns=publish_ns, sequence=sequence)
        except OSError as exc:  # the disk: the episode ends here, what is written stays
            self._fail(f"{topic}: {exc}")
            return False
        except Exception as exc:  # a bad message must not kill the episode
            self.stats.write_errors += 1
            self.stats.dropped += 1
            self.stats.topic(topic).dropped += 1
            self.stats.last_error = f"{topic}: {exc}"
            log.error("could not write a %s message of %s: %s", topic, self.episode_id, exc)
            return True
        self.stats.written += 1
        self.stats.bytes_written += len(data)
        self.stats.topic(topic).written += 1
        return True

    def _fail(self, reason: str) -> None:
        self.stats.write_errors += 1
        self.stats.last_error = reason
        self.failed = reason
        log.error("episode %s: write error, recording ends: %s", self.episode_id, reason)
