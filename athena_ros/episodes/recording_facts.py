"""What an episode's bag says at the stop about its losses: the ``custom_data`` keys and values.

Per topic everything lost or dropped (``athena.lost.<topic>``, with the stamps' facts of
:mod:`~athena_ros.episodes.recording_stamps`), the middleware's reports where no gap showed
them, the tails the stop could not wait for and the topics silent before the stop; and the
episode's span. :class:`~athena_ros.episodes.recording.RecordingSession` writes them (and
re-exports the names); pure Python, no rclpy.
"""

from __future__ import annotations

from collections.abc import Container, Iterable

from athena_ros.episodes.recording_stamps import StampCount, stamp_facts
from athena_ros.episodes.recording_stats import TopicStats

KEY_LOST_PREFIX = "athena.lost."
#: Seconds of a topic's messages before the stop time that the recorder never took (it was
#: behind when ``stop_timeout_s`` ran out); their estimated count is in ``athena.lost.``.
KEY_TAIL_CUT_PREFIX = "athena.tail_cut."
#: Messages of a topic that the middleware reported lost where no later message showed the gap
#: (a camera that delivered nothing, or nothing more): ``athena.lost.`` is then this count, an
#: estimate (reports carry no publication time; those of the last frames before the stop come
#: after it).
KEY_REPORTED_PREFIX = "athena.lost_reported."
#: Seconds before the stop in which nothing the topic published reached the recorder, where
#: that is longer than the topic's own pauses (:data:`SILENT_MIN_S`, :data:`SILENT_PERIODS`):
#: what it published then and never delivered leaves no gap to count, so ``athena.lost.`` is a
#: floor. A configured topic that delivered nothing is silent for the whole episode.
KEY_SILENT_PREFIX = "athena.silent_s."
SILENT_MIN_S = 1.0
SILENT_PERIODS = 5
KEY_START_NS = "athena.start_ns"
KEY_STOP_NS = "athena.stop_ns"


def lost_key(topic: str) -> str:
    """``custom_data`` key of the messages of ``topic`` lost in an episode."""
    return KEY_LOST_PREFIX + topic


def silent_before_stop(topics: dict[str, TopicStats], configured: Iterable[str],
                       behind: Container[str], start_ns: int,
                       cutoff_ns: int | None) -> dict[str, float]:
    """Per topic (``configured``, or seen in ``topics``), the seconds before ``cutoff_ns``
    without a message published in them, where longer than ``SILENT_PERIODS`` of its own
    periods and ``SILENT_MIN_S``; a topic ``behind`` (its tail was cut) is not silent."""
    if cutoff_ns is None:
        return {}
    silent = {}
    for topic in sorted(set(configured) | set(topics)):
        st = topics.get(topic)
        if topic in behind:
            continue
        last = st.last_ns if st is not None and st.last_ns else start_ns
        rate = st.rate_hz() if st is not None else 0.0
        quiet_s = (cutoff_ns - last) / 1e9
        if quiet_s > max(SILENT_MIN_S, SILENT_PERIODS / rate if rate else 0.0):
            silent[topic] = quiet_s
    return silent


def loss_facts(topics: dict[str, TopicStats], images: Container[str],
               tails: dict[str, StampCount]) -> dict[str, str]:
    """Per topic, in topic order: its lost count, its stamps' facts (``images``: cameras,
    ``tails``: tails counted from the stamps) and, where the middleware reported more than
    the gaps showed, its reported count."""
    facts = {}
    for topic, stats in sorted(topics.items()):
        facts[lost_key(topic)] = str(stats.missing)
        facts.update(stamp_facts(topic, stats, topic in images, tails.get(topic)))
        if stats.reported_surplus:
            facts[KEY_REPORTED_PREFIX + topic] = str(stats.reported_lost)
    return facts
