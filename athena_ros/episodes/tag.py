"""Episode facts written into episodes recorded by other tools (``athena-ros tag``).

A directory of ``ros2 bag record`` bags becomes a dataset once each bag names its kind, task
and (for rollouts) label in ``metadata.yaml`` ``custom_data`` (keys in
:mod:`athena_ros.episodes.facts`). The file is rewritten under a lock through a temporary file
and ``os.replace`` (:func:`athena_ros.episodes.labels.update_custom_data`, the labeler's
writer), so it is the old or the new file, never a partial one. An ALOHA HDF5 episode
(``episode_N.hdf5``) keeps the same keys in its sidecar ``episode_N.json``
(:mod:`athena_ros.episodes.readers.aloha_hdf5`). Every path is checked before any is written:
one bad value or path refuses the whole call and changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import validate_name
from athena_ros.episodes.labels import label_facts, read_metadata, update_custom_data

LABELS = (F.LABEL_SUCCESS, F.LABEL_FAILURE)


def tag_facts(
    custom: Mapping[str, str],
    name: str,
    task: str | None = None,
    kind: str | None = None,
    label: str | None = None,
    dataset: str | None = None,
) -> dict[str, str]:
    """``custom`` with the given facts set; the episode id defaults to ``name`` (the bag
    directory or HDF5 file stem) and the kind to demo. A label is an operator's (R = +1 / -1,
    paper Eq. 2) and goes into the label history as the labeler writes it.

    Raises ValueError for an invalid id, dataset or task name, an unknown kind or label, or a
    label on (or kept by) a demo.
    """
    out = dict(custom)
    out[F.KEY_EPISODE_ID] = validate_name(out.get(F.KEY_EPISODE_ID, name))
    if dataset is not None:
        out[F.KEY_DATASET] = validate_name(dataset, "dataset")
    if task is not None:
        out[F.KEY_TASK] = validate_name(task, "task")
    if kind is not None and kind not in F.KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {sorted(F.KINDS)}")
    out[F.KEY_KIND] = kind or out.get(F.KEY_KIND, F.KIND_DEMO)
    if out[F.KEY_KIND] not in F.KINDS:
        raise ValueError(
            f"custom_data has kind {out[F.KEY_KIND]!r}; set one of {sorted(F.KINDS)} with --kind"
        )
    if label is not None:
        if label not in LABELS:
            raise ValueError(f"unknown label {label!r}; expected one of {list(LABELS)}")
        if out[F.KEY_KIND] != F.KIND_ROLLOUT:
            raise ValueError("only rollouts are labeled; add --kind rollout")
        out, _ = label_facts(out, label == F.LABEL_SUCCESS, F.SOURCE_OPERATOR, "athena-ros tag")
    elif out[F.KEY_KIND] == F.KIND_DEMO and F.KEY_LABEL in out:
        raise ValueError(f"it carries label {out[F.KEY_LABEL]!r}, which a demo cannot")
    return out


def _store(path: Path) -> tuple[
    Callable[[], dict[str, str]], Callable[[Callable[[dict[str, str]], dict[str, str]]], object]
]:
    """(read the facts, locked atomic update of the facts) of the episode at ``path``."""
    if path.is_file() and path.suffix == ".hdf5":
        from athena_ros.episodes.readers import aloha_hdf5 as hdf5

        return (lambda: hdf5.read_sidecar(path)), (lambda fn: hdf5.update_sidecar(path, fn))
    from athena_ros.episodes.readers.lerobot import meta as lerobot_meta
    from athena_ros.episodes.readers.lerobot import read as lerobot

    if lerobot.LeRobotReader().recognizes(path):  # facts in the sidecar beside the dataset
        lerobot.episode_meta(path)  # refuses an index the dataset does not have
        return ((lambda: lerobot_meta.read_sidecar(path.parent).get(path.name, {})),
                (lambda fn: lerobot_meta.update_sidecar(path.parent, path.name, fn)))
    if not path.is_dir():
        raise EpisodeError(f"{path}: not a bag directory, an .hdf5 episode or a LeRobot "
                           "episode (<dataset root>/episode_NNNNNN)")
    if not (path / "metadata.yaml").is_file():
        raise EpisodeError(f"{path}: no metadata.yaml (not a rosbag2 bag, or still recording)")
    return (
        lambda: dict(read_metadata(path).get("custom_data") or {}),
        lambda fn: update_custom_data(path, fn),
    )


def tag(
    paths: Sequence[Path | str],
    task: str | None = None,
    kind: str | None = None,
    label: str | None = None,
    dataset: str | None = None,
) -> list[dict[str, str]]:
    """Tag every episode in ``paths`` (bag directories or .hdf5 files); return their facts.

    All paths are checked first; the first problem raises (ValueError or EpisodeError,
    naming the path) before anything is written.
    """
    stores = []
    for raw in paths:
        path = Path(raw)
        read, update = _store(path)
        name = path.stem if path.suffix == ".hdf5" else path.name
        try:
            tag_facts(read(), name, task, kind, label, dataset)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        stores.append((name, update))
    return [
        update(lambda custom, n=name: tag_facts(custom, n, task, kind, label, dataset))
        for name, update in stores
    ]
