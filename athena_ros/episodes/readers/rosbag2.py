"""rosbag2 episodes (one bag directory per episode, MCAP or any storage rosbags reads).

Observations are aligned to the ``/action`` clock by nearest stamp inside the window where every
topic has data (:mod:`athena_ros.episodes.align`); bags written from the simulator stamp
observation and action of a step identically. Facts come from ``metadata.yaml``
``custom_data``; a bag without them (recorded by another tool) is a demo named after its
directory. Joint states whose positions do not match their names, and stamps that go
backwards, repeat or jump are refused with the reason; values outside the mapping's calibrated
ranges are warned about.
"""

from __future__ import annotations

import logging
import mmap
import re
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from athena_ros.episodes import facts as F
from athena_ros.episodes.episode import Episode
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import validate_name
from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.mapping import TopicMapping, episode_arrays
from athena_ros.episodes.observation import ObservationSpec, camera_name, decode_image
from athena_ros.episodes.readers.base import EpisodeReader, check_finite, synchronize
from athena_ros.episodes.writer import TYPESTORE

log = logging.getLogger(__name__)

Frames = dict[str, tuple[list[int], list[np.ndarray]]]

#: The kinds of warning this process has logged at WARNING (later ones go to DEBUG).
_warned: set[str] = set()


def log_warnings(where: str, warnings: tuple[str, ...] | list[str]) -> None:
    """Log each warning at WARNING the first time its kind (the text without the episode and
    the numbers) appears in this process, and at DEBUG after that: a policy that pushes its
    gripper past the calibrated range does so in every rollout, and the log would drown.
    Every warning still travels with its episode (``Episode.warnings``, the curation report)."""
    for warning in warnings:
        kind = re.sub(r"-?\d[\d.e+-]*", "#", warning.removeprefix(where))
        if kind in _warned:
            log.debug("%s", warning)
            continue
        _warned.add(kind)
        log.warning("%s (the same warning on later episodes is logged at DEBUG; the curation "
                    "report lists every one)", warning)


class Rosbag2Reader(EpisodeReader):
    """A bag directory; also the fallback reader, whose errors say what a path lacks."""

    name = "rosbag2"

    def recognizes(self, path: Path) -> bool:
        return path.is_dir()

    def facts(self, path: Path) -> dict[str, str]:
        return _facts(_metadata(path), path)

    def read(self, path: Path, mapping: TopicMapping, task: str | None,
             spec: ObservationSpec | None) -> Episode:
        meta = _metadata(path)
        custom = _facts(meta, path)
        episode_id = custom.get(F.KEY_EPISODE_ID, path.name)
        cameras = _camera_topics(mapping, spec)
        stamps, msgs, frames = _messages(path, meta, mapping, cameras, spec)
        clock_topic = mapping.action[0].topic
        if not msgs.get(clock_topic):
            raise EpisodeError(f"{path}: episode of length zero (no {clock_topic} messages)")
        where = f"{path} (episode {episode_id})"
        arrays = episode_arrays(mapping, stamps, msgs, where)
        series = {"qpos": arrays.qpos, "qvel": arrays.qvel, "actions": arrays.actions,
                  "object_pose": arrays.object_pose}
        check_finite(series, episode_id, path)
        log_warnings(where, arrays.warnings)
        clock, images, gaps = arrays.clock, {}, {}
        if cameras:
            if empty := [t for t, (ts, _) in frames.items() if not ts]:
                raise EpisodeError(f"{path}: camera topic(s) {', '.join(empty)} have no messages")
            clock, series, images, gaps = synchronize(
                path, clock, series, {cameras[t]: f for t, f in frames.items()}, spec)
        return Episode(
            path=path,
            episode_id=episode_id,
            dataset=custom.get(F.KEY_DATASET, path.parent.name),
            kind=custom.get(F.KEY_KIND, F.KIND_DEMO),
            task=custom.get(F.KEY_TASK, task or ""),
            timestamps_ns=clock,
            qpos=series["qpos"],
            qvel=series["qvel"],
            actions=series["actions"],
            object_pose=series["object_pose"],
            custom_data=custom,
            warnings=arrays.warnings,
            images=images,
            sync_gaps=gaps,
        )


def _camera_topics(mapping: TopicMapping, spec: ObservationSpec | None) -> dict[str, str]:
    """Topic -> camera name of the cameras ``spec`` observes, from the mapping's topics."""
    if spec is None or not spec.cameras:
        return {}
    by_name = {camera_name(t): t for t in mapping.cameras}
    if missing := [c for c in spec.cameras if c not in by_name]:
        raise EpisodeError(f"mapping {mapping.name} has no camera {', '.join(missing)} "
                           f"(its cameras: {sorted(by_name) or 'none'})")
    return {by_name[c]: c for c in spec.cameras}


def _messages(
    path: Path, meta: dict[str, Any], mapping: TopicMapping, cameras: dict[str, str],
    spec: ObservationSpec | None,
) -> tuple[dict[str, list[int]], dict[str, list[Any]], Frames]:
    """(stamps in recording order, decoded messages) per mapped topic, and camera topic ->
    (stamps, decoded and resized frames)."""
    rel_files = [str(f) for f in meta.get("relative_file_paths") or []]
    files = ", ".join(str(path / f) for f in rel_files) or str(path)
    stamps: dict[str, list[int]] = {}
    msgs: dict[str, list[Any]] = {}
    frames: Frames = {c: ([], []) for c in cameras}
    wanted_topics = {*mapping.topics, mapping.object_pose, *cameras}
    try:
        with AnyReader([path], default_typestore=TYPESTORE) as reader:
            topics = {c.topic for c in reader.connections}
            if missing := [t for t in (*mapping.topics, *cameras) if t not in topics]:
                raise EpisodeError(
                    f"{path}: missing topic(s) {', '.join(missing)} (mapping {mapping.name}; "
                    f"the bag has {sorted(topics)})"
                )
            wanted = [c for c in reader.connections if c.topic in wanted_topics]
            for conn, ts, raw in reader.messages(connections=wanted):
                if conn.topic in cameras:  # decoded and resized at once (full frames are big)
                    msg = reader.deserialize(raw, conn.msgtype)
                    frames[conn.topic][0].append(ts)
                    frames[conn.topic][1].append(
                        decode_image(msg, conn.msgtype, conn.topic, spec.image_size))
                    continue
                stamps.setdefault(conn.topic, []).append(ts)
                msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
        recorded = _recorded_stamps(path, rel_files, wanted_topics)
    except EpisodeError:
        raise
    except Exception as exc:  # rosbags and struct raise many kinds on damaged files
        raise EpisodeError(f"{files}: unreadable bag ({type(exc).__name__}: {exc})") from exc
    # Stamps are checked in recording order: the reader yields messages sorted by time.
    order = {t: recorded[t] if len(recorded.get(t, ())) == len(v) else v
             for t, v in stamps.items()}
    return order, msgs, frames


def _metadata(path: Path) -> dict[str, Any]:
    """metadata.yaml's mapping; undecodable bytes are an :class:`EpisodeError` too."""
    try:
        return read_metadata(path)
    except ValueError as exc:  # UnicodeDecodeError
        raise EpisodeError(f"{path / 'metadata.yaml'}: unreadable bag metadata: {exc}") from None


def _facts(meta: dict[str, Any], path: Path) -> dict[str, str]:
    """The checked ``custom_data`` of a bag (:func:`facts.check_facts`), its id a safe name."""
    try:
        custom = F.check_facts(meta.get("custom_data"), f"{path / 'metadata.yaml'}")
        if F.KEY_EPISODE_ID in custom:
            validate_name(custom[F.KEY_EPISODE_ID])
    except ValueError as exc:
        raise EpisodeError(f"{path}: {exc}" if str(path) not in str(exc) else str(exc)) from None
    return custom


def _recorded_stamps(path: Path, files: list[str], topics: set[str | None]) -> dict[str, list]:
    """Message times per topic in the order the MCAP files hold them (empty for other
    storage): rosbags yields messages sorted by time, which hides stamps that go backwards."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    out: dict[str, list[int]] = {}
    for name in files:
        if not name.endswith(".mcap"):
            return {}
        channels: dict[int, str] = {}
        # Memory-mapped: a damaged length field reads to the end of the file, never allocates it.
        with open(path / name, "rb") as fh, mmap.mmap(fh.fileno(), 0,
                                                      access=mmap.ACCESS_READ) as mm:
            for record in StreamReader(mm).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels.get(record.channel_id) in topics:
                    out.setdefault(channels[record.channel_id], []).append(record.log_time)
    return out
