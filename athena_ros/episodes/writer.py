"""The one episode bag writer of the project (rosbag2 version 9, MCAP storage).

Used incrementally by the recorder node (``write_raw`` with CDR bytes as they arrive, ``flush``
to make them crash-safe) and in one go by the simulator CLI (``write_episode`` from numpy
arrays). Storage is :class:`~athena_ros.episodes.mcap_bag.BagFile` (the mcap library's writer).
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike
from rosbags.interfaces import Qos
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import episode_dir, validate_name
from athena_ros.episodes.labels import label_facts
from athena_ros.episodes.mcap_bag import BagFile
from athena_ros.episodes.topics import (
    ACTION,
    DEFAULT_QOS,
    IMAGE_TYPE,
    JOINT_NAMES,
    JOINT_STATE_TYPE,
    LEFT_JOINT_NAMES,
    LEFT_JOINT_STATES,
    OBJECT_POSE,
    POSE_STAMPED_TYPE,
    RIGHT_JOINT_NAMES,
    RIGHT_JOINT_STATES,
    WORLD_FRAME,
    camera_topic,
    reliable_qos,
    sensor_data_qos,
)

log = logging.getLogger(__name__)

#: Standard ROS 2 Jazzy message types (sensor_msgs, geometry_msgs, ...).
TYPESTORE: Typestore = get_typestore(Stores.ROS2_JAZZY)


def _stamp(ts: Typestore, timestamp_ns: int) -> Any:
    time_cls = ts.types["builtin_interfaces/msg/Time"]
    return time_cls(
        sec=int(timestamp_ns // 1_000_000_000), nanosec=int(timestamp_ns % 1_000_000_000)
    )


def _header(ts: Typestore, timestamp_ns: int, frame_id: str) -> Any:
    return ts.types["std_msgs/msg/Header"](stamp=_stamp(ts, timestamp_ns), frame_id=frame_id)


def joint_state_cdr(
    names: Sequence[str],
    position: np.ndarray,
    timestamp_ns: int,
    velocity: np.ndarray | None = None,
    effort: np.ndarray | None = None,
) -> bytes:
    """CDR bytes of a ``sensor_msgs/msg/JointState`` (empty velocity/effort when not given)."""
    ts = TYPESTORE
    empty = np.zeros(0, dtype=np.float64)
    msg = ts.types[JOINT_STATE_TYPE](
        header=_header(ts, timestamp_ns, ""),
        name=list(names),
        position=np.asarray(position, dtype=np.float64).reshape(-1),
        velocity=empty if velocity is None else np.asarray(velocity, np.float64).reshape(-1),
        effort=empty if effort is None else np.asarray(effort, np.float64).reshape(-1),
    )
    return bytes(ts.serialize_cdr(msg, JOINT_STATE_TYPE))


def pose_stamped_cdr(pose: np.ndarray, timestamp_ns: int, frame_id: str = WORLD_FRAME) -> bytes:
    """CDR bytes of a ``geometry_msgs/msg/PoseStamped`` from ``pose`` = xyz + quaternion wxyz."""
    ts = TYPESTORE
    p = np.asarray(pose, dtype=np.float64).reshape(7)
    msg = ts.types[POSE_STAMPED_TYPE](
        header=_header(ts, timestamp_ns, frame_id),
        pose=ts.types["geometry_msgs/msg/Pose"](
            position=ts.types["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=ts.types["geometry_msgs/msg/Quaternion"](x=p[4], y=p[5], z=p[6], w=p[3]),
        ),
    )
    return bytes(ts.serialize_cdr(msg, POSE_STAMPED_TYPE))


def image_cdr(pixels: np.ndarray, timestamp_ns: int, frame_id: str) -> bytes:
    """CDR bytes of a ``sensor_msgs/msg/Image`` (rgb8) of ``pixels`` (H, W, 3) uint8."""
    ts = TYPESTORE
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"expected (H, W, 3) RGB pixels, got shape {pixels.shape}")
    h, w = pixels.shape[:2]
    msg = ts.types[IMAGE_TYPE](
        header=_header(ts, timestamp_ns, frame_id), height=h, width=w, encoding="rgb8",
        is_bigendian=0, step=w * 3, data=pixels.reshape(-1),
    )
    return bytes(ts.serialize_cdr(msg, IMAGE_TYPE))


class EpisodeWriter:
    """Write one episode bag ``<bag_root>/<dataset>/<episode_id>/`` incrementally.

    ``open()``, then any number of ``write_raw`` / ``write_step`` calls in time order, then
    ``close()`` (writes metadata.yaml with the episode facts in ``custom_data``) or ``abort()``
    (removes the directory). As a context manager it closes on success and aborts on error.
    Connections are created on first use of a topic, with its QoS in the channel metadata.
    """

    def __init__(
        self,
        bag_root: Path | str,
        dataset: str,
        episode_id: str,
        *,
        kind: str,
        task: str,
        ground_truth: Mapping[str, Any] | None = None,
        typestore: Typestore | None = None,
    ) -> None:
        if kind not in F.KINDS:
            raise ValueError(f"episode kind must be one of {sorted(F.KINDS)}, got {kind!r}")
        self.path = episode_dir(bag_root, dataset, episode_id)
        self.episode_id = episode_id
        self.dataset = dataset
        self.kind = kind
        self.task = validate_name(task, "task")
        self.typestore = typestore or TYPESTORE
        self._facts: dict[str, str] = {}
        if ground_truth is not None:
            self._facts[F.KEY_SIM_GROUND_TRUTH] = json.dumps(dict(ground_truth), sort_keys=True)
        self._writer: BagFile | None = None
        self._connections: dict[tuple[str, str], int] = {}
        self._length = 0

    @property
    def length(self) -> int:
        """Samples written so far (``/action`` messages)."""
        return self._length

    def open(self) -> Self:
        """Create the bag directory and the MCAP file; fails if the episode exists."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            writer = BagFile(self.path, self.typestore)
            writer.open()
        except Exception as exc:
            raise EpisodeError(f"cannot create episode bag {self.path}: {exc}") from exc
        self._writer = writer
        log.debug("opened episode bag %s", self.path)
        return self

    def set_fact(self, key: str, value: str) -> None:
        """Set an extra ``custom_data`` entry (string value)."""
        if not isinstance(value, str):
            raise TypeError(f"custom_data values are strings, got {type(value).__name__}")
        self._facts[key] = value

    def write_raw(
        self,
        topic: str,
        msgtype: str,
        data: bytes | memoryview,
        timestamp_ns: int,
        *,
        qos: Sequence[Qos] | None = None,
        msgdef: str | None = None,
        rihs01: str | None = None,
        publish_ns: int = 0,
        sequence: int = 0,
    ) -> None:
        """Append one already-serialized CDR message.

        ``qos`` (offered QoS profiles) and ``msgdef``/``rihs01`` (for types outside the
        typestore) are used when the topic is first seen and ignored afterwards;
        ``publish_ns``/``sequence`` (the publisher's) go into the MCAP message record.
        """
        if self._writer is None:
            raise EpisodeError(f"episode bag {self.path} is not open")
        conn = self._connections.get((topic, msgtype))
        if conn is None:
            profiles = list(qos) if qos is not None else [DEFAULT_QOS.get(topic, reliable_qos())]
            conn = self._writer.add_topic(topic, msgtype, profiles, msgdef, rihs01)
            self._connections[(topic, msgtype)] = conn
        self._writer.write(conn, int(timestamp_ns), data, publish_ns, sequence)
        if topic == ACTION:
            self._length += 1

    def write_step(
        self,
        timestamp_ns: int,
        qpos: np.ndarray,
        qvel: np.ndarray | None = None,
        action: np.ndarray | None = None,
        object_pose: np.ndarray | None = None,
    ) -> None:
        """Append one control step: both follower joint states, the object pose and the action.

        ``qpos``/``qvel``/``action`` are 14-D in ALOHA order (:data:`JOINT_NAMES`),
        ``object_pose`` is xyz + quaternion wxyz.
        """
        qpos = np.asarray(qpos, dtype=np.float64).reshape(14)
        qv = None if qvel is None else np.asarray(qvel, dtype=np.float64).reshape(14)
        for topic, names, sl in (
            (LEFT_JOINT_STATES, LEFT_JOINT_NAMES, slice(0, 7)),
            (RIGHT_JOINT_STATES, RIGHT_JOINT_NAMES, slice(7, 14)),
        ):
            cdr = joint_state_cdr(names, qpos[sl], timestamp_ns, None if qv is None else qv[sl])
            self.write_raw(topic, JOINT_STATE_TYPE, cdr, timestamp_ns)
        if object_pose is not None:
            self.write_raw(
                OBJECT_POSE,
                POSE_STAMPED_TYPE,
                pose_stamped_cdr(object_pose, timestamp_ns),
                timestamp_ns,
            )
        if action is not None:
            cdr = joint_state_cdr(JOINT_NAMES, np.asarray(action).reshape(14), timestamp_ns)
            self.write_raw(ACTION, JOINT_STATE_TYPE, cdr, timestamp_ns)

    def close(self, success: bool | None = None, label_source: str = F.SOURCE_AUTO) -> Path:
        """Finish the bag: write the facts into ``custom_data`` and metadata.yaml.

        An episode without any ``/action`` message is not a valid episode: it is removed and
        :class:`EpisodeError` is raised. ``success`` (rollouts only) records the first label.
        """
        if self._writer is None:
            raise EpisodeError(f"episode bag {self.path} is not open")
        if self._length == 0:
            self.abort()
            raise EpisodeError(f"episode bag {self.path} has no {ACTION} messages; discarded")
        facts = self.facts()
        if success is not None:
            facts = label_facts(facts, success, label_source)[0]
        self._writer.finish(facts)
        self._writer = None
        log.info("wrote episode %s (%d samples) to %s", self.episode_id, self._length, self.path)
        return self.path

    def flush(self) -> None:
        """End the open chunk: what was written so far survives a crash (see mcap_repair)."""
        if self._writer is not None:
            self._writer.flush()

    def facts(self) -> dict[str, str]:
        """The ``custom_data`` the bag gets at close (extra facts included)."""
        return {
            F.KEY_EPISODE_ID: self.episode_id, F.KEY_DATASET: self.dataset, F.KEY_KIND: self.kind,
            F.KEY_TASK: self.task, F.KEY_LENGTH: str(self._length), **self._facts,
        }

    def abandon(self) -> None:
        """Close the file as it is (no summary, directory kept) after a write error."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()

    def abort(self) -> None:
        """Stop writing and remove the episode directory."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
        shutil.rmtree(self.path, ignore_errors=True)
        log.info("discarded episode %s", self.path)

    def __enter__(self) -> Self:
        return self if self._writer is not None else self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._writer is None:
            return
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_episode(
    bag_root: Path | str,
    dataset: str,
    episode_id: str,
    *,
    kind: str,
    task: str,
    qpos: ArrayLike,
    actions: ArrayLike,
    qvel: ArrayLike | None = None,
    object_pose: ArrayLike | None = None,
    timestamps_ns: ArrayLike | None = None,
    control_hz: float = 50.0,
    ground_truth: Mapping[str, Any] | None = None,
    success: bool | None = None,
    images: Mapping[str, ArrayLike] | None = None,
    facts: Mapping[str, str] | None = None,
) -> Path:
    """Write a whole episode from arrays: ``qpos``/``qvel`` (T or T+1, 14), ``actions`` (T, 14),
    ``object_pose`` (T or T+1, 7, xyz + quat wxyz). Step t is stamped ``timestamps_ns[t]``
    (default ``t / control_hz`` seconds); a trailing final observation is written without action.
    ``success`` labels a rollout (source auto). ``images`` maps a camera name to its frames
    (T or T+1, H, W, 3) uint8, written as rgb8 ``sensor_msgs/Image`` on
    ``/<camera>/camera/color/image_rect_raw`` with the step's stamp (frame before state).
    ``facts``: further ``custom_data`` entries (e.g. an exported stretch's source).
    """
    actions = np.asarray(actions, dtype=np.float64)
    qpos = np.asarray(qpos, dtype=np.float64)
    qvel = None if qvel is None else np.asarray(qvel, dtype=np.float64)
    object_pose = None if object_pose is None else np.asarray(object_pose, dtype=np.float64)
    n_obs, n_act = len(qpos), len(actions)
    if n_act == 0:
        raise EpisodeError(f"episode {episode_id} has no actions")
    if n_obs not in (n_act, n_act + 1):
        raise ValueError(f"{n_obs} observations for {n_act} actions: expected T or T+1")
    frames = {cam: np.asarray(v, dtype=np.uint8) for cam, v in (images or {}).items()}
    for name, arr in (("qvel", qvel), ("object_pose", object_pose), *frames.items()):
        if arr is not None and len(arr) != n_obs:
            raise ValueError(f"{name} has {len(arr)} rows, qpos has {n_obs}")
    if timestamps_ns is None:
        timestamps_ns = np.round(np.arange(n_obs) * (1e9 / control_hz))
    timestamps_ns = np.asarray(timestamps_ns, dtype=np.int64)
    writer = EpisodeWriter(
        bag_root, dataset, episode_id, kind=kind, task=task, ground_truth=ground_truth
    )
    for key, value in (facts or {}).items():
        writer.set_fact(key, value)
    writer.open()
    try:
        for t in range(n_obs):
            for cam, pixels in frames.items():
                writer.write_raw(camera_topic(cam), IMAGE_TYPE,
                                 image_cdr(pixels[t], int(timestamps_ns[t]), cam),
                                 int(timestamps_ns[t]), qos=[sensor_data_qos()])
            writer.write_step(
                int(timestamps_ns[t]),
                qpos[t],
                None if qvel is None else qvel[t],
                actions[t] if t < n_act else None,
                None if object_pose is None else object_pose[t],
            )
    except BaseException:
        writer.abort()
        raise
    return writer.close(success=success)
