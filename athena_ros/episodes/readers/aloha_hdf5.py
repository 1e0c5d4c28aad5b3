"""ALOHA HDF5 episodes (the aloha/ACT layout) read as :class:`~athena_ros.episodes.Episode`.

An ACT dataset directory holds ``episode_N.hdf5`` files with ``/observations/qpos`` (T, 14),
``/observations/qvel`` (T, 14), ``/observations/images/<cam>`` (T, H, W, 3) uint8,
``/action`` (T, 14) and the root attribute ``sim``. Columns are already in ALOHA order with
grippers normalized (0 closed, 1 open), as ours; samples are 50 Hz (``DT`` apart).

Missing ``qvel`` reads as zeros (as joint states without velocities do). A file with a missing
dataset, mismatched lengths, wrong dimensions or non-finite values raises
:class:`EpisodeError` naming the file and the dataset; the catalog skips it with that reason.

Facts: HDF5 files from the ACT scripts carry none, and an HDF5 file cannot be rewritten
atomically, so an episode's facts live in a sidecar ``episode_N.json`` beside it, a JSON
object with the ``custom_data`` keys of :mod:`athena_ros.episodes.facts` (``athena.kind``,
``athena.task``, ``athena.label`` ...), written by ``athena-ros tag`` through a temporary file
and ``os.replace``. Without a sidecar an episode is a demo of the ``task`` given to the reader.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.episodes import facts as F
from athena_ros.episodes.episode import Episode
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.labels import write_atomic
from athena_ros.episodes.mapping import TopicMapping
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.observation import resize as resize_image
from athena_ros.episodes.readers.base import ARRAYS, EpisodeReader, check_finite

#: Sample period of the ACT recordings (50 Hz); HDF5 episodes carry no timestamps.
DT_NS = 20_000_000
SUFFIX = ".hdf5"
QPOS, QVEL, IMAGES = "/observations/qpos", "/observations/qvel", "/observations/images"
ACTION = "/action"


def sidecar_path(h5_path: Path | str) -> Path:
    """``episode_N.json`` beside ``episode_N.hdf5``."""
    return Path(h5_path).with_suffix(".json")


def read_sidecar(h5_path: Path | str) -> dict[str, str]:
    """The facts of an HDF5 episode (empty without a sidecar); EpisodeError if it is bad."""
    path = sidecar_path(h5_path)
    try:
        data = json.loads(path.read_text(encoding="utf8"))
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EpisodeError(f"{path}: unreadable episode facts: {exc}") from None
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in data.items()
    ):
        raise EpisodeError(f"{path}: episode facts must be a JSON object of strings")
    return data


def update_sidecar(
    h5_path: Path | str, update: Callable[[dict[str, str]], dict[str, str]]
) -> dict[str, str]:
    """Rewrite the sidecar as ``update(facts)`` under an exclusive lock on the dataset
    directory, atomically; an exception from ``update`` leaves it untouched."""
    h5_path = Path(h5_path)
    if not h5_path.is_file():
        raise EpisodeError(f"{h5_path}: no such HDF5 episode")
    fd = os.open(h5_path.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        facts = update(read_sidecar(h5_path))
        write_atomic(sidecar_path(h5_path), json.dumps(facts, indent=1, sort_keys=True) + "\n")
    finally:
        os.close(fd)
    return facts


def is_hdf5_episode(path: Path) -> bool:
    """True for an ``*.hdf5`` file (a candidate ACT episode)."""
    return path.suffix == SUFFIX and path.is_file()


def _array(f: Any, name: str, where: str, length: int | None) -> np.ndarray:
    if name not in f:
        raise EpisodeError(f"{where}: missing dataset {name} (not an ALOHA/ACT episode)")
    ds = f[name]
    if ds.ndim != 2 or ds.shape[1] != 14 or not np.issubdtype(ds.dtype, np.number):
        raise EpisodeError(
            f"{where}: {name} has shape {ds.shape} and dtype {ds.dtype}, expected (T, 14) numbers"
        )
    if length is not None and ds.shape[0] != length:
        raise EpisodeError(f"{where}: {name} has {ds.shape[0]} rows, {ACTION} has {length}")
    arr = np.asarray(ds[()], dtype=np.float64)
    if not np.isfinite(arr).all():
        t = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise EpisodeError(f"{where}: {name} has a non-finite value at sample {t}")
    return arr


def _images(
    f: Any, cameras: Sequence[str], length: int, where: str,
    resize_frame: Callable[[np.ndarray], np.ndarray] | None,
) -> dict[str, np.ndarray]:
    group = f.get(IMAGES)
    have = sorted(group) if group is not None else []
    out: dict[str, np.ndarray] = {}
    for cam in cameras:
        if cam not in have:
            raise EpisodeError(f"{where}: no camera {cam} ({IMAGES} has {have or 'none'})")
        ds = group[cam]
        if ds.ndim != 4 or ds.shape[0] != length or ds.shape[3] != 3 or ds.dtype != np.uint8:
            raise EpisodeError(
                f"{where}: {IMAGES}/{cam} has shape {ds.shape} and dtype {ds.dtype}, expected "
                f"({length}, H, W, 3) uint8"
            )
        frames = (ds[t] for t in range(length))
        out[cam] = np.stack([resize_frame(im) if resize_frame else im for im in frames])
    return out


def hdf5_length(path: Path) -> int:
    """Number of samples (``/action`` rows) of an HDF5 episode, from its header only."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if ACTION not in f or f[ACTION].ndim != 2:
                raise EpisodeError(f"{path}: missing dataset {ACTION} (not an ALOHA/ACT episode)")
            return int(f[ACTION].shape[0])
    except OSError as exc:
        raise EpisodeError(f"{path}: unreadable HDF5 file ({exc})") from None


def read_hdf5(
    path: Path | str,
    task: str | None = None,
    cameras: Sequence[str] = (),
    resize: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, Any]:
    """The fields of an :class:`~athena_ros.episodes.episode.Episode` from ``episode_N.hdf5``.

    ``cameras`` are the image streams to load (``/observations/images/<cam>``), each frame
    passed through ``resize`` when given. Facts come from the sidecar (:func:`read_sidecar`);
    without one the episode is a demo of ``task``. Raises :class:`EpisodeError`.
    """
    import h5py

    path = Path(path)
    custom = read_sidecar(path)
    try:
        with h5py.File(path, "r") as f:
            actions = _array(f, ACTION, str(path), None)
            if len(actions) == 0:
                raise EpisodeError(f"{path}: episode of length zero ({ACTION} has no rows)")
            qpos = _array(f, QPOS, str(path), len(actions))
            qvel = (_array(f, QVEL, str(path), len(actions)) if QVEL in f
                    else np.zeros_like(qpos))
            images = _images(f, cameras, len(actions), str(path), resize)
    except EpisodeError:
        raise
    except Exception as exc:  # h5py raises OSError, KeyError, ValueError on damaged files
        raise EpisodeError(f"{path}: unreadable HDF5 file ({type(exc).__name__}: {exc})") from exc
    custom.setdefault(F.KEY_LENGTH, str(len(actions)))
    try:
        episode_id = validate_name(custom.get(F.KEY_EPISODE_ID, path.stem))
    except InvalidNameError as exc:
        raise EpisodeError(f"{path}: {exc}") from None
    return {
        "path": path,
        "episode_id": episode_id,
        "dataset": custom.get(F.KEY_DATASET, path.parent.name),
        "kind": custom.get(F.KEY_KIND, F.KIND_DEMO),
        "task": custom.get(F.KEY_TASK, task or ""),
        "timestamps_ns": np.arange(len(actions), dtype=np.int64) * DT_NS,
        "qpos": qpos,
        "qvel": qvel,
        "actions": actions,
        "object_pose": None,
        "custom_data": custom,
        "images": images,
    }


class AlohaHdf5Reader(EpisodeReader):
    """``episode_N.hdf5`` files of an ACT dataset directory; cameras by name, frames resized to
    the spec's size (they are already one per sample, no synchronization)."""

    name = "aloha-hdf5"

    def recognizes(self, path: Path) -> bool:
        return is_hdf5_episode(path)

    def episode_name(self, path: Path) -> str:
        return path.stem

    def facts(self, path: Path) -> dict[str, str]:
        return {F.KEY_LENGTH: str(hdf5_length(path)),
                **F.check_facts(read_sidecar(path), str(path))}

    def read(self, path: Path, mapping: TopicMapping, task: str | None,
             spec: ObservationSpec | None) -> Episode:
        cams = spec.cameras if spec is not None else ()
        episode = Episode(**read_hdf5(path, task, cams,
                                      lambda im: resize_image(im, spec.image_size)))
        check_finite({a: getattr(episode, a) for a in ARRAYS}, episode.episode_id, path)
        return episode
