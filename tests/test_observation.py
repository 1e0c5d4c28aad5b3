"""Observation spec and camera images: decoding, resizing, nearest-stamp synchronization,
episodes with cameras, and the refusals of bad images and mismatched specs."""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image as PILImage

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import ATHENA, TopicMapping
from athena_ros.episodes.observation import (
    ObservationSpec,
    decode_image,
    latest,
    sync_cameras,
)
from athena_ros.episodes.reader import load_episodes, read_episode
from athena_ros.episodes.writer import TYPESTORE, EpisodeWriter

Image = TYPESTORE.types["sensor_msgs/msg/Image"]
Compressed = TYPESTORE.types["sensor_msgs/msg/CompressedImage"]
Header = TYPESTORE.types["std_msgs/msg/Header"]
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
RAW, JPEG = "/cam_high/camera/color/image_rect_raw", "/cam_wrist/image/compressed"
MAPPING = TopicMapping(name="athena_cams", state=ATHENA.state, action=ATHENA.action,
                       object_pose=ATHENA.object_pose, cameras=(RAW, JPEG))
SPEC = ObservationSpec(cameras=("cam_high", "cam_wrist"), image_size=(6, 8))


def _header(t_ns: int):
    return Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="cam")


def raw_msg(pixels: np.ndarray, encoding: str = "rgb8", t_ns: int = 0):
    h, w = pixels.shape[:2]
    return Image(header=_header(t_ns), height=h, width=w, encoding=encoding, is_bigendian=0,
                 step=pixels[0].size, data=np.ascontiguousarray(pixels).reshape(-1))


def jpeg_msg(pixels: np.ndarray, t_ns: int = 0, fmt: str = "PNG"):
    buf = io.BytesIO()
    PILImage.fromarray(pixels).save(buf, format=fmt)
    return Compressed(header=_header(t_ns), format=fmt.lower(),
                      data=np.frombuffer(buf.getvalue(), np.uint8))


def test_raw_encodings_decode_to_the_same_rgb():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
    size = (6, 8)
    for msg in (raw_msg(rgb), raw_msg(rgb[:, :, ::-1], "bgr8"),
                raw_msg(np.dstack([rgb, np.full((6, 8), 255, np.uint8)]), "rgba8")):
        np.testing.assert_array_equal(decode_image(msg, Image.__msgtype__, RAW, size), rgb)
    mono = decode_image(raw_msg(rgb[:, :, 0].copy(), "mono8"), Image.__msgtype__, RAW, size)
    assert mono.shape == (6, 8, 3) and (mono == rgb[:, :, :1]).all()
    png = decode_image(jpeg_msg(rgb), Compressed.__msgtype__, JPEG, size)
    np.testing.assert_array_equal(png, rgb)  # lossless


def test_images_are_resized_and_row_padding_is_dropped():
    big = np.zeros((12, 16, 3), np.uint8)
    big[:, 8:] = 200
    small = decode_image(raw_msg(big), Image.__msgtype__, RAW, (6, 8))
    assert small.shape == (6, 8, 3) and small[:, :3].max() == 0 and small[:, 5:].min() == 200
    padded = raw_msg(big)
    padded.step, padded.data = 16 * 3 + 4, np.zeros(12 * (16 * 3 + 4), np.uint8)
    assert decode_image(padded, Image.__msgtype__, RAW, (12, 16)).max() == 0


def test_bad_images_are_refused_naming_topic_and_encoding():
    pixels = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(EpisodeError, match=f"{RAW}: image encoding '16UC1'"):
        decode_image(raw_msg(pixels, "16UC1"), Image.__msgtype__, RAW, (4, 4))
    short = raw_msg(pixels)
    short.data = short.data[:10]
    with pytest.raises(EpisodeError, match="has 10 bytes"):
        decode_image(short, Image.__msgtype__, RAW, (4, 4))
    broken = jpeg_msg(pixels)
    broken.data = broken.data[:20]
    with pytest.raises(EpisodeError, match=f"{JPEG}: compressed image .* does not decode"):
        decode_image(broken, Compressed.__msgtype__, JPEG, (4, 4))


def test_latest_frame_at_or_before_and_the_window_where_every_camera_has_data():
    idx, age = latest(np.array([100, 200, 300]), np.array([100, 149, 251, 400]))
    assert idx.tolist() == [0, 0, 1, 2] and age.tolist() == [0, 49, 51, 100]
    clock = np.arange(0, 1000, 100)
    frames = {"a": (np.array([210, 480, 520, 890]), np.arange(4)),
              "b": (np.array([0, 300, 600, 900]), np.arange(4))}
    sync = sync_cameras(clock, frames, 30, "ep")
    assert (sync.start, sync.stop) == (3, 10)  # 'a' starts at 210: samples 0, 100, 200 dropped
    assert sync.images["a"].tolist() == [0, 0, 1, 2, 2, 2, 3]  # never a frame from the future
    assert sync.gaps == {"a": 5, "b": 4}  # samples whose frame is older than 30 ns
    with pytest.raises(EpisodeError, match="do not overlap"):
        sync_cameras(clock, {"a": (np.array([5000]), np.arange(1))}, 30, "ep")
    with pytest.raises(EpisodeError, match="camera a: the stamp of frame 2 does not increase"):
        sync_cameras(clock, {"a": (np.array([0, 50, 50]), np.arange(3))}, 30, "ep")


def write_bag(root: Path, name: str, *, cameras=(RAW, JPEG), start_ns=0, broken_at=None,
              length: int = 12) -> Path:
    """An ATHENA-layout demo with camera frames every 33 ms; frame k encodes k in its pixels."""
    w = EpisodeWriter(root.parent, root.name, name, kind=F.KIND_DEMO, task="lift_right").open()
    rng = np.random.default_rng(len(name))
    events = []
    for t in range(length):
        events.append((t * 20_000_000, "step", t))
    for k, c_ns in enumerate(range(start_ns, length * 20_000_000, 33_000_000)):
        for topic in cameras:
            events.append((c_ns, topic, k))
    for t_ns, what, k in sorted(events, key=lambda e: (e[0], e[1] != "step")):
        if what == "step":
            w.write_step(t_ns, rng.normal(size=14), np.zeros(14), rng.normal(size=14),
                         np.array([0, 0, 0.1, 1, 0, 0, 0]))
            continue
        pixels = np.full((12, 16, 3), 10 * k, np.uint8)
        if what == RAW:
            msg, kind = raw_msg(pixels, t_ns=t_ns), Image.__msgtype__
        else:
            msg, kind = jpeg_msg(pixels, t_ns), Compressed.__msgtype__
            if k == broken_at:
                msg.data = msg.data[:16]
        w.write_raw(what, kind, TYPESTORE.serialize_cdr(msg, kind), t_ns)
    return w.close()


def test_episode_images_are_synchronized_by_nearest_stamp(tmp_path: Path, caplog):
    root = tmp_path / "cams"
    path = write_bag(root, "ep_a", start_ns=50_000_000)
    with caplog.at_level(logging.WARNING, logger="athena_ros.episodes.reader"):
        ep = read_episode(path, MAPPING, spec=SPEC)
    # samples at 0 and 20 ms precede the first frame (50 ms): dropped
    assert ep.timestamps_ns[0] == 60_000_000 and ep.length == 9
    stack = ep.image_stack(SPEC)
    assert stack.shape == (9, 2, 3, 6, 8) and stack.dtype == np.uint8
    frame_times = np.arange(50_000_000, 240_000_000, 33_000_000)
    expect = (np.searchsorted(frame_times, ep.timestamps_ns, side="right") - 1) * 10
    np.testing.assert_array_equal(stack[:, 0, 0, 0, 0], expect)
    np.testing.assert_array_equal(stack[:, 1, 0, 0, 0], expect)
    assert ep.state(SPEC).shape == (9, 35) and ep.sync_gaps == {"cam_high": 1, "cam_wrist": 1}
    assert "kept samples 3..12 of 12" in caplog.text
    plain = read_episode(path)  # without a camera spec the bag reads as before
    assert plain.length == 12 and not plain.images


def test_camera_missing_or_undecodable_skips_that_episode_only(tmp_path: Path):
    root = tmp_path / "cams"
    write_bag(root, "ep_good")
    write_bag(root, "ep_nocam", cameras=(RAW,))
    write_bag(root, "ep_broken", broken_at=3)
    episodes, bad = load_episodes(root, mapping=MAPPING, spec=SPEC)
    assert [e.episode_id for e in episodes] == ["ep_good"]
    reasons = {b.episode_id: b.error for b in bad}
    assert JPEG in reasons["ep_nocam"] and "missing topic" in reasons["ep_nocam"]
    assert "does not decode" in reasons["ep_broken"] and JPEG in reasons["ep_broken"]


def test_spec_parse_and_round_trip():
    spec = ObservationSpec.parse("images", MAPPING.cameras, True, (6, 8))
    assert spec.cameras == ("cam_high", "cam_wrist") and not spec.object_pose
    assert spec.state_dim == 28 and "cam_high,cam_wrist at 6x8" in spec.describe()
    assert ObservationSpec.from_dict(spec.to_dict()) == spec
    assert ObservationSpec.parse("images+state", MAPPING.cameras, True).object_pose
    with pytest.raises(ValueError, match="object pose"):
        ObservationSpec.parse("state", (), False)
    with pytest.raises(ValueError, match="lists none"):
        ObservationSpec.parse("images", (), False)
    with pytest.raises(ValueError, match="unknown part"):
        ObservationSpec.parse("lidar", (), False)
