"""The segmenter (curation.segment) on hand-computed cases: a planted pause is found, a stretch
shorter than the chunk is merged into its neighbours with a note, rho is the share of frames
removed (or of weight taken away) exactly, and the frame utility's normalization."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.curation.segment import (
    SegmentParams,
    frame_utility,
    n_removed,
    segment,
    smooth,
    weigh,
)
from athena_ros.curation.stretches import Timesteps


def _spans(frames, kept: bool) -> list[tuple[int, int]]:
    return [(s.start, s.stop) for s in frames.stretches if s.kept == kept]


def test_smoothing_is_a_centred_mean_shortened_at_the_ends() -> None:
    np.testing.assert_allclose(smooth(np.array([0, 0, 3, 0, 0.0]), 3), [0, 1, 1, 1, 0])
    np.testing.assert_allclose(smooth(np.array([3, 0, 0, 0, 6.0]), 3), [1.5, 1, 0, 2, 3])
    np.testing.assert_allclose(smooth(np.array([1, 2.0]), 1), [1, 2])


def test_a_planted_pause_is_found_with_its_time_range() -> None:
    rng = np.random.default_rng(3)
    util = {f"d{k}": 0.05 * rng.standard_normal(60) for k in range(4)}
    util["d1"][20:36] = -5.0  # the pause: 16 frames strongly against the rollouts' returns
    times = {e: 1_000 + 20_000_000 * np.arange(60, dtype=np.int64) for e in util}
    # 16 of 240 frames; smoothed over 5 frames the dip's 16 lowest are exactly frames 20..35
    out = segment(util, 16 / 240, SegmentParams(smooth=5, min_length=8), times)
    assert _spans(out["d1"], kept=False) == [(20, 36)]
    assert _spans(out["d1"], kept=True) == [(0, 20), (36, 60)]
    assert all(_spans(out[e], kept=False) == [] for e in ("d0", "d2", "d3"))
    pause = out["d1"].removed()[0]
    assert (pause.start_ns, pause.end_ns) == (1_000 + 20 * 20_000_000, 1_000 + 35 * 20_000_000)
    assert pause.score < -4 < 0 < out["d1"].kept()[0].score + 1  # its mean smoothed utility
    assert out["d1"].notes == []


def test_a_kept_gap_shorter_than_the_chunk_is_merged_into_the_removed_stretches() -> None:
    u = np.zeros(40)
    u[5:15], u[15:18], u[18:28] = -3.0, 1.0, -3.0  # two harmful blocks, a 3-frame gap
    p = SegmentParams(smooth=1, min_length=5)
    out = segment({"d": u}, 23 / 40, p)["d"]  # the blocks and the gap: 23 frames
    assert _spans(out, kept=False) == [(5, 28)]
    assert out.notes == ["kept stretch [15, 18) shorter than the minimum 5 frames: removed "
                         "with the frames beside"]
    # with a chunk of 1 the gap stays kept: the merge is the chunk rule's doing
    one = segment({"d": u}, 20 / 40, SegmentParams(smooth=1, min_length=1))["d"]
    assert _spans(one, kept=False) == [(5, 15), (18, 28)] and one.notes == []
    # merge_gap merges a gap the chunk allows
    gap = segment({"d": u}, 23 / 40, SegmentParams(smooth=1, min_length=2, merge_gap=4))["d"]
    assert _spans(gap, kept=False) == [(5, 28)]
    assert gap.notes == ["kept gap [15, 18) shorter than merge_gap 4: removed with the "
                         "stretches beside"]


def test_a_removed_stretch_shorter_than_the_chunk_is_dropped_with_a_note() -> None:
    u = np.zeros(40)
    u[10:13], u[25:35] = -3.0, -2.0  # a 3-frame dip, below the chunk of 5; a 10-frame stretch
    out = segment({"d": u}, 10 / 40, SegmentParams(smooth=1, min_length=5))["d"]
    assert _spans(out, kept=False) == [(25, 35)]
    assert _spans(out, kept=True) == [(0, 25), (35, 40)]
    assert out.notes == ["removed stretch [10, 13) shorter than the minimum 5 frames: kept "
                         "with the frames beside"]


def test_a_demo_shorter_than_the_chunk_is_one_stretch() -> None:
    u = {"short": np.array([-5.0, -5.0, -5.0, 1.0]), "long": np.zeros(12)}
    out = segment(u, 3 / 16, SegmentParams(smooth=1, min_length=6))
    assert [(s.start, s.stop, s.kept) for s in out["short"].stretches] == [(0, 4, False)]
    assert "fewer than the minimum stretch (6): removed whole" in out["short"].notes[0]


@pytest.mark.parametrize("ratio", [0.0, 0.1, 0.25, 0.5])
def test_rho_is_the_share_of_frames_removed_exactly(ratio: float) -> None:
    rng = np.random.default_rng(11)
    util = {f"d{k}": rng.standard_normal(int(rng.integers(30, 80))) for k in range(7)}
    n = sum(len(u) for u in util.values())
    params = SegmentParams(smooth=5, min_length=8, merge_gap=4)
    warnings: list[str] = []
    out = segment(util, ratio, params, warnings=warnings)
    removed = sum(int((~f.kept_mask()).sum()) for f in out.values())
    assert removed == n_removed(n, ratio) == int(np.floor(ratio * n + 0.5)) and warnings == []
    for f in out.values():
        assert f.frames == len(util[f.episode_id])
        assert len(f.stretches) == 1 or all(s.length >= 8 for s in f.stretches)
        assert len(f.notes) <= 3  # one line per kind of merge, however many stretches


def test_without_smoothing_or_a_chunk_the_lowest_frames_are_removed() -> None:
    rng = np.random.default_rng(5)
    util = {f"d{k}": rng.standard_normal(25) for k in range(4)}
    out = segment(util, 0.3, SegmentParams(smooth=1, min_length=1))
    flat = np.concatenate([util[e] for e in sorted(util)])
    lowest = set(np.argsort(flat)[:30].tolist())  # floor(0.3 * 100 + 1/2)
    got = {25 * k + t for k, e in enumerate(sorted(util))
           for t in np.flatnonzero(~out[e].kept_mask())}
    assert got == lowest


@pytest.mark.parametrize("ratio", [0.0, 0.05, 0.3, 0.7])
def test_weights_take_away_rho_of_the_weight_monotonically(ratio: float) -> None:
    rng = np.random.default_rng(2)
    util = {f"d{k}": rng.standard_normal(int(rng.integers(20, 50))) for k in range(5)}
    util["d2"][5:15] = -6.0
    params = SegmentParams(smooth=3, weight_ramp=0.5)
    out = weigh(util, ratio, params)
    w = np.concatenate([out[e].frame_weights() for e in sorted(util)])
    assert (w >= 0).all() and (w <= 1).all()
    assert (1 - w).sum() / len(w) == pytest.approx(ratio, abs=1e-12)
    z = np.concatenate([smooth(util[e], 3) for e in sorted(util)])
    order = np.argsort(z, kind="stable")
    assert (np.diff(w[order]) >= -1e-12).all()  # a monotone map of the smoothed utility
    if ratio >= 0.05:
        assert (out["d2"].frame_weights()[6:14] == 0).all()  # the planted stretch first
    assert all(len(f.stretches) == 1 and f.stretches[0].kept for f in out.values())


def test_frame_utility_is_each_frames_influence_scaled_per_term() -> None:
    # demo a (H=2): local contributions [1, -1] / 2 -> frame influences [1, -1]; demo b (H=1)
    ts = Timesteps(["a", "b"], np.array([0, 2, 3]), np.array([0.5, -0.5, 1.0]),
                   np.array([2.0, 0.0, -4.0]))
    local = np.array([1.0, -1.0, 1.0])  # H_i * local_t, RMS 1
    cross = np.array([4.0, 0.0, -4.0])  # H_i * cross_t, RMS sqrt(32 / 3)
    mii = frame_utility(ts, ["a", "b"], "mii")
    expect = local + cross / np.sqrt(32 / 3)
    np.testing.assert_allclose(np.concatenate([mii["a"], mii["b"]]), expect)
    cupid = frame_utility(ts, ["a", "b"], "local")
    np.testing.assert_allclose(np.concatenate([cupid["a"], cupid["b"]]), local)
    both = local + cross
    glob = frame_utility(ts, ["a", "b"], "global")
    np.testing.assert_allclose(np.concatenate([glob["a"], glob["b"]]),
                               both / np.sqrt(np.mean(both**2)))
    one = Timesteps(["a"], np.array([0, 2]), np.array([0.5, -0.5]), np.zeros(2))
    np.testing.assert_allclose(frame_utility(one, ["a"], "mii")["a"], [1.0, -1.0])
    with pytest.raises(ValueError, match="smooth >= 1"):
        SegmentParams(smooth=0)
