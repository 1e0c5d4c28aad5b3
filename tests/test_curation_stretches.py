"""The frame-level curation form (curation.stretches): tiling, weights, round trip."""

import numpy as np
import pytest

from athena_ros.curation.stretches import DemoFrames, Stretch, frame_map, stretch, whole


def test_stretches_must_tile_the_demo():
    DemoFrames("d", 10, [Stretch(0, 4, True), Stretch(4, 10, False)])
    for bad in ([Stretch(0, 4, True), Stretch(5, 10, False)],  # gap
                [Stretch(0, 6, True), Stretch(4, 10, False)],  # overlap
                [Stretch(0, 4, True)],  # short of the end
                [Stretch(0, 0, True), Stretch(0, 10, True)]):  # empty
        with pytest.raises(ValueError):
            DemoFrames("d", 10, bad)


def test_weights_are_per_frame_in_the_unit_interval():
    with pytest.raises(ValueError):
        DemoFrames("d", 3, [Stretch(0, 3, True)], weights=[0.5, 1.2, 0.0])
    with pytest.raises(ValueError):
        DemoFrames("d", 3, [Stretch(0, 3, True)], weights=[0.5, 1.0])
    f = DemoFrames("d", 3, [Stretch(0, 3, True)], weights=[0.5, 1.0, 0.0])
    assert f.frame_weights().tolist() == [0.5, 1.0, 0.0]


def test_mask_time_range_and_round_trip():
    ts = np.arange(10, dtype=np.int64) * 20_000_000 + 5
    f = DemoFrames("d", 10, [stretch(0, 3, True, 0.1, ts), stretch(3, 7, False, -2.0, ts),
                             stretch(7, 10, True, 0.3, ts)], notes=["merged"])
    assert f.kept_mask().tolist() == [True] * 3 + [False] * 4 + [True] * 3
    assert f.frame_weights().sum() == 6
    assert (f.removed()[0].start_ns, f.removed()[0].end_ns) == (ts[3], ts[6])
    back = frame_map([f.to_dict()])["d"]
    assert back == f
    assert whole("e", 5, False).kept_mask().sum() == 0
    with pytest.raises(ValueError, match="malformed"):
        DemoFrames.from_dict({"episode_id": "d"})


def test_timesteps_file_round_trip(tmp_path):
    from athena_ros.curation.stretches import Timesteps

    t = Timesteps(["a", "b"], np.array([0, 2, 5]), np.arange(5.0), -np.arange(5.0))
    t.save(tmp_path / "t.npz")
    back = Timesteps.load(tmp_path / "t.npz")
    assert back.ids == ["a", "b"]
    local, cross = back.of("b")
    assert local.tolist() == [2.0, 3.0, 4.0] and cross.tolist() == [-2.0, -3.0, -4.0]
