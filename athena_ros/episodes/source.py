"""How a dataset was read: its format and the topic mapping, recorded with every result so that
whoever reads the same episodes later (``export``, the finetuner) reads them the same way.

:func:`resolve_mapping` picks the mapping of a curation: the one asked for, else, for a
LeRobot dataset, the installed mapping that fits its columns (what ``athena-ros inspect``
reports), else our own layout. :class:`SourceReading` is what a result carries:
the format(s) of the episodes, the mapping's spec (an installed name or a file path, what
:func:`~athena_ros.episodes.mapping.load_mapping` takes) and its content hash.
:func:`mapping_for_reading` loads that mapping again and refuses one whose content changed,
or a different mapping asked for, with the reason.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import ATHENA, TopicMapping, load_mapping, mapping_file

log = logging.getLogger(__name__)


class MappingMismatch(EpisodeError):
    """A reading asked for with another mapping than the one that read the dataset before."""


@dataclass(frozen=True)
class SourceReading:
    """The format and mapping a dataset was read with (carried in results and messages)."""

    format: str = ""  # reader names, e.g. "rosbag2", "lerobot", "aloha-hdf5+rosbag2"
    mapping: str = ATHENA.name  # what load_mapping() takes: a name or a file path
    mapping_hash: str = ""  # TopicMapping.digest of the mapping read with

    def to_dict(self) -> dict[str, str]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> SourceReading | None:
        """The reading of a result's ``source_reading``; None for results written before
        results carried it."""
        if not data:
            return None
        return cls(**{k: str(data.get(k, "")) for k in ("format", "mapping", "mapping_hash")})


def dataset_format(bags: Path) -> str:
    """The reader names of the episodes in ``bags``, sorted and joined with ``+``."""
    from athena_ros.episodes.readers import dataset_episodes

    if not Path(bags).is_dir():
        return ""
    return "+".join(sorted({reader.name for _, reader in dataset_episodes(Path(bags))}))


def mapping_spec(spec: str | Path | None) -> str:
    """The spec to record for ``spec``: ``athena`` for ours, an installed mapping's name as
    given, a file as its absolute path (a relative path would not load from elsewhere)."""
    if spec is None or str(spec) in ("", ATHENA.name):
        return ATHENA.name
    path = Path(spec).expanduser()
    return str(path.resolve()) if path.is_file() else str(spec)


def resolve_mapping(bags: Path, spec: str | Path | None) -> tuple[TopicMapping, str]:
    """The mapping to read ``bags`` with and its spec: ``spec`` when given; for a LeRobot
    dataset without one, the first installed mapping that fits its columns (logged); else ours.
    Raises ValueError for a spec that does not load."""
    if spec not in (None, ""):
        return load_mapping(spec), mapping_spec(spec)
    from athena_ros.episodes.readers.lerobot.meta import is_root

    if not is_root(bags):
        return ATHENA, ATHENA.name
    from athena_ros.episodes.inspect import installed_mappings, lerobot_joints, mapping_fit
    from athena_ros.episodes.readers.lerobot.meta import load_meta

    meta = load_meta(bags)
    joints = lerobot_joints(meta)
    fitting = [m for m in installed_mappings() if mapping_fit(m, joints, meta.cameras)["fits"]]
    if not fitting:
        raise ValueError(f"{bags}: no installed topic mapping fits this LeRobot dataset; "
                         f"`athena-ros inspect {bags}` proposes one to save and pass as --mapping")
    chosen = fitting[0]
    spec = chosen.name if chosen.name == ATHENA.name else _installed_spec(chosen.name)
    log.info("no mapping given: reading %s (LeRobot %s) with the installed mapping %s, which "
             "fits its columns%s", bags, meta.version, chosen.name,
             f" (also fitting: {', '.join(m.name for m in fitting[1:])})"
             if len(fitting) > 1 else "")
    return chosen, spec


def _installed_spec(name: str) -> str:
    mapping_file(name)  # raises when it is gone
    return name


def reading_of(bags: Path, mapping: TopicMapping, spec: str) -> SourceReading:
    """The :class:`SourceReading` of reading ``bags`` with ``mapping`` (loaded from ``spec``)."""
    return SourceReading(dataset_format(bags), spec, mapping.digest)


def mapping_for_reading(reading: SourceReading | None, spec: str | Path | None,
                        where: str) -> TopicMapping:
    """The mapping to read a dataset again with, so that it reads as ``reading`` says.

    Without ``spec``: the recorded mapping, refused (:class:`MappingMismatch`) when its content
    is no longer what read the dataset. With ``spec``: that mapping, refused when it differs from
    the recorded one. ``reading`` None (a result from before readings were recorded): ``spec``.
    """
    if reading is None:
        return load_mapping(spec)
    if spec in (None, ""):
        try:
            mapping = load_mapping(reading.mapping)
        except ValueError as exc:
            raise MappingMismatch(f"{where}: the mapping {reading.mapping!r} that read the "
                                  f"dataset does not load now ({exc})") from None
        if reading.mapping_hash and mapping.digest != reading.mapping_hash:
            raise MappingMismatch(
                f"{where}: the mapping {reading.mapping!r} changed since it read the dataset "
                f"(content {mapping.digest}, then {reading.mapping_hash}); curate again")
        return mapping
    mapping = load_mapping(spec)
    if reading.mapping_hash and mapping.digest != reading.mapping_hash:
        raise MappingMismatch(
            f"{where}: the dataset was read with mapping {reading.mapping!r} (content "
            f"{reading.mapping_hash}); mapping {str(spec)!r} (content {mapping.digest}) reads "
            f"it differently; give {reading.mapping!r} or no mapping")
    return mapping
