"""The one episode bag reader of the project, and the dataset catalog.

An episode is a sequence of samples, one per ``/action`` message. Observations are aligned to
the action clock by nearest stamp inside the window where every topic has data
(:mod:`athena_ros.episodes.align`); bags written from the simulator stamp observation and action
of a step identically. What is read is validated: facts of the wrong type or value, joint
states whose positions do not match their names, non-finite values and stamps that go
backwards, repeat or jump are refused with the reason (:class:`EpisodeError`), values outside
the mapping's calibrated ranges are warned about, and a dataset in which two directories claim
one episode id is refused as a whole.
"""

from __future__ import annotations

import hashlib
import json
import logging
import mmap
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from athena_ros.episodes import facts as F
from athena_ros.episodes import hdf5
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import NAME_RE, validate_name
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
from athena_ros.episodes.snapshot import read_unchanged, recording_reason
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
    warnings: tuple[str, ...] = ()  # what reading found suspicious (e.g. out-of-range values)

    @cached_property
    def content_digest(self) -> str:
        """SHA-256 of everything a curation reads from the episode: id, dataset, kind, task,
        label, the arrays and the images; it changes whenever the episode's data does."""
        h = hashlib.sha256()
        for text in (self.episode_id, self.dataset, self.kind, self.task, self.label or ""):
            h.update(text.encode() + b"\0")
        images = [self.images[c] for c in sorted(self.images)]
        for a in (self.timestamps_ns, self.qpos, self.qvel, self.actions, self.object_pose,
                  *images):
            if a is None:
                h.update(b"none\0")
                continue
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()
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
        episode = Episode(**hdf5.read_hdf5(path, task, cams,
                                           lambda im: resize(im, spec.image_size)))
        for name in ("qpos", "qvel", "actions", "object_pose"):
            _check_finite(getattr(episode, name), name, episode.episode_id, path)
        return episode
    meta = _metadata(path)
    custom = _facts(meta, path)
    episode_id = custom.get(F.KEY_EPISODE_ID, path.name)
    rel_files = [str(f) for f in meta.get("relative_file_paths") or []]
    files = ", ".join(str(path / f) for f in rel_files) or str(path)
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
        recorded = _recorded_stamps(path, rel_files, wanted_topics)
    except EpisodeError:
        raise
    except Exception as exc:  # rosbags and struct raise many kinds on damaged files
        raise EpisodeError(f"{files}: unreadable bag ({type(exc).__name__}: {exc})") from exc
    clock_topic = mapping.action[0].topic
    if not msgs.get(clock_topic):
        raise EpisodeError(f"{path}: episode of length zero (no {clock_topic} messages)")
    # Stamps are checked in recording order: the reader yields messages sorted by time.
    order = {t: recorded[t] if len(recorded.get(t, ())) == len(v) else v
             for t, v in stamps.items()}
    arrays = episode_arrays(mapping, order, msgs, f"{path} (episode {episode_id})")
    for name in ("qpos", "qvel", "actions", "object_pose"):
        _check_finite(getattr(arrays, name), name, episode_id, path)
    for warning in arrays.warnings:
        log.warning("%s", warning)
    clock, qpos, qvel, actions = arrays.clock, arrays.qpos, arrays.qvel, arrays.actions
    object_pose = arrays.object_pose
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
        if any(gaps.values()) or sync.start or sync.stop < len(arrays.clock):
            log.warning("%s: kept samples %d..%d of %d where every camera has data; samples "
                        "whose frame is older than %g ms: %s", path, sync.start, sync.stop,
                        len(arrays.clock), spec.tolerance_ms, gaps)
    return Episode(
        path=path,
        episode_id=episode_id,
        dataset=custom.get(F.KEY_DATASET, path.parent.name),
        kind=custom.get(F.KEY_KIND, F.KIND_DEMO),
        task=custom.get(F.KEY_TASK, task or ""),
        timestamps_ns=clock,
        qpos=qpos,
        qvel=qvel,
        actions=actions,
        object_pose=object_pose,
        custom_data=custom,
        warnings=arrays.warnings,
        images=images,
        sync_gaps=gaps,
    )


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


def _check_finite(a: np.ndarray | None, name: str, episode_id: str, path: Path) -> None:
    if a is None or np.isfinite(a).all():
        return
    bad = np.argwhere(~np.isfinite(a))
    raise EpisodeError(
        f"episode {episode_id} ({path}): non-finite {name} values (NaN/Inf), {len(bad)} entries, "
        f"first at sample {bad[0][0]}, column {bad[0][1]}"
    )


def _info(path: Path, verify: bool) -> EpisodeInfo:
    name = path.stem if hdf5.is_hdf5_episode(path) else path.name
    if not NAME_RE.fullmatch(name) or ".." in name:
        return EpisodeInfo(name, path, error=f"{path}: not a valid episode id")
    if busy := recording_reason(path):
        return EpisodeInfo(name, path, error=busy)
    try:
        if hdf5.is_hdf5_episode(path):
            custom = {F.KEY_LENGTH: str(hdf5.hdf5_length(path)),
                      **F.check_facts(hdf5.read_sidecar(path), str(path))}
        else:
            custom = _facts(_metadata(path), path)
        length = int(custom[F.KEY_LENGTH]) if F.KEY_LENGTH in custom else None
        if verify:
            length = read_episode(path).length
        elif length == 0:
            raise EpisodeError(f"{path}: episode of length zero")
    except (EpisodeError, ValueError) as exc:
        reason = str(exc) if str(path) in str(exc) else f"{path}: {exc}"
        return EpisodeInfo(name, path, error=reason)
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
    Two directories that claim one episode id refuse the dataset (:class:`EpisodeError`).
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
    seen: dict[str, Path] = {}
    for info in infos:
        if info.episode_id in seen:
            raise EpisodeError(
                f"{root}: episode id {info.episode_id!r} is claimed by both {seen[info.episode_id]}"
                f" and {info.path}; ids must be unique in a dataset (rename or remove one)"
            )
        seen[info.episode_id] = info.path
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
    ``episode_ids`` that is not in the dataset is reported as bad too, and so is an episode
    still being recorded: its marker is present, or its data files changed while it was read
    (:mod:`athena_ros.episodes.snapshot`).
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
            episodes.append(read_unchanged(
                info.path, lambda p=info.path: read_episode(p, mapping, task, spec)))
        except EpisodeError as exc:
            log.warning("bad episode: %s", exc)
            bad.append(EpisodeInfo(eid, info.path, info.kind, info.task, error=str(exc)))
    return episodes, bad
