"""The one episode bag reader of the project, and the dataset catalog.

An episode is a sequence of samples, one per ``/action`` message. Observations are aligned to
the action clock by sample-and-hold: step t uses the latest joint states and object pose with a
bag timestamp at or before the t-th action (the first message when none precedes it). Bags
written from the simulator stamp observation and action of a step identically.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from athena_ros.episodes import facts as F
from athena_ros.episodes import hdf5
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import NAME_RE
from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.mapping import ATHENA, TopicMapping, episode_arrays
from athena_ros.episodes.observation import (
    ObservationSpec,
    camera_name,
    decode_image,
    image_stack,
    resize,
    state_vector,
    sync_cameras,
)
from athena_ros.episodes.topics import OBJECT_POSE
from athena_ros.episodes.writer import TYPESTORE

log = logging.getLogger(__name__)

#: Observation layout of :meth:`Episode.observations`: qpos (14), qvel (14), object pose (7).
OBS_DIM = 35


@dataclass(frozen=True)
class Episode:
    """One episode read from its bag. Arrays have one row per sample (``/action`` message)."""

    path: Path
    episode_id: str
    dataset: str
    kind: str
    task: str
    timestamps_ns: np.ndarray  # (T,) int64, bag time of each action
    qpos: np.ndarray  # (T, 14) ALOHA order, grippers normalized (0 closed, 1 open)
    qvel: np.ndarray  # (T, 14) zeros where the joint states carry no velocity
    actions: np.ndarray  # (T, 14) joint-position targets
    object_pose: np.ndarray | None  # (T, 7) xyz + quaternion wxyz, None without the topic
    custom_data: dict[str, str] = field(default_factory=dict)
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    sync_gaps: dict[str, int] = field(default_factory=dict)  # camera -> samples beyond tolerance

    @property
    def length(self) -> int:
        """Number of samples T."""
        return int(len(self.actions))

    @property
    def label(self) -> str | None:
        """``success`` / ``failure`` for a labeled rollout, else None."""
        return self.custom_data.get(F.KEY_LABEL)

    @property
    def success(self) -> bool | None:
        """The label as a bool (None when unlabeled)."""
        return None if self.label is None else self.label == F.LABEL_SUCCESS

    @property
    def flagged(self) -> str | None:
        """Why the recording is suspect (lost ``/action`` messages, incomplete), or None."""
        return F.flag_reason(self.custom_data)

    @property
    def ground_truth(self) -> dict[str, Any]:
        """Simulator ground truth (defects); for evaluating curation, never for curating."""
        return json.loads(self.custom_data.get(F.KEY_SIM_GROUND_TRUTH, "{}"))

    def observations(self) -> np.ndarray:
        """(T, 35) state observations: concat(qpos, qvel, object_pose) as the simulator's."""
        if self.object_pose is None:
            raise EpisodeError(f"{self.path}: no {OBJECT_POSE} topic, no 35-D observation")
        return np.concatenate([self.qpos, self.qvel, self.object_pose], axis=1)

    def state(self, spec: ObservationSpec) -> np.ndarray:
        """(T, spec.state_dim) state observations of ``spec``."""
        return state_vector(self.qpos, self.qvel, self.object_pose, spec, str(self.path))

    def image_stack(self, spec: ObservationSpec) -> np.ndarray:
        """(T, n_cam, 3, H, W) uint8 images of ``spec.cameras``."""
        return image_stack(self.images, spec, str(self.path))


@dataclass(frozen=True)
class EpisodeInfo:
    """A catalog row: facts from metadata.yaml, or why the episode is unreadable."""

    episode_id: str
    path: Path
    kind: str | None = None
    task: str | None = None
    length: int | None = None
    label: str | None = None
    error: str | None = None
    flagged: str | None = None  # F.flag_reason: lost /action messages, incomplete recording

    @property
    def ok(self) -> bool:
        """True when the episode could be read (as far as it was checked)."""
        return self.error is None


def _camera_topics(mapping: TopicMapping, spec: ObservationSpec | None) -> dict[str, str]:
    """Topic -> camera name of the cameras ``spec`` observes, from the mapping's topics."""
    if spec is None or not spec.cameras:
        return {}
    by_name = {camera_name(t): t for t in mapping.cameras}
    if missing := [c for c in spec.cameras if c not in by_name]:
        raise EpisodeError(f"mapping {mapping.name} has no camera {', '.join(missing)} "
                           f"(its cameras: {sorted(by_name) or 'none'})")
    return {by_name[c]: c for c in spec.cameras}


def read_episode(
    path: Path | str, mapping: TopicMapping = ATHENA, task: str | None = None,
    spec: ObservationSpec | None = None,
) -> Episode:
    """Read the episode bag directory ``path``; topics and joints as ``mapping`` says.

    Facts come from ``custom_data``; a bag without them (recorded by another tool) is a demo
    named after its directory, of ``task``. With a ``spec`` naming cameras, their images are
    decoded, resized and synchronized to the samples (:mod:`athena_ros.episodes.observation`).
    Raises :class:`EpisodeError` naming the file for an unreadable or truncated bag, a missing
    topic, an image that does not decode or an episode without samples.
    """
    path = Path(path)
    if hdf5.is_hdf5_episode(path):  # cameras by name, frames resized to the spec's size
        cams = spec.cameras if spec is not None else ()
        return Episode(**hdf5.read_hdf5(path, task, cams,
                                        lambda im: resize(im, spec.image_size)))
    meta = read_metadata(path)
    custom = dict(meta.get("custom_data") or {})
    files = ", ".join(str(path / f) for f in meta.get("relative_file_paths") or []) or str(path)
    stamps: dict[str, list[int]] = {}
    msgs: dict[str, list[Any]] = {}
    cameras = _camera_topics(mapping, spec)
    frames: dict[str, tuple[list[int], list[np.ndarray]]] = {c: ([], []) for c in cameras}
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
    except EpisodeError:
        raise
    except Exception as exc:  # rosbags and struct raise many kinds on damaged files
        raise EpisodeError(f"{files}: unreadable bag ({type(exc).__name__}: {exc})") from exc
    clock_topic = mapping.action[0].topic
    if not msgs.get(clock_topic):
        raise EpisodeError(f"{path}: episode of length zero (no {clock_topic} messages)")
    clock, qpos, qvel, actions, object_pose = episode_arrays(mapping, stamps, msgs, str(path))
    images: dict[str, np.ndarray] = {}
    gaps: dict[str, int] = {}
    if cameras:
        if empty := [t for t, (ts, _) in frames.items() if not ts]:
            raise EpisodeError(f"{path}: camera topic(s) {', '.join(empty)} have no messages")
        sync = sync_cameras(
            clock,
            {cameras[t]: (np.asarray(ts, dtype=np.int64), np.stack(px))
             for t, (ts, px) in frames.items()},
            int(spec.tolerance_ms * 1e6), str(path),
        )
        window = slice(sync.start, sync.stop)
        clock, qpos, qvel, actions = clock[window], qpos[window], qvel[window], actions[window]
        object_pose = None if object_pose is None else object_pose[window]
        images, gaps = sync.images, sync.gaps
        if any(gaps.values()) or sync.start or sync.stop < len(stamps[clock_topic]):
            log.warning("%s: kept samples %d..%d of %d where every camera has data; samples "
                        "farther than %g ms from a frame: %s", path, sync.start, sync.stop,
                        len(stamps[clock_topic]), spec.tolerance_ms, gaps)
    return Episode(
        path=path,
        episode_id=custom.get(F.KEY_EPISODE_ID, path.name),
        dataset=custom.get(F.KEY_DATASET, path.parent.name),
        kind=custom.get(F.KEY_KIND, F.KIND_DEMO),
        task=custom.get(F.KEY_TASK, task or ""),
        timestamps_ns=clock,
        qpos=qpos,
        qvel=qvel,
        actions=actions,
        object_pose=object_pose,
        custom_data=custom,
        images=images,
        sync_gaps=gaps,
    )


def _info(path: Path, verify: bool) -> EpisodeInfo:
    name = path.stem if hdf5.is_hdf5_episode(path) else path.name
    if not NAME_RE.fullmatch(name) or ".." in name:
        return EpisodeInfo(name, path, error=f"{path}: not a valid episode id")
    try:
        if hdf5.is_hdf5_episode(path):
            custom = {F.KEY_LENGTH: str(hdf5.hdf5_length(path)), **hdf5.read_sidecar(path)}
        else:
            custom = read_metadata(path).get("custom_data") or {}
        length = int(custom[F.KEY_LENGTH]) if F.KEY_LENGTH in custom else None
        if verify:
            length = read_episode(path).length
        elif length == 0:
            raise EpisodeError(f"{path}: episode of length zero")
    except (EpisodeError, ValueError) as exc:
        return EpisodeInfo(name, path, error=str(exc))
    return EpisodeInfo(
        episode_id=custom.get(F.KEY_EPISODE_ID, name),
        path=path,
        kind=custom.get(F.KEY_KIND, F.KIND_DEMO),
        task=custom.get(F.KEY_TASK),
        length=length,
        label=custom.get(F.KEY_LABEL),
        flagged=F.flag_reason(custom),
    )


def list_episodes(dataset_dir: Path | str, verify: bool = False) -> list[EpisodeInfo]:
    """Catalog of the episode bags in ``dataset_dir``, sorted by id; bad ones carry ``error``.

    Without ``verify`` only metadata.yaml is read (fast); with it every bag is fully read.
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise EpisodeError(f"{root}: dataset directory does not exist")
    # Hidden directories (``.incomplete/`` of the recorder's crash recovery) are not episodes.
    # ALOHA/ACT ``episode_N.hdf5`` files are episodes too (athena_ros.episodes.hdf5).
    infos = [
        _info(p, verify) for p in sorted(root.iterdir())
        if (p.is_dir() or hdf5.is_hdf5_episode(p)) and not p.name.startswith(".")
    ]
    for info in infos:
        if not info.ok:
            log.warning("bad episode: %s", info.error)
    return infos


def load_episodes(
    dataset_dir: Path | str,
    episode_ids: Iterable[str] | None = None,
    kind: str | None = None,
    mapping: TopicMapping = ATHENA,
    task: str | None = None,
    spec: ObservationSpec | None = None,
) -> tuple[list[Episode], list[EpisodeInfo]]:
    """Read the good episodes of a dataset (optionally only ``episode_ids`` / one ``kind``),
    through ``mapping``; ``task`` for bags that do not name theirs, ``spec`` for cameras (see
    :func:`read_episode`).

    Returns ``(episodes, bad)``: unreadable bags are reported in ``bad`` and skipped. An id in
    ``episode_ids`` that is not in the dataset is reported as bad too.
    """
    catalog = {info.episode_id: info for info in list_episodes(dataset_dir)}
    wanted = list(catalog) if episode_ids is None else list(dict.fromkeys(episode_ids))
    episodes: list[Episode] = []
    bad: list[EpisodeInfo] = []
    root = Path(dataset_dir)
    for eid in wanted:
        info = catalog.get(eid)
        if info is None:
            bad.append(EpisodeInfo(eid, root / eid, error=f"{root / eid}: no such episode"))
            continue
        if not info.ok:
            bad.append(info)
            continue
        if kind is not None and info.kind != kind:
            continue
        try:
            episodes.append(read_episode(info.path, mapping, task, spec))
        except EpisodeError as exc:
            log.warning("bad episode: %s", exc)
            bad.append(EpisodeInfo(eid, info.path, info.kind, info.task, error=str(exc)))
    return episodes, bad
