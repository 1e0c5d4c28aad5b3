"""Lost messages counted from ``header.stamp`` on topics with a steady rate.

A publisher's sequence numbers show what its middleware lost; frames that the publisher's own
writer drops before they get a number leave no gap in them. A camera driver, a joint-state
publisher or a teleop leader stamps its messages at a steady rate, though, so the stamps of
what arrived show where messages are missing: between consecutive stamps, and between the
episode's start or stop and its first or last message.

:func:`count_from_stamps` learns the period from the stream (the median step between
consecutive stamps, refined by a least-squares fit of the stamps to their slots), counts the
slots without a message inside the episode's span, and measures the longest stretch lost in
one piece. A stream that is not steady (its stamps do not sit on one grid: a simulator's
clock, several publishers, messages on demand) gives None and its count stays the sequence
numbers'. Pure numpy: the recorder node calls it, the core never imports rclpy.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

import numpy as np

from athena_ros.episodes.watch import missing_in_span

#: Fewer stamps than this tell no rate.
MIN_MESSAGES = 10
#: A stamp is on time when it is within this fraction of a period of its slot on the grid; a
#: steady stream has :data:`MIN_ON_GRID` of its stamps so.
ON_GRID = 0.25
MIN_ON_GRID = 0.8
#: Slots the stamps in the fit must span before it learns the period from them (a shorter
#: span keeps the median step's).
FIT_SLOTS = 16
#: Header stamps further than this from the DDS source timestamps are on another clock (a
#: simulator's time): the episode's span cannot be placed among them.
MAX_CLOCK_OFFSET_NS = 1_000_000_000


#: Which count ``athena.lost.<topic>`` is: ``exact`` (sequence numbers, the recorder's own
#: drops, the middleware's reports) or ``stamps`` (slots of a steady stream's header stamps
#: without a message: frames a publisher's writer dropped before numbering them, or a tail
#: that never arrived); the larger of the two is the count. Where the stamps were counted, both
#: counts are kept: ``athena.lost_exact.<topic>`` and ``athena.lost_stamps.<topic>``.
KEY_METHOD_PREFIX = "athena.lost_method."
KEY_EXACT_PREFIX = "athena.lost_exact."
KEY_STAMPS_PREFIX = "athena.lost_stamps."
#: Seconds of a camera's frames lost in one stretch (the longest), from its stamps; more than
#: ``max_camera_gap_s`` flags the episode.
KEY_GAP_PREFIX = "athena.max_gap_s."
#: Messages of a topic published before the stop that had not arrived when the stop ended
#: its wait (counted from the stamps' cadence, in ``athena.lost.``).
KEY_TAIL_PREFIX = "athena.lost_tail."

@dataclass(frozen=True)
class StampCount:
    """What the stamps of one topic in one episode say."""

    period_ns: float  # the stream's period, learned from it
    lost: int  # slots inside the span without a message (never received)
    max_gap_s: float  # the longest stretch lost in one piece (missing slots x period)
    tail_lost: int  # of ``lost``, those after the last message (none arrived after it)
    last_ns: int = 0  # the last stamp in the span


@functools.lru_cache(maxsize=256)
def has_header(msgtype: str) -> bool:
    """Whether messages of ``msgtype`` start with a std_msgs/Header (known types only)."""
    from athena_ros.episodes.writer import TYPESTORE

    try:
        fields = TYPESTORE.fielddefs[msgtype][1]
    except KeyError:
        return False
    return bool(fields) and fields[0][1][1] == "std_msgs/msg/Header"


def header_stamp_ns(cdr: bytes | memoryview) -> int:
    """``header.stamp`` (ns) of a CDR message that starts with a std_msgs/Header; 0 if the
    bytes are too short."""
    if len(cdr) < 12:
        return 0
    fmt = "<iI" if cdr[1] == 1 else ">iI"  # CDR_LE / CDR_BE encapsulation
    sec, nanosec = struct.unpack_from(fmt, cdr, 4)
    return sec * 1_000_000_000 + nanosec


def same_clock(offsets_ns: list[int]) -> bool:
    """Whether header stamps and publication times (their differences ``offsets_ns``) run on
    one clock: only then can the span's start and stop be placed among the stamps."""
    return bool(offsets_ns) and abs(float(np.median(offsets_ns))) < MAX_CLOCK_OFFSET_NS


def membership_ns(publish_ns: int, header_ns: int) -> int:
    """When a message belongs in time, which decides its episode: its publication (the DDS
    source timestamp), or its header stamp where that is earlier on the same clock (a frame
    captured before the stop belongs to the episode even when writing 900 KiB took its
    publisher past the stop; and the stamps' count then judges the same span)."""
    if header_ns and abs(publish_ns - header_ns) < MAX_CLOCK_OFFSET_NS:
        return min(publish_ns, header_ns)
    return publish_ns


def _period(steps: np.ndarray) -> float:
    """The smallest period the steps are multiples of: a lossy stream's median step can be
    two periods, so a median over steps well below it replaces it while those are common."""
    period = float(np.median(steps))
    for _ in range(3):
        short = steps[steps < 0.75 * period]
        if len(short) < 0.2 * len(steps):
            break
        period = float(np.median(short))
    return period


def fit_grid(stamps: np.ndarray) -> tuple[float, float, np.ndarray] | None:
    """(origin, period, slot of each stamp) of sorted unique ``stamps`` on one steady grid, or
    None when they are too few or not steady.

    Slots come from the grid, never from rounding each step (a publisher that is late and then
    catches up in a burst would shift every later slot by one): each stamp takes the slot
    nearest to it on the grid fitted so far, and the stamps on time (within ``ON_GRID`` of a
    period of their slot) refine the fit by least squares as they come (its period once they
    span :data:`FIT_SLOTS` slots), so the grid is only ever extrapolated to the next stamp.
    A late stamp can take its successor's slot; counts are taken between the first and the
    last stamp, where such collisions cancel."""
    n = len(stamps)
    if n < MIN_MESSAGES:
        return None
    t = (stamps - stamps[0]).astype(np.float64)
    period = _period(np.diff(t)[:MIN_MESSAGES * 10])
    if not period > 0:
        return None
    origin = 0.0
    k = np.zeros(n, dtype=np.int64)
    sk = skk = st = skt = 0.0
    m = 0  # stamps in the fit
    for i in range(n):
        slot = round((t[i] - origin) / period)
        k[i] = slot
        if abs(t[i] - origin - slot * period) < ON_GRID * period:
            m += 1
            sk, skk, st, skt = sk + slot, skk + slot * slot, st + t[i], skt + slot * t[i]
            den = m * skk - sk * sk
            # A slope fitted over a few slots follows their jitter (a few ms late here or
            # there moves it by percents, and the grid drifts off the stream): until the
            # fitted stamps span FIT_SLOTS slots only the origin moves, on the median's period.
            if slot - k[0] >= FIT_SLOTS and den > 0 and (
                    period_new := (m * skt - sk * st) / den) > 0:
                period, origin = period_new, (st - period_new * sk) / m
            else:
                origin = (st - period * sk) / m
    if m < MIN_ON_GRID * n or k[-1] <= k[0]:
        return None
    # The least-squares origin is the stamps' mean delay behind their slots; a publisher's
    # delays are skewed (late, seldom early), so place each slot at the median stamp instead:
    # whether a slot without a message fell before the stop is judged by when its message
    # would most likely have been stamped.
    residual = t - origin - k * period
    origin += float(np.median(residual[np.abs(residual) < ON_GRID * period]))
    return float(origin + stamps[0]), float(period), k


def count_from_stamps(stamps: list[int] | np.ndarray, start_ns: int, stop_ns: int,
                      before_ns: int = 0, after_ns: int = 0,
                      start_bound: int | None = None) -> StampCount | None:
    """Messages missing from a steady stream within ``[start_ns, stop_ns]``.

    ``stamps``: header stamps of the messages of the episode that arrived (dropped by the
    recorder or not); ``before_ns`` / ``after_ns``: the stamps of the stream's last message
    before the span and first after it (0: none arrived), which place the losses across the
    span's ends. Without a message before, the slots from the start to the first stamp count,
    at most ``start_bound`` (the publisher's own count of what it sent before: a publisher
    that started during the episode lost nothing before its first message). Without a message
    after, the slots from the last stamp to a period before the stop count (the publisher
    stopped at the stop request, or what it sent before it never came). None when the stream
    is not steady."""
    t = np.unique(np.asarray(stamps, dtype=np.int64))
    grid = fit_grid(t)
    if grid is None:
        return None
    origin, period, k = grid
    lost = int(k[-1] - k[0] + 1 - len(t))  # the slots between the first and last stamp
    longest = int((np.diff(k) - 1).max(initial=0))
    # The first message: what was missing before it, within the span.
    if before_ns and before_ns < t[0]:
        missing = int(k[0] - round((before_ns - origin) / period)) - 1
        inside = missing_in_span(missing, before_ns, int(t[0]), start_ns, stop_ns)
    else:
        inside = max(0, int(k[0] - np.ceil((start_ns - origin) / period)))
        if start_bound is not None:
            inside = min(inside, max(0, start_bound))
    lost += inside
    longest = max(longest, inside)
    # The last message: what was missing after it, within the span.
    if after_ns and after_ns > t[-1]:
        missing = int(round((after_ns - origin) / period) - k[-1]) - 1
        tail = missing_in_span(missing, int(t[-1]), after_ns, start_ns, stop_ns)
        if missing < 0 and len(k) > 1 and k[-2] < k[-1] - 1:
            # The last stamp shares its successor's slot, the one before it empty: it was
            # late for that one (its successor, outside the span, cannot cancel the collision)
            lost -= 1
    else:  # the slot due within a period of the stop is not counted: a publisher that ends
        # its episode (a policy runner done with its steps, a leader stopped by the operator)
        # and then asks for the stop never sent it
        tail = max(0, int(np.floor((stop_ns - origin) / period) - 1 - k[-1]))
    lost += tail
    longest = max(longest, tail)
    return StampCount(period_ns=period, lost=max(0, lost), max_gap_s=longest * period / 1e9,
                      tail_lost=tail, last_ns=int(t[-1]))


def _count_topic(st, start_ns: int, stop_ns: int | None) -> StampCount | None:
    """The stamp count of one topic's :class:`~athena_ros.episodes.recording_stats.TopicStats`
    (None: no stamps on our clock, or not steady); ``stop_ns`` None: up to its last stamp."""
    if not st.stamps or not same_clock(st.offsets):
        return None
    stamps = list(st.stamps)  # appended to by the taking thread meanwhile
    stop = stop_ns if stop_ns is not None else max(stamps)
    # No message before the span: the publisher's first number bounds what it sent before.
    bound = None if st.before_ns else max(0, st.first_seq - 1)
    return count_from_stamps(stamps, start_ns, stop, st.before_ns,
                             st.after_ns if stop_ns is not None else 0, bound)


def apply_stamp_counts(topics: dict, start_ns: int, stop_ns: int | None
                       ) -> dict[str, StampCount]:
    """Set each topic's ``stamp_lost`` and ``max_gap_s`` from its stamps at the stop; returns
    the counts of the topics with messages missing after their last one (a tail that had not
    arrived)."""
    tails = {}
    for topic, st in topics.items():
        count = _count_topic(st, start_ns, stop_ns)
        if count is None:
            continue
        st.stamp_lost, st.max_gap_s = count.lost, count.max_gap_s
        if count.tail_lost:
            tails[topic] = count
    return tails


def recount_tail(last_ns: int, late_ns: list[int], after_ns: int, period_ns: float,
                 start_ns: int, stop_ns: int) -> int:
    """A tail counted at the save (slots after the stamp ``last_ns`` up to the stop), counted
    again once the stream's first message after the stop (``after_ns``) has come: the late
    messages of the span (``late_ns``, not in the bag: lost) and the slots still empty between
    them, placed by their neighbours."""
    inside = sorted(t for t in late_ns if last_ns < t <= stop_ns)
    chain = [last_ns, *inside, after_ns]
    lost = len(inside)
    for a, b in zip(chain, chain[1:], strict=False):
        lost += missing_in_span(int(round((b - a) / period_ns)) - 1, a, b, start_ns, stop_ns)
    return lost


def gaps_so_far(topics: dict, watched: set[str], limit_s: float
                ) -> dict[str, float]:
    """Topics of ``watched`` that lost more than ``limit_s`` seconds in one stretch so far:
    topic -> that stretch's seconds. Run every second during the episode, so vectorized: the
    longest step between consecutive stamps (from the last one before the start), less one
    period; the stop's full count (:func:`count_from_stamps`) is exact."""
    out = {}
    for topic in sorted(watched & set(topics)):
        st = topics[topic]
        if len(st.stamps) < MIN_MESSAGES or not same_clock(st.offsets):
            continue
        t = np.unique(np.asarray([*([st.before_ns] if st.before_ns else []), *st.stamps],
                                 dtype=np.int64))
        steps = np.diff(t).astype(np.float64)
        period = _period(steps)
        if not period > 0:
            continue
        gap_s = (np.rint(steps.max() / period) - 1) * period / 1e9
        if gap_s > limit_s:
            out[topic] = round(float(gap_s), 3)
    return out


class TailRecount:
    """The tails counted from the stamps at the save (``tails``: topic -> (last stamp, period,
    count), :meth:`~athena_ros.episodes.recording.RecordingSession.stamp_tails`), counted
    again from what comes after it: a tail can be on its way still, late, when the stop ends
    its wait, and a message due at the stop may have been stamped after it (its publisher
    late) or before. ``observe`` every message taken after the save; :meth:`due` gives the
    corrections, once per topic, when its stream's first message after the stop has come."""

    def __init__(self, start_ns: int, stop_ns: int, tails: dict[str, tuple[int, float, int]]
                 ) -> None:
        self.start_ns, self.stop_ns = start_ns, stop_ns
        self.tails = dict(tails)
        self.late: dict[str, list[int]] = {}
        self.after: dict[str, int] = {}

    def observe(self, topic: str, header_ns: int, when_ns: int) -> None:
        if topic not in self.tails or not header_ns or topic in self.after:
            return
        if when_ns > self.stop_ns:
            self.after[topic] = header_ns
        elif when_ns >= self.start_ns:
            self.late.setdefault(topic, []).append(header_ns)

    def due(self) -> dict[str, int]:
        """Per topic, the recount less the count at the save (for its ``athena.lost_stamps.``
        and ``athena.lost_tail.``)."""
        out = {}
        for topic in [t for t in self.tails if t in self.after]:
            last, period, counted = self.tails.pop(topic)
            recount = recount_tail(last, self.late.pop(topic, []), self.after[topic], period,
                                   self.start_ns, self.stop_ns)
            if recount != counted:
                out[topic] = recount - counted
        return out


def add_stamp_corrections(custom: dict[str, str], corrections: dict[str, int]
                          ) -> dict[str, str]:
    """``custom_data`` of a saved episode with its stamps' tail counts corrected
    (:meth:`TailRecount.due`); the larger count stays the topic's ``athena.lost.``."""
    for topic, n in corrections.items():
        stamps_key, exact_key = "athena.lost_stamps." + topic, "athena.lost_exact." + topic
        tail_key = "athena.lost_tail." + topic
        stamps = max(0, int(custom.get(stamps_key, "0")) + n)
        exact = int(custom.get(exact_key, "0"))
        custom[stamps_key], custom["athena.lost." + topic] = str(stamps), str(max(exact, stamps))
        custom[tail_key] = str(max(0, int(custom.get(tail_key, "0")) + n))
        custom["athena.lost_method." + topic] = "stamps" if stamps > exact else "exact"
    return custom


def stamp_facts(topic: str, stats, camera: bool, tail: StampCount | None) -> dict[str, str]:
    """The ``custom_data`` entries of one topic's count
    (:class:`~athena_ros.episodes.recording_stats.TopicStats`): its method and, where the
    stamps were counted, both counts, a camera's longest stretch lost and the tail."""
    facts = {KEY_METHOD_PREFIX + topic: stats.method}
    if stats.stamp_lost is not None:
        facts[KEY_EXACT_PREFIX + topic] = str(stats.exact_missing)
        facts[KEY_STAMPS_PREFIX + topic] = str(stats.dropped + stats.stamp_lost)
        if camera:
            facts[KEY_GAP_PREFIX + topic] = f"{stats.max_gap_s:.3f}"
    if tail is not None:
        facts[KEY_TAIL_PREFIX + topic] = str(tail.tail_lost)
    return facts
