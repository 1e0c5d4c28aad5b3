"""Rollout labels in the bag's ``custom_data``, updated atomically with a history.

A label is success or failure of one rollout (return R = +1 / -1, paper Eq. 2). An operator's
label is final: a later automatic label is recorded in the history but does not replace it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import secrets
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError

log = logging.getLogger(__name__)

_SOURCES = frozenset({F.SOURCE_OPERATOR, F.SOURCE_AUTO})


def label_facts(
    custom: Mapping[str, str],
    success: bool,
    source: str,
    note: str = "",
    stamp_ns: int | None = None,
) -> tuple[dict[str, str], bool]:
    """Return ``custom`` with the label applied and appended to the history, and whether the
    label became current (False when an automatic label meets an operator label)."""
    if source not in _SOURCES:
        raise ValueError(f"label source must be one of {sorted(_SOURCES)}, got {source!r}")
    out = dict(custom)
    applied = not (source == F.SOURCE_AUTO and out.get(F.KEY_LABEL_SOURCE) == F.SOURCE_OPERATOR)
    label = F.LABEL_SUCCESS if success else F.LABEL_FAILURE
    try:
        history = json.loads(out.get(F.KEY_LABEL_HISTORY, "[]"))
    except (TypeError, json.JSONDecodeError) as exc:
        raise EpisodeError(f"unreadable label history: {exc}") from None
    if not isinstance(history, list):
        raise EpisodeError("unreadable label history: not a JSON list")
    history.append(
        {
            "label": label,
            "source": source,
            "note": note,
            "stamp_ns": time.time_ns() if stamp_ns is None else int(stamp_ns),
            "applied": applied,
        }
    )
    out[F.KEY_LABEL_HISTORY] = json.dumps(history)
    if applied:
        out[F.KEY_LABEL] = label
        out[F.KEY_LABEL_SOURCE] = source
    return out, applied


#: libyaml's parser where PyYAML was built with it: a dataset read parses every bag's
#: metadata.yaml, and the pure-Python parser took most of a 300-bag read.
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _parse_metadata(text: str, path: Path) -> dict[str, Any]:
    try:
        info = yaml.load(text, Loader=_SAFE_LOADER)["rosbag2_bagfile_information"]
    except (yaml.YAMLError, KeyError, TypeError) as exc:
        raise EpisodeError(f"{path}: unreadable bag metadata: {exc}") from exc
    if not isinstance(info, dict):
        raise EpisodeError(f"{path}: unreadable bag metadata")
    return info


def read_metadata(bag_dir: Path) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of ``bag_dir/metadata.yaml``."""
    path = Path(bag_dir) / "metadata.yaml"
    try:
        text = path.read_text(encoding="utf8")
    except FileNotFoundError:
        raise EpisodeError(f"{path}: missing (episode incomplete or not a bag)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise EpisodeError(f"{path}: unreadable bag metadata: {exc}") from exc
    return _parse_metadata(text, path)


def _real_dir(fd: int, bag_dir: Path) -> Path:
    """The directory ``fd`` is open on, symlinks resolved (Linux: /proc/self/fd)."""
    try:
        return Path(os.readlink(f"/proc/self/fd/{fd}"))
    except OSError:
        return bag_dir.resolve()


def _read_metadata_at(fd: int, real: Path) -> tuple[dict[str, Any], int]:
    """metadata.yaml of the directory ``fd`` (not through a symlink) and its mode bits."""
    path = real / "metadata.yaml"
    try:
        meta_fd = os.open("metadata.yaml", os.O_RDONLY | os.O_NOFOLLOW, dir_fd=fd)
    except FileNotFoundError:
        raise EpisodeError(f"{path}: missing (episode incomplete or not a bag)") from None
    except OSError as exc:
        raise EpisodeError(f"{path}: unreadable bag metadata: {exc}") from exc
    try:
        with os.fdopen(meta_fd, "rb") as meta:
            mode = os.fstat(meta.fileno()).st_mode & 0o7777
            text = meta.read().decode("utf8")
    except (OSError, UnicodeDecodeError) as exc:
        raise EpisodeError(f"{path}: unreadable bag metadata: {exc}") from exc
    return _parse_metadata(text, path), mode


def _replace_at(fd: int, text: str, mode: int) -> None:
    """:func:`athena_ros.atomic.write_atomic` for metadata.yaml of the directory
    ``fd`` (no path lookups)."""
    tmp = f".metadata.{secrets.token_hex(4)}.tmp"
    tmp_fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode, dir_fd=fd)
    try:
        with os.fdopen(tmp_fd, "w", encoding="utf8") as out:
            out.write(text)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, "metadata.yaml", src_dir_fd=fd, dst_dir_fd=fd)
        os.fsync(fd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp, dir_fd=fd)
        raise


def update_custom_data(
    bag_dir: Path | str,
    update: Callable[[dict[str, str]], dict[str, str]],
    within: Path | str | None = None,
) -> dict[str, str]:
    """Rewrite ``custom_data`` of ``bag_dir/metadata.yaml`` as ``update(custom_data)`` under an
    exclusive lock on the bag directory, atomically (temporary file, fsync, ``os.replace``, all
    relative to the open directory); return it. An exception from ``update`` leaves the file
    untouched. With ``within`` (the dataset directory), the directory actually opened, symlinks
    resolved, must lie inside it: a bag that is a symlink into another dataset is refused."""
    bag_dir = Path(bag_dir)
    try:
        fd = os.open(bag_dir, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as exc:
        raise EpisodeError(f"{bag_dir}: not an episode directory: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        real = _real_dir(fd, bag_dir)
        if within is not None:
            dataset_dir = Path(within).resolve()
            if not real.is_relative_to(dataset_dir) or real == dataset_dir:
                raise EpisodeError(f"{bag_dir} resolves to {real}, outside the dataset "
                                   f"{dataset_dir}; not written")
        info, mode = _read_metadata_at(fd, real)
        custom = info.get("custom_data") or {}
        if not isinstance(custom, dict):
            raise EpisodeError(f"{real / 'metadata.yaml'}: custom_data is not a mapping")
        try:
            info["custom_data"] = update(dict(custom))
        except EpisodeError as exc:
            raise EpisodeError(f"{real / 'metadata.yaml'}: {exc}") from None
        _replace_at(fd, yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False),
                    mode)
    finally:
        os.close(fd)
    return info["custom_data"]


def set_label(
    bag_dir: Path | str,
    success: bool,
    source: str = F.SOURCE_AUTO,
    note: str = "",
    stamp_ns: int | None = None,
    within: Path | str | None = None,
) -> bool:
    """Label the rollout bag at ``bag_dir``; return whether the label became current.

    metadata.yaml is rewritten by :func:`update_custom_data` (locked, atomic; with ``within``,
    only inside that dataset directory).
    """
    bag_dir = Path(bag_dir)
    result: dict[str, bool] = {}

    def apply(custom: dict[str, str]) -> dict[str, str]:
        kind = custom.get(F.KEY_KIND)
        if kind != F.KIND_ROLLOUT:
            raise EpisodeError(f"only rollouts are labeled, this is kind {kind!r}")
        out, result["applied"] = label_facts(custom, success, source, note, stamp_ns)
        return out

    update_custom_data(bag_dir, apply, within)
    applied = result["applied"]
    log.info(
        "label %s (%s) %s for %s",
        F.LABEL_SUCCESS if success else F.LABEL_FAILURE,
        source,
        "applied" if applied else "recorded, operator label kept",
        bag_dir,
    )
    return applied
