"""Rollout labels in the bag's ``custom_data``, updated atomically with a history.

A label is success or failure of one rollout (return R = +1 / -1, paper Eq. 2). An operator's
label is final: a later automatic label is recorded in the history but does not replace it.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import tempfile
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
    history = json.loads(out.get(F.KEY_LABEL_HISTORY, "[]"))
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


def read_metadata(bag_dir: Path) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of ``bag_dir/metadata.yaml``."""
    path = Path(bag_dir) / "metadata.yaml"
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf8"))
        info = doc["rosbag2_bagfile_information"]
    except FileNotFoundError:
        raise EpisodeError(f"{path}: missing (episode incomplete or not a bag)") from None
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise EpisodeError(f"{path}: unreadable bag metadata: {exc}") from exc
    if not isinstance(info, dict):
        raise EpisodeError(f"{path}: unreadable bag metadata")
    return info


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` through a temporary file in its directory, fsync and
    ``os.replace``: readers see the old or the new file, never a partial one."""
    path = Path(path)
    mode = path.stat().st_mode & 0o7777 if path.exists() else 0o644
    with tempfile.NamedTemporaryFile(
        "w", encoding="utf8", dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp",
        delete=False,
    ) as tmp:
        try:
            tmp.write(text)
            tmp.flush()
            os.fsync(tmp.fileno())
        except BaseException:
            os.unlink(tmp.name)
            raise
    os.chmod(tmp.name, mode)
    os.replace(tmp.name, path)


def update_custom_data(
    bag_dir: Path | str, update: Callable[[dict[str, str]], dict[str, str]]
) -> dict[str, str]:
    """Rewrite ``custom_data`` of ``bag_dir/metadata.yaml`` as ``update(custom_data)`` under an
    exclusive lock on the bag directory, atomically (:func:`write_atomic`); return it. An
    exception from ``update`` leaves the file untouched."""
    bag_dir = Path(bag_dir)
    fd = os.open(bag_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        info = read_metadata(bag_dir)
        info["custom_data"] = update(dict(info.get("custom_data") or {}))
        text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
        write_atomic(bag_dir / "metadata.yaml", text)
    finally:
        os.close(fd)
    return info["custom_data"]


def set_label(
    bag_dir: Path | str,
    success: bool,
    source: str = F.SOURCE_AUTO,
    note: str = "",
    stamp_ns: int | None = None,
) -> bool:
    """Label the rollout bag at ``bag_dir``; return whether the label became current.

    metadata.yaml is rewritten by :func:`update_custom_data` (locked, atomic).
    """
    bag_dir = Path(bag_dir)
    result: dict[str, bool] = {}

    def apply(custom: dict[str, str]) -> dict[str, str]:
        kind = custom.get(F.KEY_KIND)
        if kind != F.KIND_ROLLOUT:
            raise EpisodeError(
                f"{bag_dir / 'metadata.yaml'}: only rollouts are labeled, this is kind {kind!r}"
            )
        out, result["applied"] = label_facts(custom, success, source, note, stamp_ns)
        return out

    update_custom_data(bag_dir, apply)
    applied = result["applied"]
    log.info(
        "label %s (%s) %s for %s",
        F.LABEL_SUCCESS if success else F.LABEL_FAILURE,
        source,
        "applied" if applied else "recorded, operator label kept",
        bag_dir,
    )
    return applied
