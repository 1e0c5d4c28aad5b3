"""Counters of one recording session: per topic written, dropped, lost; read by the recorder
node for /diagnostics and by the session for the bag's ``custom_data``."""

from __future__ import annotations

from dataclasses import dataclass, field

#: Publication-to-stamp offsets kept per topic to tell whether its stamps are on our clock.
OFFSETS_KEPT = 64


@dataclass
class TopicStats:
    """Per-topic counters of one session."""

    written: int = 0
    dropped: int = 0  # received but not written (queue full, write error)
    lost: int = 0  # never received (publisher sequence gaps), or estimated cut off at stop
    # lost as the middleware reported it (no sequence numbers): the floor of ``lost`` when no
    # later message reveals the gap (a camera that delivers nothing, or nothing more)
    reported_lost: int = 0
    received: int = 0
    first_ns: int = 0  # publication stamps of the first and last message offered
    last_ns: int = 0
    first_seq: int = 0  # their publisher's sequence numbers (0: unknown)
    last_seq: int = 0
    # header stamps of the messages offered (the stamp count, recording_stamps), a sample of
    # their publication times' offsets from them, and the stamps of the stream's neighbours:
    # its last message published before the span and first after it (0: none seen)
    stamps: list[int] = field(default_factory=list)
    offsets: list[int] = field(default_factory=list)
    before_ns: int = 0
    after_ns: int = 0
    # what the stamps said at the stop (None: not a steady stream, or no stamps)
    stamp_lost: int | None = None
    max_gap_s: float = 0.0

    def rate_hz(self) -> float:
        """Messages per second published so far (0 with fewer than two received): what the
        sequence numbers say went out, which a lossy topic's receptions understate, unless
        fewer (several publishers' numbers interleave)."""
        span = (self.last_ns - self.first_ns) / 1e9
        if self.received < 2 or span <= 0:
            return 0.0
        return max(self.received - 1, self.last_seq - self.first_seq) / span

    @property
    def exact_missing(self) -> int:
        """Dropped plus lost as the sequence numbers (or the middleware's reports) say."""
        return self.dropped + max(self.lost, self.reported_lost)

    @property
    def missing(self) -> int:
        """Everything of the topic not in the bag: the larger of the sequence numbers' count
        and the stamps' (frames a publisher's writer dropped before numbering them)."""
        stamps = self.dropped + self.stamp_lost if self.stamp_lost is not None else 0
        return max(self.exact_missing, stamps)

    @property
    def method(self) -> str:
        """Which count ``missing`` is: ``exact`` (sequence numbers) or ``stamps``."""
        return "stamps" if self.missing > self.exact_missing else "exact"

    @property
    def reported_surplus(self) -> int:
        """Reported losses beyond those the sequence numbers showed: later gaps revealed in the
        same span are among them."""
        return max(0, self.reported_lost - self.lost)


@dataclass
class RecordingStats:
    """Counters of one session, read by the node for diagnostics."""

    offered: int = 0
    written: int = 0
    dropped: int = 0
    write_errors: int = 0
    last_error: str = ""
    bytes_written: int = 0
    topics: dict[str, TopicStats] = field(default_factory=dict)

    def topic(self, name: str) -> TopicStats:
        return self.topics.setdefault(name, TopicStats())
