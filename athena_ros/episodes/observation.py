"""The observation spec: what a policy sees, resolved through a topic mapping.

Proprioception (the 14 joint positions, optionally the 14 velocities) always; the object pose
(xyz + quaternion wxyz) only where a topic provides it (simulator, motion capture, tags);
images from named cameras, converted to RGB and resized to ``image_size``. A camera's name is
the first segment of its topic (``/cam_high/camera/color/image_rect_raw`` -> ``cam_high``).
Images are synchronized to the control samples by the nearest stamp at or before the sample
(never a frame from the future: the frame a live policy would have had), at most
``tolerance_ms`` old; samples before a camera's first frame or more than the tolerance after
its last are dropped, and samples whose frame is older than the tolerance are counted per
episode. A live sample (:class:`FrameBuffer`) is matched by the same rule and waits while a
camera has no fresh frame.

The spec travels with a policy checkpoint; a dataset read with another spec is refused.
No rclpy, no torch.
"""

from __future__ import annotations

import bisect
import io
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from athena_ros.episodes.errors import EpisodeError

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
#: Raw encodings read (channels, channel order to RGB); anything else is refused by name.
ENCODINGS: dict[str, tuple[int, tuple[int, ...]]] = {
    "rgb8": (3, (0, 1, 2)),
    "bgr8": (3, (2, 1, 0)),
    "rgba8": (4, (0, 1, 2)),
    "bgra8": (4, (2, 1, 0)),
    "mono8": (1, (0, 0, 0)),
    "8UC1": (1, (0, 0, 0)),
    "8UC3": (3, (0, 1, 2)),
}


#: LeRobot's camera feature keys: ``observation.images.cam_high`` is camera ``cam_high``.
LEROBOT_CAMERA_PREFIX = "observation.images."


def camera_name(topic: str) -> str:
    """``/cam_high/camera/color/image_rect_raw`` -> ``cam_high``; a LeRobot camera key
    ``observation.images.cam_high`` -> ``cam_high``."""
    if topic.startswith(LEROBOT_CAMERA_PREFIX) and len(topic) > len(LEROBOT_CAMERA_PREFIX):
        return topic[len(LEROBOT_CAMERA_PREFIX):]
    parts = [p for p in topic.split("/") if p]
    if not parts:
        raise ValueError(f"camera topic {topic!r} has no name")
    return parts[0]


@dataclass(frozen=True)
class ObservationSpec:
    """What the policy observes; stored in the checkpoint's config.json."""

    qvel: bool = field(default=True, metadata={"help": "include the 14 joint velocities"})
    object_pose: bool = field(
        default=True, metadata={"help": "include the object pose (needs a pose topic)"}
    )
    cameras: tuple[str, ...] = field(
        default=(), metadata={"help": "camera names, in the order the encoder sees them"}
    )
    image_size: tuple[int, int] = field(
        default=(24, 32), metadata={"help": "(height, width) every image is resized to"}
    )
    tolerance_ms: float = field(
        default=30.0,
        metadata={"help": "largest age (sample stamp - frame stamp) of a synchronized frame"},
    )

    def __post_init__(self) -> None:
        h, w = self.image_size
        if h < 4 or w < 4:
            raise ValueError(f"image_size must be at least 4 x 4, got {self.image_size}")
        if self.tolerance_ms <= 0:
            raise ValueError("tolerance_ms must be positive")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"duplicate camera in {self.cameras}")

    @property
    def state_dim(self) -> int:
        """Length of the state vector: 14 + 14 (qvel) + 7 (object pose)."""
        return 14 + 14 * self.qvel + 7 * self.object_pose

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {**d, "cameras": list(self.cameras), "image_size": list(self.image_size)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ObservationSpec:
        known = set(cls.__dataclass_fields__)
        if unknown := set(data) - known:
            raise ValueError(f"unknown observation spec keys {sorted(unknown)}")
        d = dict(data)
        if "cameras" in d:
            d["cameras"] = tuple(str(c) for c in d["cameras"])
        if "image_size" in d:
            d["image_size"] = tuple(int(v) for v in d["image_size"])
        return cls(**d)

    def describe(self) -> str:
        """One line: ``qpos+qvel+object_pose (35-D), cameras cam_high@24x32``."""
        parts = ["qpos"] + ["qvel"] * self.qvel + ["object_pose"] * self.object_pose
        text = f"{'+'.join(parts)} ({self.state_dim}-D)"
        if self.cameras:
            h, w = self.image_size
            text += f", cameras {','.join(self.cameras)} at {h}x{w}"
        return text

    def same_inputs(self, other: ObservationSpec) -> bool:
        """True when both specs give the policy the same inputs (tolerance aside)."""
        return (self.qvel, self.object_pose, self.cameras, self.image_size) == (
            other.qvel, other.object_pose, other.cameras, other.image_size)

    @classmethod
    def parse(cls, text: str, mapping_cameras: Sequence[str], has_object_pose: bool,
              image_size: tuple[int, int] = (24, 32)) -> ObservationSpec:
        """``--obs``: ``proprio`` | ``state`` (proprio + object pose) | ``images`` (proprio +
        every camera of the mapping), joined with ``+`` (``images+state``)."""
        words = set(text.replace(",", "+").split("+"))
        if unknown := words - {"proprio", "state", "images"}:
            raise ValueError(f"--obs: unknown part(s) {sorted(unknown)}; "
                             "use proprio, state or images, joined with +")
        if "state" in words and not has_object_pose:
            raise ValueError("--obs state needs an object pose topic, and the mapping has none")
        cameras = tuple(camera_name(t) for t in mapping_cameras) if "images" in words else ()
        if "images" in words and not cameras:
            raise ValueError("--obs images needs cameras, and the mapping lists none")
        return cls(object_pose="state" in words, cameras=cameras, image_size=image_size)


def default_spec(has_object_pose: bool) -> ObservationSpec:
    """The spec of a policy trained without ``--obs``: the state where a pose topic exists."""
    return ObservationSpec(object_pose=has_object_pose)


def spec_mismatch(expected: ObservationSpec, found: ObservationSpec, where: str) -> str:
    """The refusal message naming both specs."""
    return (f"{where}: the checkpoint observes {expected.describe()}, the dataset provides "
            f"{found.describe()}; train a checkpoint with this data's observations "
            "(`athena-ros train --obs ...`) or read the bags with the checkpoint's spec")


# ---- images ------------------------------------------------------------------------------
def resize(pixels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) uint8 -> (H, W, 3) uint8, bilinear with antialiasing (Pillow)."""
    from PIL import Image as PILImage

    h, w = size
    if pixels.shape[:2] == (h, w):
        return np.ascontiguousarray(pixels)
    img = PILImage.fromarray(np.ascontiguousarray(pixels), mode="RGB")
    return np.asarray(img.resize((w, h), PILImage.Resampling.BILINEAR), dtype=np.uint8)


def raw_pixels(height: int, width: int, encoding: str, step: int, data: Any,
               topic: str) -> np.ndarray:
    """The RGB pixels of a ``sensor_msgs/Image``; refuses unknown encodings and bad sizes."""
    if encoding not in ENCODINGS:
        raise EpisodeError(
            f"{topic}: image encoding {encoding!r} is not read (known: {', '.join(ENCODINGS)})")
    channels, order = ENCODINGS[encoding]
    buf = np.frombuffer(bytes(data) if not isinstance(data, np.ndarray) else data.tobytes(),
                        dtype=np.uint8)
    if height <= 0 or width <= 0 or step < width * channels or len(buf) < step * height:
        raise EpisodeError(
            f"{topic}: {encoding} image of {height}x{width}, step {step}, has {len(buf)} bytes")
    rows = buf[: step * height].reshape(height, step)[:, : width * channels]
    return rows.reshape(height, width, channels)[:, :, list(order)]


def compressed_pixels(fmt: str, data: Any, topic: str) -> np.ndarray:
    """The RGB pixels of a ``sensor_msgs/CompressedImage`` (JPEG, PNG, ...)."""
    from PIL import Image as PILImage

    raw = bytes(data) if not isinstance(data, np.ndarray) else data.tobytes()
    try:
        with PILImage.open(io.BytesIO(raw)) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except Exception as exc:  # Pillow raises many kinds on damaged data
        raise EpisodeError(
            f"{topic}: compressed image ({fmt or 'no format'}) does not decode: {exc}"
        ) from None


def decode_image(msg: Any, msgtype: str, topic: str, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 of an Image / CompressedImage message, resized to ``size``."""
    if msgtype == IMAGE_TYPE:
        pixels = raw_pixels(int(msg.height), int(msg.width), str(msg.encoding), int(msg.step),
                            msg.data, topic)
    elif msgtype == COMPRESSED_IMAGE_TYPE:
        pixels = compressed_pixels(str(msg.format), msg.data, topic)
    else:
        raise EpisodeError(f"{topic}: type {msgtype} is not an image "
                           f"({IMAGE_TYPE} or {COMPRESSED_IMAGE_TYPE})")
    return resize(pixels, size)


# ---- synchronization ---------------------------------------------------------------------
@dataclass(frozen=True)
class CameraSync:
    """Images aligned to a sample clock: the kept sample window and the late samples."""

    start: int  # first kept sample
    stop: int  # one past the last kept sample
    images: dict[str, np.ndarray]  # camera -> (stop - start, H, W, 3) uint8
    gaps: dict[str, int]  # camera -> kept samples whose frame is older than the tolerance


def latest(stamps: np.ndarray, clock: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the latest message at or before each clock time and its age (ns); clock
    times before the first message get index 0 and a negative age."""
    idx = np.clip(np.searchsorted(stamps, clock, side="right") - 1, 0, None)
    return idx, clock - stamps[idx]


def newest_frames(stamps: Mapping[str, np.ndarray], clock: np.ndarray,
                  tolerance_ns: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per camera, the index of its newest frame at or before each ``clock`` time and whether
    that frame is fresh: it exists and is at most ``tolerance_ns`` older than the sample.

    The one matching rule of recorded (:func:`sync_cameras`) and live (:class:`FrameBuffer`)
    observations, so a policy sees in the loop the frames it was trained on. ``stamps`` per
    camera increase.
    """
    matched = {}
    for name, s in stamps.items():
        idx, age = latest(s, clock)
        matched[name] = idx, (age >= 0) & (age <= tolerance_ns)
    return matched


class FrameBuffer:
    """The last ``depth`` frames of each camera as they arrive, for a live sample.

    Frames are kept in stamp order (a frame that arrives late is slotted in; one with a stamp
    already held replaces it), and :meth:`at` matches a sample stamp with
    :func:`newest_frames`, the rule :func:`sync_cameras` applies to a recording.
    """

    def __init__(self, depth: int = 8) -> None:
        if depth < 1:
            raise ValueError("depth must be at least 1")
        self.depth = depth
        self._frames: dict[str, list[tuple[int, Any]]] = {}

    def add(self, camera: str, stamp: int, frame: Any) -> None:
        """Hold ``frame`` (anything: a message, pixels) of ``camera`` stamped ``stamp`` (ns)."""
        held = self._frames.setdefault(camera, [])
        i = bisect.bisect_left(held, stamp, key=lambda f: f[0])
        if i < len(held) and held[i][0] == stamp:
            held[i] = (stamp, frame)
        else:
            held.insert(i, (stamp, frame))
        del held[: max(0, len(held) - self.depth)]

    def at(self, cameras: Sequence[str], stamp: int, tolerance_ns: int) -> list[Any] | None:
        """The frames of ``cameras`` (in that order) a sample at ``stamp`` sees, or None while
        some camera has no frame at or before it within ``tolerance_ns``."""
        if any(not self._frames.get(c) for c in cameras):
            return None
        stamps = {c: np.array([f[0] for f in self._frames[c]], dtype=np.int64) for c in cameras}
        matched = newest_frames(stamps, np.array([stamp], dtype=np.int64), tolerance_ns)
        if not all(fresh[0] for _, fresh in matched.values()):
            return None
        return [self._frames[c][int(matched[c][0][0])][1] for c in cameras]

    def clear(self) -> None:
        self._frames.clear()


def sync_cameras(clock: np.ndarray, frames: Mapping[str, tuple[np.ndarray, np.ndarray]],
                 tolerance_ns: int, where: str) -> CameraSync:
    """Align each camera's ``(stamps, images)`` to ``clock``: the nearest frame at or before
    each sample.

    Samples outside ``[first frame, last frame + tol]`` of any camera are dropped (no sample
    without every stream, no frame from the future); raises when no sample is left. Stamps
    that go backwards or repeat are refused naming the camera and the frame index.
    """
    lo, hi = clock[0], clock[-1]
    for name, (stamps, _) in frames.items():
        if (bad := np.flatnonzero(np.diff(stamps) <= 0)).size:
            raise EpisodeError(f"{where}: camera {name}: the stamp of frame {int(bad[0]) + 1} "
                               "does not increase (it goes back or repeats)")
        lo, hi = max(lo, stamps[0]), min(hi, stamps[-1] + tolerance_ns)
    start, stop = int(np.searchsorted(clock, lo)), int(np.searchsorted(clock, hi, "right"))
    if start >= stop:
        raise EpisodeError(f"{where}: the cameras and the samples do not overlap in time")
    matched = newest_frames({name: stamps for name, (stamps, _) in frames.items()},
                            clock[start:stop], tolerance_ns)
    images = {name: frames[name][1][idx] for name, (idx, _) in matched.items()}
    gaps = {name: int((~fresh).sum()) for name, (_, fresh) in matched.items()}
    return CameraSync(start, stop, images, gaps)


def state_vector(qpos: np.ndarray, qvel: np.ndarray, object_pose: np.ndarray | None,
                 spec: ObservationSpec, where: str) -> np.ndarray:
    """(T, spec.state_dim): concat(qpos, [qvel], [object pose])."""
    parts = [qpos] + [qvel] * spec.qvel
    if spec.object_pose:
        if object_pose is None:
            raise EpisodeError(f"{where}: the observation needs an object pose; none is recorded")
        parts.append(object_pose)
    return np.concatenate(parts, axis=-1)


def image_stack(images: Mapping[str, np.ndarray], spec: ObservationSpec,
                where: str) -> np.ndarray:
    """(T, n_cam, 3, H, W) uint8 in ``spec.cameras`` order (channels first, for the encoder)."""
    missing = [c for c in spec.cameras if c not in images]
    if missing:
        raise EpisodeError(f"{where}: no images of camera(s) {', '.join(missing)}")
    stack = np.stack([images[c] for c in spec.cameras], axis=1)
    if stack.shape[2:4] != tuple(spec.image_size):
        raise EpisodeError(f"{where}: images are {stack.shape[2:4]}, the spec wants "
                           f"{tuple(spec.image_size)}")
    return np.ascontiguousarray(stack.transpose(0, 1, 4, 2, 3))
