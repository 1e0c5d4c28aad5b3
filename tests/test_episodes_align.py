"""The generic stream alignment of the reader: window, nearest stamp, checks."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.episodes import EpisodeError
from athena_ros.episodes.align import Stream, align, check_stamps


def test_align_is_generic_over_streams() -> None:
    clock = Stream("/clock", np.arange(10) * 100)
    cam = Stream("/camera", np.arange(0, 1000, 300))  # a slower stream
    late = Stream("/late", np.arange(400, 1000, 50))
    al = align(clock, [cam, late], "x")
    np.testing.assert_array_equal(np.flatnonzero(al.keep), [4, 5, 6, 7, 8, 9])  # /late's
    np.testing.assert_array_equal(al.index["/camera"], [1, 2, 2, 2, 3, 3])  # nearest
    np.testing.assert_array_equal(late.stamps[al.index["/late"]], [400, 500, 600, 700, 800, 900])
    assert al.trimmed_ns == (400, 0)
    with pytest.raises(EpisodeError, match=r"/gap has no message within .* clock sample 4"):
        align(clock, [Stream("/gap", np.array([0, 100, 200, 300, 800, 900]))], "x")
    with pytest.raises(EpisodeError, match="no time where every stream has data"):
        align(clock, [Stream("/a", np.array([0, 100])), Stream("/b", np.array([800, 900]))], "x")
    with pytest.raises(EpisodeError, match="stream /s: the time of sample 2 goes back"):
        check_stamps(Stream("/s", np.array([0, 10, 5])), "x", 10**9)
