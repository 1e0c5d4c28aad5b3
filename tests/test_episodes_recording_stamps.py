"""Lost messages counted from header stamps (athena_ros.episodes.recording_stamps): streams
with planted holes at the start, in the middle and at the end, recorded by a RecordingSession
into real MCAP bags, the bag's count read back; the count's edge cases on bare stamps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.reader import list_episodes
from athena_ros.episodes.recording import (
    KEY_EXACT_PREFIX,
    KEY_GAP_PREFIX,
    KEY_METHOD_PREFIX,
    KEY_STAMPS_PREFIX,
    KEY_TAIL_PREFIX,
    RecordingSession,
    lost_key,
)
from athena_ros.episodes.recording_stamps import count_from_stamps, has_header, header_stamp_ns
from athena_ros.episodes.topics import ACTION, IMAGE_TYPE, JOINT_NAMES, JOINT_STATE_TYPE
from athena_ros.episodes.watch import add_late_losses
from athena_ros.episodes.writer import image_cdr, joint_state_cdr

CAM = "/cam_high"
T0 = 1_800_000_000 * 10**9  # a wall-clock time: stamps and publication times on one clock
CAM_P = 1e9 / 30
ACT_P = 1e9 / 50


def _grid(period: float, n: int, offset: float, seed: int, jitter_ns: float = 2e6) -> np.ndarray:
    """``n`` stamps of a timer-driven publisher: slots plus a late-only jitter."""
    rng = np.random.default_rng(seed)
    return (T0 + offset + np.arange(n) * period + rng.exponential(jitter_ns / 4, n)
            .clip(0, jitter_ns)).astype(np.int64)


def _record(tmp_path: Path, streams: dict[str, tuple[str, np.ndarray, np.ndarray]],
            start: int, stop: int, before: dict[str, int] | None = None) -> dict[str, str]:
    """Offer every kept message of ``streams`` (topic -> (type, stamps, kept mask)) in time
    order to a session spanning ``[start, stop]``; the saved bag's custom_data."""
    session = RecordingSession(tmp_path, "ds", "demo-lift_left-stamps", "demo", "lift_left",
                               control=frozenset({ACTION}), start_ns=start,
                               max_camera_gap_s=0.5, stamps_before=before or {})
    session.start()
    pixels = np.zeros((4, 4, 3), np.uint8)
    events = []
    for topic, (msgtype, stamps, kept) in streams.items():
        seq = 0
        for stamp, keep in zip(stamps, kept, strict=True):
            if not keep:  # dropped by the publisher's writer: never numbered, never sent
                continue
            seq += 1
            events.append((int(stamp), topic, msgtype, seq))
    ended = False
    for stamp, topic, msgtype, seq in sorted(events):
        if stamp > stop and not ended:
            session.end_at(stop)
            ended = True
        data = (image_cdr(pixels, stamp, "cam") if msgtype == IMAGE_TYPE
                else joint_state_cdr(JOINT_NAMES, np.zeros(14), stamp))
        # published 0.1 ms after its stamp, received 3 ms later
        session.offer(topic, msgtype, data, stamp + 3_100_000, stamp + 100_000, seq, stamp)
    if not ended:
        session.end_at(stop)
    path = session.stop()
    (info,) = list_episodes(tmp_path / "ds")
    custom = dict(read_metadata(path)["custom_data"])
    custom["_flagged"] = info.flagged or ""
    return custom


def test_planted_holes_at_the_start_middle_and_end_are_counted_in_the_bag(tmp_path):
    cam = _grid(CAM_P, 300, 0.0, 1)           # 10 s of camera
    act = _grid(ACT_P, 500, 5e6, 2)            # 10 s of /action
    # the stop a period and 10 ms after the last frame was due (a slot due within a period of
    # the stop is not counted: the publisher may have ended before it)
    start, stop = int(T0 - 1e6), int(T0 + 300 * CAM_P + 10e6)
    cam_kept = np.ones(300, bool)
    cam_kept[:4] = False                       # the start: the first 4 frames
    cam_kept[100:136] = False                  # the middle: 1.2 s in one stretch
    cam_kept[np.array([50, 170, 201, 250])] = False  # single frames here and there
    cam_kept[-6:] = False                      # the end: the last 6 frames never came
    act_kept = np.ones(500, bool)
    act_kept[200:203] = False
    act_kept[-2:] = False
    # The recorder heard both streams before the start (their neighbours there).
    before = {CAM: int(cam[0] - CAM_P), ACTION: int(act[0] - ACT_P)}
    custom = _record(tmp_path, {CAM: (IMAGE_TYPE, cam, cam_kept),
                                ACTION: (JOINT_STATE_TYPE, act, act_kept)}, start, stop, before)
    # The truth: the publisher's stamps of what it dropped within the span.
    for topic, stamps, kept in ((CAM, cam, cam_kept), (ACTION, act, act_kept)):
        truth = int(((stamps >= start) & (stamps <= stop) & ~kept).sum())
        assert custom[lost_key(topic)] == str(truth), topic
    assert custom[lost_key(CAM)] == str(4 + 36 + 4 + 6)
    # The writer's drops left no sequence gap: the stamps gave both counts.
    assert custom[KEY_METHOD_PREFIX + CAM] == custom[KEY_METHOD_PREFIX + ACTION] == "stamps"
    assert custom[KEY_EXACT_PREFIX + CAM] == "0" and custom[KEY_STAMPS_PREFIX + CAM] == "50"
    assert custom[KEY_TAIL_PREFIX + CAM] == "6" and custom[KEY_TAIL_PREFIX + ACTION] == "2"
    assert float(custom[KEY_GAP_PREFIX + CAM]) == pytest.approx(36 / 30, abs=0.01)
    # 1.2 s in one stretch passes max_camera_gap_s: the catalog flags the demo for it.
    assert "lost in one stretch > max_camera_gap_s 0.5 s" in custom["athena.warnings"]
    assert "/cam_high: 1.20 s lost in one stretch" in custom["_flagged"]


def test_a_steady_stream_without_holes_counts_nothing_and_is_not_flagged(tmp_path):
    cam = _grid(CAM_P, 300, 0.0, 3, jitter_ns=8e6)
    start, stop = int(T0 - 1e6), int(T0 + 299 * CAM_P + 10e6)
    custom = _record(tmp_path, {CAM: (IMAGE_TYPE, cam, np.ones(300, bool)),
                                ACTION: (JOINT_STATE_TYPE, _grid(ACT_P, 500, 0, 4),
                                         np.ones(500, bool))},
                     start, stop, {CAM: int(cam[0] - CAM_P)})
    assert custom[lost_key(CAM)] == custom[lost_key(ACTION)] == "0"
    assert custom[KEY_METHOD_PREFIX + CAM] == "exact"
    assert "athena.warnings" not in custom and not custom["_flagged"]


def test_a_publisher_that_started_during_the_episode_lost_nothing_before_it(tmp_path):
    cam = _grid(CAM_P, 120, 2e9, 5)  # first frame 2 s after the start, sequence number 1
    start, stop = int(T0), int(cam[-1] + 5e6)
    custom = _record(tmp_path, {CAM: (IMAGE_TYPE, cam, np.ones(120, bool)),
                                ACTION: (JOINT_STATE_TYPE, _grid(ACT_P, 200, 2e9, 6),
                                         np.ones(200, bool))}, start, stop)
    assert custom[lost_key(CAM)] == "0"


def test_the_count_places_holes_across_the_span_ends_by_the_neighbours():
    t = _grid(ACT_P, 100, 0, 7)
    start, stop = int(t[10] - 1e6), int(t[89] + 1e6)
    kept = np.ones(100, bool)
    kept[5:15] = False  # 5 before the start, 5 inside
    kept[85:95] = False  # 5 inside, 5 after the stop
    inside = t[kept][(t[kept] >= start) & (t[kept] <= stop)]
    before, after = int(t[kept][t[kept] < start][-1]), int(t[kept][t[kept] > stop][0])
    count = count_from_stamps(inside, start, stop, before, after)
    assert count is not None and count.lost == 10 and count.tail_lost == 5
    assert count.period_ns == pytest.approx(ACT_P, rel=1e-3)


def test_late_messages_followed_by_a_burst_are_not_holes():
    t = _grid(CAM_P, 200, 0, 8)
    for k in (40, 90, 150):  # published 0.7 periods late, the next one right behind it
        t[k] += int(0.7 * CAM_P)
        t[k + 1] = t[k] + 1_000_000
    count = count_from_stamps(t, int(t[0]), int(t[-1]), int(t[0] - CAM_P), int(t[-1] + CAM_P))
    assert count is not None and count.lost == 0


def test_a_lossy_stream_learns_its_period_from_the_shorter_steps():
    t = _grid(CAM_P, 600, 0, 9)
    rng = np.random.default_rng(0)
    kept = rng.random(600) > 0.55  # more than half lost: the median step is two periods
    kept[0] = kept[-1] = True
    count = count_from_stamps(t[kept], int(t[0]), int(t[-1]), int(t[0] - CAM_P),
                              int(t[-1] + CAM_P))
    assert count is not None and count.lost == int((~kept).sum())


@pytest.mark.parametrize("stamps", [
    np.arange(5) * 20_000_000,                                   # too few
    np.cumsum(np.random.default_rng(1).exponential(2e7, 200)),   # on demand, no rate
])
def test_streams_without_a_steady_rate_have_no_stamp_count(stamps):
    assert count_from_stamps(stamps.astype(np.int64), 0, int(stamps[-1])) is None


def test_a_late_correction_keeps_the_larger_count():
    custom = {lost_key(CAM): "7", KEY_EXACT_PREFIX + CAM: "2", KEY_STAMPS_PREFIX + CAM: "7",
              KEY_METHOD_PREFIX + CAM: "stamps"}
    out = add_late_losses(dict(custom), {CAM: 3})
    assert out[lost_key(CAM)] == "7" and out[KEY_EXACT_PREFIX + CAM] == "5"
    out = add_late_losses(dict(custom), {CAM: 9})
    assert out[lost_key(CAM)] == "11" and out[KEY_METHOD_PREFIX + CAM] == "exact"


def test_header_stamps_are_read_from_the_cdr_bytes():
    assert has_header(IMAGE_TYPE) and has_header(JOINT_STATE_TYPE)
    assert not has_header("std_msgs/msg/String")
    assert header_stamp_ns(joint_state_cdr(JOINT_NAMES, np.zeros(14), T0 + 123)) == T0 + 123


def test_a_publisher_that_blocks_and_catches_up_in_bursts_loses_nothing():
    # 60 s at 50 Hz; 40 times the publisher's call blocks 1.2 to 6.5 periods (a stock writer
    # waiting for room) and sends what came due since back to back, as a timer loop does.
    rng = np.random.default_rng(11)
    t = _grid(ACT_P, 3000, 0, 12, jitter_ns=1e6).astype(np.float64)
    for k in rng.choice(np.arange(50, 2950), 40, replace=False):
        free = t[k] + rng.uniform(1.2, 6.5) * ACT_P
        j = k
        while j < len(t) and t[j] < free:
            t[j] = free + (j - k) * 50_000  # the burst: 50 us apart
            j += 1
    t = t.astype(np.int64)
    kept = np.ones(3000, bool)
    kept[[700, 1500, 1501, 2222]] = False
    count = count_from_stamps(t[kept], int(t[0]), int(t[-1]), int(t[0] - ACT_P),
                              int(t[-1] + ACT_P))
    assert count is not None and count.lost == 4


def test_a_camera_hole_is_seen_during_the_episode():
    from athena_ros.episodes.recording_stamps import gaps_so_far
    from athena_ros.episodes.recording_stats import TopicStats

    t = _grid(CAM_P, 200, 0, 13)
    st = TopicStats(stamps=[int(x) for x in np.delete(t, np.arange(80, 110))],
                    offsets=[100_000] * 10)
    ok = TopicStats(stamps=[int(x) for x in t], offsets=[100_000] * 10)
    gaps = gaps_so_far({CAM: st, "/cam_low": ok}, {CAM, "/cam_low"}, 0.5)
    assert gaps == {CAM: pytest.approx(1.0, abs=0.01)}


def test_a_tail_counted_at_the_save_is_recounted_from_what_comes_after_it():
    from athena_ros.episodes.recording_stamps import TailRecount, add_stamp_corrections

    stop = T0 + 10**9
    # /action: its last message 11 ms before the stop; the next one, due 9 ms after it, was
    # published 30 ms late: at the save the stamps counted one slot before the stop empty.
    # /cam: 3 frames due before the stop, one of them arrives late after the save.
    recount = TailRecount(T0, stop, {ACTION: (stop - 11_000_000, ACT_P, 1),
                                     CAM: (int(stop - 3.5 * CAM_P), CAM_P, 3)})
    recount.observe(CAM, int(stop - 1.5 * CAM_P), int(stop - 1.5 * CAM_P))  # late, in the span
    recount.observe(ACTION, stop + 29_700_000, stop + 29_700_000)
    assert recount.due() == {ACTION: -1}  # the camera's first message after the stop: not yet
    recount.observe(CAM, int(stop + 0.5 * CAM_P), int(stop + 0.5 * CAM_P))
    assert recount.due() == {} and recount.tails == {}  # 3 counted, 3 lost (one of them late)
    custom = {lost_key(ACTION): "1", KEY_EXACT_PREFIX + ACTION: "0",
              KEY_STAMPS_PREFIX + ACTION: "1", KEY_TAIL_PREFIX + ACTION: "1"}
    out = add_stamp_corrections(custom, {ACTION: -1})
    assert out[lost_key(ACTION)] == "0" and out[KEY_METHOD_PREFIX + ACTION] == "exact"
    assert out[KEY_TAIL_PREFIX + ACTION] == "0"


def test_a_publisher_that_ends_before_it_asks_for_the_stop_lost_nothing():
    """A policy runner sends its last action, waits for the robot's state, then asks for the
    stop: the slot due after its last action was never sent, so it is not counted; three
    actions that never came before that are."""
    t = (T0 + np.arange(100) * ACT_P).astype(np.int64)
    stop = int(t[-1] + 1.5 * ACT_P)
    whole = count_from_stamps(t, int(t[0]) - 1, stop)
    assert whole.lost == 0 and whole.tail_lost == 0
    cut = count_from_stamps(t[:-3], int(t[0]) - 1, stop)
    assert cut.lost == 3 and cut.tail_lost == 3


def test_a_late_last_message_before_the_stop_is_not_a_hole():
    """A publisher late by 0.6 periods for its last message before the stop, its next one
    (after the stop) on time: the late one rounds into its successor's slot. Inside the span
    the slot it left looks empty and the successor that would cancel it is outside: nothing
    was lost (seen on a loaded machine in tests/test_nodes_recorder_truth.py)."""
    t = _grid(ACT_P, 100, 0, 21, jitter_ns=1e6)
    t[98] += int(0.6 * ACT_P)
    stop = int(t[98] + 2e6)  # t[99], on time, comes after the stop
    count = count_from_stamps(t[:99], int(t[0]) - 1, stop, 0, int(t[99]))
    assert count is not None and count.lost == 0 and count.tail_lost == 0
    # Where the slot before the last one is not empty, the successor was early, not the last
    # late: a hole elsewhere still counts.
    t = _grid(ACT_P, 100, 0, 22, jitter_ns=1e6)
    after = int(t[99] - 0.6 * ACT_P)
    stop = int(t[98] + 2e6)
    lost = count_from_stamps(np.delete(t[:99], [50]), int(t[0]) - 1, stop, 0, after)
    assert lost is not None and lost.lost == 1


def test_a_publisher_a_few_ms_late_keeps_its_stamp_count():
    """A Python publisher loop on a loaded machine: each 50 Hz message 2.5 ms late on average
    (up to 10 ms). A slope fitted over the first few stamps followed their jitter and the grid
    drifted off the stream: a third of such streams had no stamp count, so a tail that never
    arrived was counted by nothing (tests/test_nodes_recorder_truth.py, the relay killed)."""
    for seed in range(20):
        rng = np.random.default_rng(seed)
        t = (T0 + np.arange(300) * ACT_P + rng.exponential(2.5e6, 300).clip(0, 10e6))
        t = t.astype(np.int64)
        count = count_from_stamps(np.delete(t, [100, 200, 250]), int(t[0]), int(t[-1]),
                                  int(t[0] - ACT_P), int(t[-1] + ACT_P))
        assert count is not None and count.lost == 3, seed
