"""What the recorder watches (no ROS): lost messages placed in time, the exact recount of a cut
tail, latency windows and flags, and what the bag and the catalog get from them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from athena_ros.episodes import facts as F
from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.reader import list_episodes
from athena_ros.episodes.recording import RecordingSession, lost_key
from athena_ros.episodes.recording_stats import TopicStats
from athena_ros.episodes.topics import ACTION, JOINT_NAMES, JOINT_STATE_TYPE
from athena_ros.episodes.watch import (
    ClosedSpan,
    LatencyWatch,
    SequenceTracker,
    add_late_losses,
    latency_key,
    missing_in_span,
)
from athena_ros.episodes.writer import joint_state_cdr

MS = 1_000_000


def test_missing_messages_are_placed_between_their_neighbours() -> None:
    # 9 lost between messages published at 0 and 100 ms: at 10, 20, ..., 90 ms
    assert missing_in_span(9, 0 + 1, 100 * MS + 1, 0, 10**12) == 9
    assert missing_in_span(9, 1, 100 * MS + 1, 0, 45 * MS) == 4  # 10..40 ms
    assert missing_in_span(9, 1, 100 * MS + 1, 55 * MS, 10**12) == 4  # 60..90 ms
    assert missing_in_span(9, 1, 100 * MS + 1, 200 * MS, 300 * MS) == 0
    assert missing_in_span(0, 1, 100 * MS, 0, 10**12) == 0
    # no time for them (a new publisher's first numbers): where the message itself is
    assert missing_in_span(3, 0, 50 * MS, 0, 60 * MS) == 3
    assert missing_in_span(3, 0, 50 * MS, 0, 40 * MS) == 0


def test_a_new_run_reports_the_numbers_it_skipped() -> None:
    t = SequenceTracker()
    assert t.observe_span("/a", 4, 40) == (3, 0, True)  # 1..3 never seen
    assert t.observe_span("/a", 7, 70) == (2, 40, False)
    assert t.observe_span("/a", 1, 80) == (0, 0, True)  # a restarted publisher
    assert t.observe("/b", 7) == 0  # the plain count keeps a new run free of loss


def test_a_cut_tail_is_recounted_exactly_once_its_topic_passes_the_stop() -> None:
    span = ClosedSpan("ep", Path("x"), 0, 1000, estimates={ACTION: 5, "/cam": 2})
    assert span.observe(ACTION, 0, 850, 900) == 0  # taken late, published inside the span
    span.saved = True
    assert span.due() == {}  # neither topic has passed the stop: the estimates stand
    assert span.observe(ACTION, 3, 900, 1300) == 1  # lost at 1000 (inside), 1100, 1200
    assert span.due() == {ACTION: 2 - 5}  # 2 missing from the bag, not the 5 estimated
    assert span.due() == {}
    quiet = ClosedSpan("ep", Path("x"), 0, 1000)  # no estimate: late ones add up at once
    quiet.observe("/j", 0, 990, 995)
    assert quiet.due() == {"/j": 1}


def test_the_middleware_reports_are_the_floor_of_a_topic_whose_gaps_do_not_show() -> None:
    st = TopicStats(lost=3, dropped=1, reported_lost=10)  # 10 reported, 3 shown by gaps
    assert st.missing == 1 + 10 and st.reported_surplus == 7
    assert TopicStats(lost=12, reported_lost=10).missing == 12  # the gaps saw more
    # Gaps shown after the save are among the reported losses the bag counted already.
    span = ClosedSpan("ep", Path("x"), 0, 1000, surplus={"/cam": 7})
    span.saved = True
    assert span.observe("/cam", 4, 100, 600) == 4  # lost at 200-500; 600 itself taken late
    assert span.due() == {"/cam": 1} and span.surplus["/cam"] == 3
    assert span.observe("/cam", 4, 600, 1100) == 4  # lost at 700, 800, 900, 1000: 3 reported
    assert span.due() == {"/cam": 1} and span.surplus["/cam"] == 0
    assert span.observe("/cam", 1, 1100, 1300) == 0  # past the span: not this episode's


def test_late_losses_add_to_the_bag_and_its_warnings() -> None:
    custom = {lost_key(ACTION): "4", F.KEY_WARNINGS: "/action: 4 lost"}
    out = add_late_losses(dict(custom), {ACTION: 2, "/cam": -1})
    assert out[lost_key(ACTION)] == "6" and out[lost_key("/cam")] == "0"
    assert "2 more lost" in out[F.KEY_WARNINGS] and "1 fewer" in out[F.KEY_WARNINGS]


def test_latency_windows_warn_of_late_control_topics_only() -> None:
    w = LatencyWatch(frozenset({ACTION}), warn_ms=30.0)
    for _ in range(100):
        w.add(ACTION, 1 * MS)
        w.add("/cam", 500 * MS)  # a camera may be late; control may not
    assert w.check() == [] and w.last_p99_ms["/cam"] == 500.0
    for k in range(100):
        w.add(ACTION, (5 if k < 95 else 80) * MS)
    assert w.check() == [ACTION] and w.worst_ms[ACTION] > 30
    assert w.check() == []  # an empty window
    p = json.loads(w.percentiles()[latency_key(ACTION)])
    assert p["n"] == 200 and p["max"] == 80.0 and p["p50"] < 10


def _offer(s: RecordingSession, stamp: int, latency_ms: float) -> None:
    cdr = joint_state_cdr(JOINT_NAMES, np.zeros(14), stamp)
    s.offer(ACTION, JOINT_STATE_TYPE, cdr, stamp + int(latency_ms * MS), publish_ns=stamp)


def test_a_late_control_topic_flags_the_episode_in_the_catalog(tmp_path: Path) -> None:
    s = RecordingSession(tmp_path, "ds", "demo-lift_left-late", "demo", "lift_left",
                         control=frozenset({ACTION}), start_ns=10**9, latency_warn_ms=30.0)
    s.start()
    _offer(s, 10**9 - 1, 1.0)  # published before the start: not part of it, however late
    for k in range(50):
        _offer(s, 10**9 + k * 20 * MS, 100.0 if k % 10 == 0 else 2.0)
    s.end_at(10**9 + 49 * 20 * MS)
    _offer(s, 10**9 + 50 * 20 * MS, 1.0)  # published after the stop: not part of it
    custom = read_metadata(s.stop())["custom_data"]
    assert custom[F.KEY_LENGTH] == "50"
    lat = json.loads(custom[latency_key(ACTION)])
    assert lat["n"] == 50 and lat["p99"] > 30
    assert custom["athena.start_ns"] == str(10**9)
    assert "/action: latency p99" in custom[F.KEY_WARNINGS]
    flagged = F.flag_reason(custom)
    assert flagged.startswith("recorder warned: /action: latency p99")
    assert [i.flagged for i in list_episodes(tmp_path / "ds")] == [flagged]


def test_the_stop_keeps_messages_published_before_it_that_arrive_after_it(tmp_path: Path):
    s = RecordingSession(tmp_path, "ds", "demo-lift_left-tail", "demo", "lift_left",
                         control=frozenset({ACTION}), start_ns=10**9)
    s.start()
    for k in range(10):
        _offer(s, 10**9 + k * 20 * MS, 2.0)
    s.end_at(10**9 + 300 * MS)
    for k in range(10, 15):  # published before the stop, received up to 1.2 s after it
        _offer(s, 10**9 + k * 20 * MS, 1200.0)
    _offer(s, 10**9 + 301 * MS, 1.0)  # published after it: not part of the episode
    custom = read_metadata(s.stop())["custom_data"]
    assert custom[F.KEY_LENGTH] == "15" and custom["athena.stop_ns"] == str(10**9 + 300 * MS)


def test_a_topic_that_goes_silent_before_the_stop_is_marked_and_warned(tmp_path: Path) -> None:
    cam = "/cam_high"
    s = RecordingSession(tmp_path, "ds", "demo-lift_left-quiet", "demo", "lift_left",
                         qos={ACTION: "reliable", cam: "sensor_data", "/cam_low": "sensor_data"},
                         control=frozenset({ACTION}), start_ns=10**9)
    s.start()
    for k in range(100):  # /action at 50 Hz for 2 s
        _offer(s, 10**9 + k * 20 * MS, 2.0)
    image = joint_state_cdr(JOINT_NAMES, np.zeros(14), 0)
    for k in range(10):  # the camera at 25 Hz for 0.4 s, then nothing
        s.offer(cam, JOINT_STATE_TYPE, image, 10**9 + k * 40 * MS + MS, 10**9 + k * 40 * MS)
    s.end_at(10**9 + 99 * 20 * MS)
    custom = read_metadata(s.stop())["custom_data"]
    # last frame at 0.36 s, stop at 1.98 s; /cam_low delivered nothing since the start
    assert custom["athena.silent_s./cam_high"] == "1.620"
    assert custom["athena.silent_s./cam_low"] == "1.980"
    assert "athena.silent_s./action" not in custom
    assert "/cam_high: nothing in the last 1.6 s" in custom[F.KEY_WARNINGS]
    assert "recorder warned" in F.flag_reason(custom)


def test_a_slow_topic_is_not_silent_within_its_own_pauses(tmp_path: Path) -> None:
    s = RecordingSession(tmp_path, "ds", "demo-lift_left-slow", "demo", "lift_left",
                         qos={ACTION: "reliable", "/slow": "reliable"},
                         control=frozenset({ACTION}), start_ns=10**9)
    s.start()
    for k in range(250):  # 5 s of /action
        _offer(s, 10**9 + k * 20 * MS, 2.0)
    slow = joint_state_cdr(JOINT_NAMES, np.zeros(14), 0)
    for k in range(3):  # 2 Hz: 5 periods are 2.5 s, longer than its last pause before the stop
        s.offer("/slow", JOINT_STATE_TYPE, slow, 10**9 + k * 500 * MS, 10**9 + k * 500 * MS)
    s.end_at(10**9 + 249 * 20 * MS)  # 3.98 s after the last /slow message: silent
    assert s.silent_topics() == {"/slow": pytest.approx(3.98)}
    s.end_at(10**9 + 3000 * MS)  # 2 s after it: within its pauses
    assert s.silent_topics() == {}
    s.discard()


def test_an_episode_on_time_and_complete_is_not_flagged(tmp_path: Path) -> None:
    s = RecordingSession(tmp_path, "ds", "demo-lift_left-ok", "demo", "lift_left",
                         control=frozenset({ACTION}), start_ns=10**9)
    s.start()
    for k in range(50):
        _offer(s, 10**9 + k * 20 * MS, 2.0)
    custom = read_metadata(s.stop())["custom_data"]
    assert F.KEY_WARNINGS not in custom and F.flag_reason(custom) is None


def test_the_curation_report_shows_flagged_demos_and_can_leave_them_out(tmp_path: Path) -> None:
    from athena_ros.curation.job import curate
    from athena_ros.episodes.writer import EpisodeWriter
    from tests.policy_helpers import write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path, "late", per_task=3)
    late = EpisodeWriter(tmp_path, "late", "demo-lift_left-late", kind="demo",
                         task="lift_left").open()
    for k in range(30):
        t = 10**9 + k * 20 * MS
        late.write_step(t, np.zeros(14), np.zeros(14), np.zeros(14), np.array([0, 0, 0, 1.0, 0,
                                                                               0, 0]))
    late.set_fact(F.KEY_WARNINGS, "/action: latency p99 850 ms > 30 ms")
    late.close()
    every = {d.episode_id: d for d in curate(dataset, "random", 0.0).demos}
    assert every["demo-lift_left-late"].flagged == (
        "recorder warned: /action: latency p99 850 ms > 30 ms")
    assert sum(bool(d.flagged) for d in every.values()) == 1
    kept = curate(dataset, "random", 0.0, exclude_flagged=True)
    assert "demo-lift_left-late" not in {d.episode_id for d in kept.demos}
    assert any("latency p99 850 ms" in s for s in kept.skipped)


def test_a_lossy_topics_rate_is_what_its_publisher_sent() -> None:
    # 3 of 31 frames received over 1 s: the sequence numbers say 30 Hz went out
    lossy = TopicStats(received=3, first_ns=0, last_ns=10**9, first_seq=1, last_seq=31)
    assert lossy.rate_hz() == 30.0
    assert TopicStats(received=3, first_ns=0, last_ns=10**9).rate_hz() == 2.0  # no numbers
    # two publishers' interleaved numbers say less than was received: the receptions count
    assert TopicStats(received=21, first_ns=0, last_ns=10**9, first_seq=9, last_seq=12
                      ).rate_hz() == 20.0
