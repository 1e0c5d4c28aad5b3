"""Time alignment of an episode's streams to its sample clock, with the checks it needs.

Every stream (one topic's message times, in recording order) is checked first: stamps that go
backwards, repeat, or jump forward by more than a tolerance are refused, naming the stream and
the sample index (:func:`check_stamps`). The clock (the first action topic) is then cut to the
window where every stream has data, so a stream that starts late or ends early never lends
values from the future or the past to the samples outside it, and each stream is matched to
each kept clock time by its nearest message within a tolerance (:func:`align`). The
alignment is generic over any list of streams: joint states, object poses, cameras.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from athena_ros.episodes.errors import EpisodeError

NS = 1_000_000_000


@dataclass(frozen=True)
class Stream:
    """The message times of one topic, in the order they were recorded (ns)."""

    topic: str
    stamps: np.ndarray

    @property
    def period_ns(self) -> int:
        """Median spacing of the messages (0 for fewer than two)."""
        return int(np.median(np.diff(self.stamps))) if len(self.stamps) > 1 else 0


@dataclass(frozen=True)
class Alignment:
    """Which clock samples are kept and, per stream, the message nearest to each of them."""

    keep: np.ndarray  # (T,) bool over the clock's samples
    index: dict[str, np.ndarray]  # topic -> (kept,) message index of the nearest message
    trimmed_ns: tuple[int, int]  # clock time cut at the start and at the end

    @property
    def trimmed(self) -> bool:
        return bool(self.trimmed_ns[0] or self.trimmed_ns[1])


def check_stamps(stream: Stream, where: str, max_gap_ns: int) -> None:
    """Refuse stamps that go backwards, repeat, or jump by more than ``max_gap_ns``."""
    stamps = np.asarray(stream.stamps, dtype=np.int64)
    step = np.diff(stamps)
    if (bad := np.flatnonzero(step <= 0)).size:
        k = int(bad[0]) + 1
        what = (f"goes back {-step[k - 1] / NS:.3f} s" if step[k - 1] < 0
                else f"repeats the stamp of sample {k - 1}")
        raise EpisodeError(
            f"{where}: stream {stream.topic}: the time of sample {k} {what} "
            f"({len(bad)} such samples); timestamps must increase"
        )
    if (big := np.flatnonzero(step > max_gap_ns)).size:
        k = int(big[0]) + 1
        raise EpisodeError(
            f"{where}: stream {stream.topic}: the time jumps {step[k - 1] / NS:.3f} s forward "
            f"at sample {k} (tolerance {max_gap_ns / NS:g} s)"
        )


def nearest(stamps: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Index of the message nearest to each time (the earlier one on a tie)."""
    right = np.clip(np.searchsorted(stamps, times, side="left"), 0, len(stamps) - 1)
    left = np.clip(right - 1, 0, None)
    take_left = np.abs(times - stamps[left]) <= np.abs(stamps[right] - times)
    return np.where(take_left, left, right)


def align(
    clock: Stream,
    streams: Sequence[Stream],
    where: str,
    tolerance_ns: Mapping[str, int] | None = None,
    max_offset_ns: int = 0,
) -> Alignment:
    """Keep the clock samples where every stream has data; match each by nearest stamp.

    A stream covers ``[first - tol, last + tol]``; ``tol`` is ``tolerance_ns[topic]`` or, by
    default, half a period of the slower of the stream and the clock (so an edge sample takes
    a value at most half a step away). A kept sample whose nearest message is farther than
    ``max(tol, max_offset_ns)`` (a gap inside the stream) is refused.
    """
    times = np.asarray(clock.stamps, dtype=np.int64)
    tolerance_ns = tolerance_ns or {}
    tol = {s.topic: int(tolerance_ns.get(s.topic, max(s.period_ns, clock.period_ns) // 2))
           for s in streams}
    lo = max((int(s.stamps[0]) - tol[s.topic] for s in streams), default=int(times[0]))
    hi = min((int(s.stamps[-1]) + tol[s.topic] for s in streams), default=int(times[-1]))
    keep = (times >= lo) & (times <= hi)
    if not keep.any():
        spans = ", ".join(f"{s.topic} {s.stamps[0] / NS:.3f}..{s.stamps[-1] / NS:.3f} s"
                          for s in [clock, *streams])
        raise EpisodeError(f"{where}: no time where every stream has data ({spans})")
    kept = times[keep]
    index: dict[str, np.ndarray] = {}
    for s in streams:
        stamps = np.asarray(s.stamps, dtype=np.int64)
        idx = nearest(stamps, kept)
        limit = max(tol[s.topic], max_offset_ns)
        far = np.flatnonzero(np.abs(stamps[idx] - kept) > limit)
        if far.size:
            k = int(np.flatnonzero(keep)[far[0]])
            raise EpisodeError(
                f"{where}: stream {s.topic} has no message within {limit / NS:.3f} s of "
                f"clock sample {k} ({len(far)} such samples): a gap in the stream"
            )
        index[s.topic] = idx
    return Alignment(keep, index, (int(kept[0] - times[0]), int(times[-1] - kept[-1])))
