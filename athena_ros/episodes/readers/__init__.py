"""One reader per stored episode format, each an :class:`~.base.EpisodeReader`.

``READERS`` is the registry, asked in order: a path is read by the first reader that
recognizes it, and rosbag2 reads every path nobody recognizes so that its error says what
the path lacks. How to add a format: :mod:`athena_ros.episodes.readers.base`.
"""

from __future__ import annotations

from pathlib import Path

from athena_ros.episodes.readers.aloha_hdf5 import AlohaHdf5Reader
from athena_ros.episodes.readers.base import EpisodeReader
from athena_ros.episodes.readers.lerobot.read import LeRobotReader
from athena_ros.episodes.readers.rosbag2 import Rosbag2Reader

#: Reads the paths no reader recognizes.
ROSBAG2 = Rosbag2Reader()

READERS: tuple[EpisodeReader, ...] = (
    LeRobotReader(),
    AlohaHdf5Reader(),
    ROSBAG2,
)


def reader_for(path: Path) -> EpisodeReader:
    """The reader of the episode at ``path`` (rosbag2 when no reader recognizes it)."""
    return next((r for r in READERS if r.recognizes(path)), ROSBAG2)


def dataset_episodes(root: Path) -> list[tuple[Path, EpisodeReader]]:
    """(episode path, its reader) of every episode in dataset directory ``root``, sorted by
    path: a reader that claims the whole directory lists it alone, otherwise every reader
    lists the entries it recognizes (the first reader to list a path keeps it)."""
    for reader in READERS:
        if reader.claims_dataset(root):
            return [(p, reader) for p in reader.episodes(root)]
    found: dict[Path, EpisodeReader] = {}
    for reader in READERS:
        for p in reader.episodes(root):
            found.setdefault(p, reader)
    return sorted(found.items(), key=lambda item: item[0])


__all__ = ["READERS", "EpisodeReader", "dataset_episodes", "reader_for"]
