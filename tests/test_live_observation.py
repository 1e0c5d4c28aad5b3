"""The live runner observes what the offline reader reads: policy_runner matches camera frames
to a state by the rule recordings are synchronized with, and its chunks are the core
executor's, so a policy sees and acts in the loop as it was trained and evaluated."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from athena_ros.episodes.observation import (
    IMAGE_TYPE,
    FrameBuffer,
    ObservationSpec,
    decode_image,
    image_stack,
    state_vector,
    sync_cameras,
)
from athena_ros.episodes.topics import LEFT_JOINT_NAMES, RIGHT_JOINT_NAMES
from athena_ros.policy.model import FlowMatchingPolicy
from athena_ros.policy.rollout import ChunkExecutor
from tests.policy_helpers import tiny_config
from tests.ros_required import require

MS = 1_000_000
SPEC = ObservationSpec(object_pose=False, cameras=("cam_high", "cam_low"), image_size=(6, 8),
                       tolerance_ms=30.0)
TOPICS = {c: f"/{c}/camera/color/image_rect_raw" for c in SPEC.cameras}


def _camera_stamps() -> dict[str, list[int]]:
    """cam_high every 33 ms with four frames dropped (samples there have no fresh frame);
    cam_low every 25 ms with a few ms of jitter."""
    rng = np.random.default_rng(7)
    high = [5 + 33 * k for k in range(19) if not 6 <= k <= 8]
    low = [12 + 25 * k + int(rng.integers(-3, 4)) for k in range(24)]
    return {"cam_high": [t * MS for t in high], "cam_low": [t * MS for t in low]}


def _events(stamps: dict[str, list[int]], clock: list[int]) -> list[tuple[int, int, str, int]]:
    """(arrival, order, what, stamp): frames at their stamp, states 8 ms after theirs (so
    frames newer than a state are already held when it arrives); the first cam_high frame
    after the drop (302 ms) arrives at 335 ms, after the 320 ms state, which waits for it."""
    events = [(t + (33 * MS if (c, t) == ("cam_high", 302 * MS) else 0), 0, c, t)
              for c, ts in stamps.items() for t in ts]
    events += [(t + 8 * MS, 1, "state", t) for t in clock]
    return sorted(events)


def test_policy_runner_observes_what_sync_cameras_reads_from_the_same_frames() -> None:
    require("rclpy")
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import Image, JointState

    from athena_ros.nodes.policy_runner import PolicyRunner
    from tests.rosgraph import ros_context

    def header(msg, t: int):
        msg.header.stamp = Time(sec=t // 10**9, nanosec=t % 10**9)
        return msg

    rng = np.random.default_rng(0)
    stamps = _camera_stamps()
    images = {c: {t: header(Image(height=10, width=12, encoding="rgb8", step=36,
                                  data=rng.integers(0, 256, 360, dtype=np.uint8).tobytes()), t)
                  for t in ts} for c, ts in stamps.items()}
    clock = [20 * MS * k for k in range(31)]
    qpos, qvel = rng.normal(size=(len(clock), 14)), rng.normal(size=(len(clock), 14))

    live: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    with ros_context() as context:
        runner = PolicyRunner(context=context)
        try:
            runner.spec = SPEC
            for _, _, what, t in _events(stamps, clock):
                if what == "state":
                    i = clock.index(t)
                    for key, names, cols in (("left", LEFT_JOINT_NAMES, slice(0, 7)),
                                             ("right", RIGHT_JOINT_NAMES, slice(7, 14))):
                        runner._on_state(key, header(JointState(
                            name=list(names), position=qpos[i, cols].tolist(),
                            velocity=qvel[i, cols].tolist()), t))
                else:
                    runner._on_image(what, False, images[what][t])
                if runner._state is not None and runner._state[0] not in live:
                    live[runner._state[0]] = runner._state[1], runner._state[2]
        finally:
            runner.destroy_node()

    tolerance = int(SPEC.tolerance_ms * 1e6)
    frames = {c: (np.array(ts), np.stack([decode_image(images[c][t], IMAGE_TYPE, TOPICS[c],
                                                       SPEC.image_size) for t in ts]))
              for c, ts in stamps.items()}
    sync = sync_cameras(np.array(clock), frames, tolerance, "offline")
    offline = image_stack(sync.images, SPEC, "offline")
    states = state_vector(qpos, qvel, None, SPEC, "offline")

    def fresh(t: int) -> bool:  # every camera has a frame at or before t, at most tol older
        return all(any(0 <= t - s <= tolerance for s in ts) for ts in stamps.values())

    expected = [t for t in clock[sync.start:sync.stop] if fresh(t)]
    assert sorted(live) == expected
    assert sum(sync.gaps.values()) > 0 and 300 * MS not in live  # the drop: no fresh frame
    assert 320 * MS in live  # waited for the late frame, as the reader matches it
    for t, (obs, pixels) in live.items():
        i = clock.index(t)
        np.testing.assert_array_equal(obs, states[i])
        np.testing.assert_array_equal(pixels, offline[i - sync.start])


def test_frame_buffer_keeps_stamp_order_and_its_depth() -> None:
    buffer = FrameBuffer(depth=3)
    for t in (10, 30, 20, 40):  # 20 arrives late; 10 is the oldest beyond the depth
        buffer.add("a", t, f"a{t}")
    buffer.add("a", 30, "a30'")  # a repeated stamp replaces the frame
    assert buffer.at(["a"], 35, 10) == ["a30'"]
    assert buffer.at(["a"], 25, 10) == ["a20"]
    assert buffer.at(["a"], 15, 10) is None  # 10 left the buffer; 20 is from the future
    assert buffer.at(["a"], 55, 10) is None  # 40 is older than the tolerance
    assert buffer.at(["a", "b"], 40, 10) is None  # no frame of b yet
    assert buffer.at([], 40, 10) == []
    buffer.clear()
    assert buffer.at(["a"], 40, 10) is None


def test_the_realtime_chunks_are_the_chunks_act_executes() -> None:
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(tiny_config(horizon=4, execute=3))
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(6, policy.config.obs_dim))
    acting = ChunkExecutor(policy, "lift_right", seed=5)
    actions = np.stack([acting.act(o) for o in obs])
    sampling = ChunkExecutor(policy, "lift_right", seed=5)
    chunks = np.concatenate([sampling.sample(obs[0])[:3], sampling.sample(obs[3])[:3]])
    assert chunks.dtype == np.float64 and chunks.shape == (6, 14)
    np.testing.assert_array_equal(actions, chunks)
    with pytest.raises(ValueError, match="execute"):
        ChunkExecutor(policy, "lift_right", execute=5)
