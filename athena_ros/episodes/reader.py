"""The episode catalog of a dataset and the one entry point that reads an episode.

Every format has its reader (:mod:`athena_ros.episodes.readers`: rosbag2 bags, ALOHA HDF5);
this module knows none of them. What is read is validated by the readers: facts of the wrong
type or value, non-finite values and malformed data are refused with the reason
(:class:`EpisodeError`); here a dataset in which two entries claim one episode id is refused
as a whole.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

from athena_ros.episodes import facts as F
from athena_ros.episodes.episode import OBS_DIM, Episode, EpisodeInfo
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import NAME_RE
from athena_ros.episodes.mapping import ATHENA, TopicMapping
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.readers import EpisodeReader, dataset_episodes, reader_for
from athena_ros.episodes.snapshot import read_unchanged, recording_reason
from athena_ros.progress import bar

log = logging.getLogger(__name__)

__all__ = ["OBS_DIM", "Episode", "EpisodeInfo", "list_episodes", "load_episodes", "read_episode"]


def read_episode(
    path: Path | str, mapping: TopicMapping = ATHENA, task: str | None = None,
    spec: ObservationSpec | None = None,
) -> Episode:
    """Read the episode at ``path`` (a bag directory, an ``.hdf5`` file ...) with its reader;
    topics and joints as ``mapping`` says.

    Facts come from the episode's metadata; an episode without them (recorded by another tool)
    is a demo named after its path, of ``task``. With a ``spec`` naming cameras, their images
    are decoded, resized and synchronized to the samples (:mod:`athena_ros.episodes.observation`).
    Raises :class:`EpisodeError` naming the file for an unreadable or truncated episode, a
    missing topic, an image that does not decode or an episode without samples.
    """
    path = Path(path)
    return reader_for(path).read(path, mapping, task, spec)


def _info(path: Path, reader: EpisodeReader, verify: bool) -> EpisodeInfo:
    name = reader.episode_name(path)
    if not NAME_RE.fullmatch(name) or ".." in name:
        return EpisodeInfo(name, path, error=f"{path}: not a valid episode id")
    if busy := recording_reason(path):
        return EpisodeInfo(name, path, error=busy)
    try:
        custom = reader.facts(path)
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
    """Catalog of the episodes in ``dataset_dir``, sorted by path; bad ones carry ``error``.

    Without ``verify`` only the facts are read (metadata.yaml, fast); with it every episode is
    fully read. Hidden entries (``.incomplete/`` of the recorder's crash recovery) are not
    episodes.
    Two directories that claim one episode id refuse the dataset (:class:`EpisodeError`).
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise EpisodeError(f"{root}: dataset directory does not exist")
    infos = [_info(p, reader, verify) for p, reader in dataset_episodes(root)]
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
    for eid in bar(wanted, desc=f"read {root.name}", unit="ep", leave=False):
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
