"""Counters of one recording session: per topic written, dropped, lost; read by the recorder
node for /diagnostics and by the session for the bag's ``custom_data``."""

from __future__ import annotations

from dataclasses import dataclass, field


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

    def rate_hz(self) -> float:
        """Messages per second published so far (0 with fewer than two received): what the
        sequence numbers say went out, which a lossy topic's receptions understate, unless
        fewer (several publishers' numbers interleave)."""
        span = (self.last_ns - self.first_ns) / 1e9
        if self.received < 2 or span <= 0:
            return 0.0
        return max(self.received - 1, self.last_seq - self.first_seq) / span

    @property
    def missing(self) -> int:
        return self.dropped + max(self.lost, self.reported_lost)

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
