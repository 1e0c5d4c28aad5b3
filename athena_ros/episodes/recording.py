"""Live recording of one episode: a bounded queue, a writer thread and a crash journal.

The recorder node hands every serialized message to :meth:`RecordingSession.offer` from its
subscription callbacks; offering never blocks on disk I/O (a full queue drops the message and
counts it). One writer thread drains the queue into the episode bag through
:class:`~athena_ros.episodes.writer.EpisodeWriter` and appends each message to a journal
(``.journal`` in the episode directory), flushed after every message, next to a ``.recording``
marker that holds the episode facts and the topics seen so far.

MCAP only becomes readable when its footer is written at close, so a crash mid-episode would
leave an unreadable bag. :func:`recover_interrupted` finds such episodes (a ``.recording``
marker left behind) and rebuilds each bag from its journal, marked ``athena.incomplete`` in
``custom_data``; with nothing to recover, the directory moves to ``<dataset>/.incomplete/``,
which no catalog lists. A clean close removes marker and journal.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import episode_dir
from athena_ros.episodes.topics import reliable_qos, sensor_data_qos
from athena_ros.episodes.writer import EpisodeWriter

log = logging.getLogger(__name__)

MARKER = ".recording"
JOURNAL = ".journal"
INCOMPLETE_DIR = ".incomplete"
KEY_INCOMPLETE = "athena.incomplete"
KEY_RECOVERED_FROM = "athena.recovered_from"

QOS_PRESETS = {"reliable": reliable_qos, "sensor_data": sensor_data_qos}

# One journal record: connection index, receive time (ns), payload length, then the payload.
_RECORD = struct.Struct("<IqI")
_STOP = object()


@dataclass
class RecordingStats:
    """Counters of one session, read by the node for diagnostics."""

    offered: int = 0
    written: int = 0
    dropped: int = 0
    write_errors: int = 0
    last_error: str = ""


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: str = "reliable"


@dataclass
class RecordingSession:
    """Record one episode: ``start()``, ``offer()`` from any thread, then ``stop()`` or
    ``discard()``. ``qos`` maps topic -> QoS preset name (:data:`QOS_PRESETS`)."""

    bag_root: Path
    dataset: str
    episode_id: str
    kind: str
    task: str
    qos: dict[str, str] = field(default_factory=dict)
    queue_size: int = 2000
    stats: RecordingStats = field(default_factory=RecordingStats)

    def __post_init__(self) -> None:
        self.path = episode_dir(self.bag_root, self.dataset, self.episode_id)
        self._writer = EpisodeWriter(
            self.bag_root, self.dataset, self.episode_id, kind=self.kind, task=self.task
        )
        self._queue: queue.Queue = queue.Queue(maxsize=self.queue_size)
        self._topics: list[_Topic] = []
        self._index: dict[tuple[str, str], int] = {}
        self._thread: threading.Thread | None = None
        self._journal = None

    @property
    def length(self) -> int:
        """Samples (``/action`` messages) written so far."""
        return self._writer.length

    def start(self) -> None:
        """Create the bag, the marker and the journal, and start the writer thread."""
        if self.path.exists():
            raise EpisodeError(f"episode {self.path} already exists")
        self._writer.open()
        self._write_marker()
        self._journal = open(self.path / JOURNAL, "ab", buffering=0)  # noqa: SIM115
        self._thread = threading.Thread(
            target=self._drain, name=f"writer-{self.episode_id}", daemon=True
        )
        self._thread.start()

    def offer(self, topic: str, msgtype: str, data: bytes, stamp_ns: int) -> bool:
        """Queue one serialized message; False (and counted as dropped) if the queue is full."""
        self.stats.offered += 1
        try:
            self._queue.put_nowait((topic, msgtype, bytes(data), int(stamp_ns)))
        except queue.Full:
            self.stats.dropped += 1
            return False
        return True

    def stop(self) -> Path:
        """Write what is queued, close the bag (facts into ``custom_data``) and return its path.

        Raises :class:`EpisodeError` (bag removed) if not one ``/action`` message arrived.
        """
        self._finish_thread()
        path = self._writer.close()
        self._remove_crash_files()
        return path

    def discard(self) -> None:
        """Stop and delete the episode."""
        self._finish_thread()
        self._writer.abort()

    def _finish_thread(self) -> None:
        if self._thread is None:
            raise EpisodeError(f"episode {self.episode_id} is not recording")
        self._queue.put(_STOP)
        self._thread.join()
        self._thread = None
        if self._journal is not None:
            self._journal.close()
            self._journal = None

    def _drain(self) -> None:
        while (item := self._queue.get()) is not _STOP:
            topic, msgtype, data, stamp_ns = item
            try:
                self._journal_append(topic, msgtype, data, stamp_ns)
                preset = QOS_PRESETS[self.qos.get(topic, "reliable")]
                self._writer.write_raw(topic, msgtype, data, stamp_ns, qos=[preset()])
                self.stats.written += 1
            except Exception as exc:  # a bad message must not kill the episode
                self.stats.write_errors += 1
                self.stats.last_error = f"{topic}: {exc}"
                log.error("could not write a %s message of %s: %s", topic, self.episode_id, exc)

    def _journal_append(self, topic: str, msgtype: str, data: bytes, stamp_ns: int) -> None:
        key = (topic, msgtype)
        index = self._index.get(key)
        if index is None:
            index = self._index[key] = len(self._topics)
            self._topics.append(_Topic(topic, msgtype, self.qos.get(topic, "reliable")))
            self._write_marker()
        self._journal.write(_RECORD.pack(index, stamp_ns, len(data)) + data)

    def _write_marker(self) -> None:
        marker = {
            "dataset": self.dataset,
            "episode_id": self.episode_id,
            "kind": self.kind,
            "task": self.task,
            "topics": [t.__dict__ for t in self._topics],
        }
        tmp = self.path / (MARKER + ".tmp")
        tmp.write_text(json.dumps(marker), encoding="utf8")
        os.replace(tmp, self.path / MARKER)

    def _remove_crash_files(self) -> None:
        for name in (MARKER, JOURNAL):
            (self.path / name).unlink(missing_ok=True)


def _journal_records(path: Path) -> Iterator[tuple[int, int, bytes]]:
    """Complete records of a journal; a record cut short by a crash ends the iteration."""
    with open(path, "rb") as journal:
        while header := journal.read(_RECORD.size):
            if len(header) < _RECORD.size:
                return
            index, stamp_ns, size = _RECORD.unpack(header)
            data = journal.read(size)
            if len(data) < size:
                return
            yield index, stamp_ns, data


def recover_interrupted(bag_root: Path | str, dataset: str) -> list[tuple[Path, str]]:
    """Repair episodes of ``dataset`` whose recording was interrupted (a marker is left).

    Returns ``(path, outcome)`` pairs, outcome ``"recovered"`` (bag rebuilt from the journal,
    ``athena.incomplete`` set) or ``"incomplete"`` (nothing usable: moved to
    ``<dataset>/.incomplete/<episode_id>``).
    """
    root = Path(bag_root) / dataset
    if not root.is_dir():
        return []
    outcomes = []
    for marker_path in sorted(root.glob(f"*/{MARKER}")):
        outcomes.append(_recover_one(Path(bag_root), marker_path.parent))
    return outcomes


def _recover_one(bag_root: Path, path: Path) -> tuple[Path, str]:
    marker = json.loads((path / MARKER).read_text(encoding="utf8"))
    topics = [_Topic(**t) for t in marker["topics"]]
    salvage = path.with_name(path.name + ".salvage")
    shutil.rmtree(salvage, ignore_errors=True)
    path.rename(salvage)
    writer = EpisodeWriter(
        bag_root, marker["dataset"], marker["episode_id"], kind=marker["kind"], task=marker["task"]
    )
    writer.set_fact(KEY_INCOMPLETE, "true")
    writer.set_fact(KEY_RECOVERED_FROM, "journal")
    try:
        writer.open()
        journal = salvage / JOURNAL
        records = _journal_records(journal) if journal.exists() else iter(())
        for index, stamp_ns, data in records:
            if index >= len(topics):
                break
            topic = topics[index]
            writer.write_raw(
                topic.name, topic.msgtype, data, stamp_ns, qos=[QOS_PRESETS[topic.qos]()]
            )
        writer.close()
    except EpisodeError as exc:
        shutil.rmtree(path, ignore_errors=True)
        target = path.parent / INCOMPLETE_DIR / path.name
        target.parent.mkdir(exist_ok=True)
        shutil.rmtree(target, ignore_errors=True)
        salvage.rename(target)
        log.warning("episode %s could not be recovered (%s); moved to %s", path.name, exc, target)
        return target, "incomplete"
    shutil.rmtree(salvage)
    log.warning("recovered interrupted episode %s from its journal (marked incomplete)", path)
    return path, "recovered"
