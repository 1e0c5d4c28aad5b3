"""What the recorder watches per topic while recording: latency and where lost messages were.

Latency is a message's publication time (the DDS source timestamp) to its reception by the
recorder's DDS reader (what the transport costs; the recorder's own taking is not in it). A
control topic whose p99 over the last window passes ``warn_ms``, or any loss, makes the
recorder warn (``/diagnostics``, its log); the bag gets the episode's latency percentiles
(``athena.latency_ms.<topic>``) and, when a control topic's p99 over the episode passed
``warn_ms`` or anything was lost, ``athena.warnings``, which flags the episode in the catalog.

Lost messages are seen as gaps in a publisher's sequence numbers, between the last message
received and the next; :func:`missing_in_span` tells how many of those fell inside the
episode from the two messages' publication times (publishers are periodic).
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from athena_ros.episodes.facts import KEY_WARNINGS

KEY_LATENCY_PREFIX = "athena.latency_ms."
QUANTILES = (50, 90, 99)


def latency_key(topic: str) -> str:
    """``custom_data`` key of the latency percentiles of ``topic`` (JSON, ms)."""
    return KEY_LATENCY_PREFIX + topic


def missing_in_span(gap: int, prev_ns: int, stamp_ns: int, lo: int, hi: int) -> int:
    """How many of ``gap`` messages lost between one published at ``prev_ns`` and the next at
    ``stamp_ns`` were published within ``[lo, hi]``, taking them evenly spaced between."""
    if gap <= 0:
        return 0
    if prev_ns <= 0 or stamp_ns <= prev_ns:  # no time to place them by: where this one is
        return gap if lo <= stamp_ns <= hi else 0
    step = (stamp_ns - prev_ns) / (gap + 1)
    first = max(1, int(np.ceil((lo - prev_ns) / step)))
    last = min(gap, int(np.floor((hi - prev_ns) / step)))
    return max(0, last - first + 1)


def percentiles_ms(values_ns: list[int] | np.ndarray) -> dict[str, float]:
    """p50 / p90 / p99 / max (ms) and the count of ``values_ns``; {} when empty."""
    if len(values_ns) == 0:
        return {}
    a = np.asarray(values_ns, dtype=np.float64) / 1e6
    out = {f"p{q}": round(float(np.percentile(a, q)), 2) for q in QUANTILES}
    return {**out, "max": round(float(a.max()), 2), "n": int(a.size)}


class SequenceTracker:
    """Messages lost between publishers and us, from their publication sequence numbers.

    rclpy's message info carries each publisher's sequence number but not who published, so
    a topic keeps up to ``streams`` runs of numbers: a message continues the run whose last
    number is the closest below its own (``observe`` returns the numbers skipped), or, with
    none below, starts a new run (a new or restarted publisher: no loss). :meth:`observe_span`
    also returns the publication time of the run's previous message, so that the caller can
    place the skipped ones in time (:func:`missing_in_span`).
    """

    def __init__(self, streams: int = 8) -> None:
        self._runs: dict[str, list[tuple[int, int]]] = {}
        self._streams = streams

    def observe(self, topic: str, sequence: int) -> int:
        gap, _, new = self.observe_span(topic, sequence, 0)
        return 0 if new else gap

    def observe_span(self, topic: str, sequence: int, stamp_ns: int) -> tuple[int, int, bool]:
        """(numbers skipped before ``sequence``, publication time of the run's last message,
        whether it starts a new run). A new run skipped the publisher's numbers below
        ``sequence`` (they start at 1): lost, or sent before we subscribed."""
        runs = self._runs.setdefault(topic, [])
        below = [i for i, (last, _) in enumerate(runs) if last < sequence]
        if not below:
            runs.insert(0, (sequence, stamp_ns))
            del runs[self._streams:]
            return max(0, sequence - 1), 0, True
        i = max(below, key=lambda j: runs[j][0])
        last, last_ns = runs.pop(i)
        runs.insert(0, (sequence, stamp_ns))  # most recently used first
        return sequence - last - 1, last_ns, False


class LatencyWatch:
    """Per-topic latencies of one episode (``add`` from the taking thread), the window since the
    last :meth:`check` (from the diagnostics timer) and the flags raised so far."""

    def __init__(self, control: frozenset[str], warn_ms: float) -> None:
        self.control = control
        self.warn_ms = warn_ms
        self._all: dict[str, list[int]] = {}
        self._window: dict[str, list[int]] = {}
        self._lock = threading.Lock()
        self.worst_ms: dict[str, float] = {}  # control topic -> worst window p99 past warn_ms
        self.last_p99_ms: dict[str, float] = {}

    def add(self, topic: str, latency_ns: int) -> None:
        with self._lock:
            self._all.setdefault(topic, []).append(latency_ns)
            self._window.setdefault(topic, []).append(latency_ns)

    def check(self) -> list[str]:
        """p99 of each topic's window (into ``last_p99_ms``); returns the control topics whose
        p99 passed ``warn_ms`` in it (remembered in ``worst_ms``)."""
        with self._lock:
            window, self._window = self._window, {}
        over = []
        for topic, values in window.items():
            p99 = float(np.percentile(np.asarray(values, dtype=np.float64), 99)) / 1e6
            self.last_p99_ms[topic] = round(p99, 1)
            if topic in self.control and p99 > self.warn_ms:
                self.worst_ms[topic] = max(self.worst_ms.get(topic, 0.0), round(p99, 1))
                over.append(topic)
        return over

    def percentiles(self) -> dict[str, str]:
        """``custom_data`` entries: per topic the episode's latency percentiles (JSON, ms)."""
        with self._lock:
            every = {t: list(v) for t, v in self._all.items()}
        return {latency_key(t): json.dumps(percentiles_ms(v), sort_keys=True)
                for t, v in sorted(every.items())}

    def episode_p99_ms(self, topic: str) -> float:
        with self._lock:
            values = list(self._all.get(topic, []))
        return percentiles_ms(values).get("p99", 0.0)


def warnings_text(lost: dict[str, int], worst_ms: dict[str, float], warn_ms: float,
                  silent_s: dict[str, float] | None = None) -> str:
    """The ``athena.warnings`` text: losses, control topics late past ``warn_ms``, topics
    silent for ``silent_s`` seconds before the stop."""
    parts = [f"{t}: {n} lost" for t, n in sorted(lost.items()) if n]
    parts += [f"{t}: latency p99 {ms:g} ms > {warn_ms:g} ms" for t, ms in sorted(worst_ms.items())]
    parts += [f"{t}: nothing in the last {s:.1f} s" for t, s in sorted((silent_s or {}).items())]
    return "; ".join(parts)


@dataclass
class ClosedSpan:
    """The episode saved last, while its late messages still come in: those of its span taken
    after it ended (the recorder was behind) and gaps inside its span count as lost in its bag
    (:meth:`due`). A topic whose tail was cut at the stop (``estimates``: the estimated count
    written then) is counted exactly once it delivers a message published after the stop.
    ``surplus``: per topic, the middleware's reported losses that the bag counted beyond the
    sequence numbers' (its floor); gaps revealed later are among them, so they are not added
    twice."""

    episode_id: str
    path: Path
    start_ns: int
    stop_ns: int
    saved: bool = False
    estimates: dict[str, int] = field(default_factory=dict)
    passed: set[str] = field(default_factory=set)
    late: dict[str, int] = field(default_factory=dict)
    surplus: dict[str, int] = field(default_factory=dict)

    def observe(self, topic: str, gap: int, prev_ns: int, stamp_ns: int) -> int:
        """One message taken (``gap`` skipped before it); returns the skipped ones inside."""
        inside = missing_in_span(gap, prev_ns, stamp_ns, self.start_ns, self.stop_ns)
        counted = min(self.surplus.get(topic, 0), inside)  # in the bag already, as reported
        if counted:
            self.surplus[topic] -= counted
        n = inside - counted + (self.start_ns <= stamp_ns <= self.stop_ns)
        if n:
            self.late[topic] = self.late.get(topic, 0) + n
        if stamp_ns > self.stop_ns:
            self.passed.add(topic)
        return inside

    def due(self) -> dict[str, int]:
        """Corrections of the bag's per-topic losses to write now (an estimate replaced by the
        exact count can be negative)."""
        out: dict[str, int] = {}
        for topic in list(self.late):
            if topic not in self.estimates:
                out[topic] = self.late.pop(topic)
            elif topic in self.passed:
                out[topic] = self.late.pop(topic) - self.estimates.pop(topic)
        for topic in [t for t in self.estimates if t in self.passed]:
            out[topic] = -self.estimates.pop(topic)
        return {t: n for t, n in out.items() if n}


def add_late_losses(custom: dict[str, str], late: dict[str, int]) -> dict[str, str]:
    """``custom_data`` of a saved episode with corrections of its per-topic losses
    (:meth:`ClosedSpan.due`) added to its losses and warnings."""
    for topic, n in late.items():
        key = "athena.lost." + topic
        exact_key, stamps_key = "athena.lost_exact." + topic, "athena.lost_stamps." + topic
        if exact_key in custom:  # the correction is the sequence numbers'; the larger count wins
            exact = max(0, int(custom[exact_key]) + n)
            stamps = int(custom.get(stamps_key, "0"))
            custom[exact_key], custom[key] = str(exact), str(max(exact, stamps))
            custom["athena.lost_method." + topic] = "stamps" if stamps > exact else "exact"
        else:
            custom[key] = str(max(0, int(custom.get(key, "0")) + n))
        more = (f"{topic}: {n} more lost (arrived after the save)" if n > 0 else
                f"{topic}: cut tail recounted, {-n} fewer lost")
        custom[KEY_WARNINGS] = "; ".join(filter(None, (custom.get(KEY_WARNINGS), more)))
    return custom


def status_problems(lost: int, write_errors: int, watch: LatencyWatch) -> list[str]:
    """What turns a recording's /diagnostics to WARN: late control topics, losses, errors."""
    problems = [f"{t} latency p99 {ms:g} ms > {watch.warn_ms:g} ms"
                for t, ms in sorted(watch.worst_ms.items())]
    problems += [f"{lost} lost"] if lost else []
    return problems + ([f"{write_errors} write errors"] if write_errors else [])
