"""The interface every episode format implements, and the checks all of them share.

A reader turns one stored episode into an :class:`~athena_ros.episodes.episode.Episode`. The
catalog (:func:`athena_ros.episodes.reader.list_episodes`) asks every registered reader for the
episodes it finds in a dataset directory, and :func:`~athena_ros.episodes.reader.read_episode`
hands a path to the first reader that recognizes it; neither knows any format.

How to add a format (e.g. LeRobot):

1. Write one module ``athena_ros/episodes/readers/<format>.py`` with a subclass of
   :class:`EpisodeReader` that sets ``name`` and implements :meth:`~EpisodeReader.recognizes`,
   :meth:`~EpisodeReader.facts` and :meth:`~EpisodeReader.read`. Override
   :meth:`~EpisodeReader.episodes` (and :meth:`~EpisodeReader.episode_name`) when an episode
   is not one entry of the dataset directory, and :meth:`~EpisodeReader.claims_dataset` when
   the whole directory is one dataset of the format (then no other reader looks into it).
2. In ``read``, pass the arrays through :func:`check_finite`, and, for camera frames with
   their own clock, through :func:`synchronize` (nearest-stamp matching of
   :func:`athena_ros.episodes.observation.sync_cameras`); raise
   :class:`~athena_ros.episodes.errors.EpisodeError` naming the file for anything malformed.
   Ids from the data go through :func:`athena_ros.episodes.ids.validate_name`.
3. Add one instance to ``READERS`` in :mod:`athena_ros.episodes.readers` (before the rosbag2
   reader, which is the fallback for paths nobody recognizes).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import ClassVar

import numpy as np

from athena_ros.episodes.episode import Episode
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import TopicMapping
from athena_ros.episodes.observation import ObservationSpec, sync_cameras

log = logging.getLogger(__name__)

#: The arrays of an episode that must be finite.
ARRAYS = ("qpos", "qvel", "actions", "object_pose")


class EpisodeReader(ABC):
    """One stored format of episodes."""

    name: ClassVar[str]

    @abstractmethod
    def recognizes(self, path: Path) -> bool:
        """True when ``path`` is an episode of this format (cheap: no data is read)."""

    def claims_dataset(self, root: Path) -> bool:
        """True when ``root`` as a whole is a dataset of this format."""
        return False

    def episodes(self, root: Path) -> list[Path]:
        """The episodes of this format in dataset directory ``root``, sorted: its entries that
        :meth:`recognizes` claims; hidden ones (the recorder's ``.incomplete/``) are not."""
        return [p for p in sorted(root.iterdir())
                if not p.name.startswith(".") and self.recognizes(p)]

    def episode_name(self, path: Path) -> str:
        """The id of the episode at ``path`` when its facts name none."""
        return path.name

    @abstractmethod
    def facts(self, path: Path) -> dict[str, str]:
        """The checked facts (``custom_data`` keys of :mod:`athena_ros.episodes.facts`, with
        ``athena.length`` when known) without reading the arrays; raises EpisodeError or
        ValueError for bad ones."""

    @abstractmethod
    def read(self, path: Path, mapping: TopicMapping, task: str | None,
             spec: ObservationSpec | None) -> Episode:
        """The whole episode at ``path`` (see :func:`athena_ros.episodes.reader.read_episode`)."""


def check_finite(arrays: Mapping[str, np.ndarray | None], episode_id: str, path: Path) -> None:
    """Refuse NaN/Inf in any of ``arrays`` (name -> array; None is absent), naming the first."""
    for name, a in arrays.items():
        if a is None or np.isfinite(a).all():
            continue
        bad = np.argwhere(~np.isfinite(a))
        raise EpisodeError(
            f"episode {episode_id} ({path}): non-finite {name} values (NaN/Inf), {len(bad)} "
            f"entries, first at sample {bad[0][0]}, column {bad[0][1]}"
        )


def synchronize(
    path: Path, clock: np.ndarray, series: dict[str, np.ndarray | None],
    frames: Mapping[str, tuple[list[int], list[np.ndarray]]], spec: ObservationSpec,
) -> tuple[np.ndarray, dict[str, np.ndarray | None], dict[str, np.ndarray], dict[str, int]]:
    """Match camera ``frames`` (camera -> (stamps, images), none empty) to the sample ``clock``.

    Returns ``(clock, series, images, gaps)`` cut to the window where every camera has data
    (:func:`~athena_ros.episodes.observation.sync_cameras`); ``series`` are per-sample arrays
    (None stays None). Warns when samples were cut or matched beyond ``spec.tolerance_ms``.
    """
    sync = sync_cameras(
        clock,
        {c: (np.asarray(ts, dtype=np.int64), np.stack(px)) for c, (ts, px) in frames.items()},
        int(spec.tolerance_ms * 1e6), str(path),
    )
    window = slice(sync.start, sync.stop)
    cut = {k: None if v is None else v[window] for k, v in series.items()}
    if any(sync.gaps.values()) or sync.start or sync.stop < len(clock):
        log.warning("%s: kept samples %d..%d of %d where every camera has data; samples "
                    "whose frame is older than %g ms: %s", path, sync.start, sync.stop,
                    len(clock), spec.tolerance_ms, sync.gaps)
    return clock[window], cut, sync.images, sync.gaps
