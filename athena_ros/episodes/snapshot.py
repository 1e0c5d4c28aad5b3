"""What a reader saw of an episode that others may be writing while it reads.

- The recorder keeps a ``.recording`` marker in an episode directory from its first message
  until ``metadata.yaml`` is complete (:mod:`athena_ros.episodes.recording`): an episode with
  the marker is still being recorded and is skipped with that reason (:func:`recording_reason`).
- A bag without the marker whose data files change while it is read (another tool still
  recording into it) is skipped too: :func:`read_unchanged` compares its
  :func:`data_fingerprint` before and after the read. ``metadata.yaml`` and hidden files are
  left out of the fingerprint: labelers replace the metadata atomically through hidden
  temporaries (:func:`athena_ros.episodes.labels.update_custom_data`), so one read gets the
  old or the new facts, whole.
- :func:`label_state` says which label state a curation used: the label, its source and a
  digest of the facts (``custom_data``, label history included) that were read.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.recording import MARKER

T = TypeVar("T")

METADATA = "metadata.yaml"


def recording_reason(path: Path) -> str | None:
    """Why the episode at ``path`` must not be read yet, or None."""
    if path.is_dir() and (path / MARKER).exists():
        return f"{path}: still being recorded ({MARKER} marker present); skipped until it ends"
    return None


def data_fingerprint(path: Path) -> tuple[tuple[str, int, int, int], ...]:
    """(name, inode, size, mtime) of the episode's data files: its bag files (not
    ``metadata.yaml`` nor hidden files) or its HDF5 file. An episode that is no file of its
    own (a LeRobot dataset's ``ROOT/episode_NNNNNN``) has none: its reader checks the
    dataset's files itself."""
    if not path.exists():
        return ()
    files = [path] if path.is_file() else sorted(  # hidden: a labeler's temporaries
        p for p in path.iterdir() if p.is_file() and p.name != METADATA
        and not p.name.startswith("."))
    out = []
    for p in files:
        try:
            st = p.stat()
        except FileNotFoundError:
            continue
        out.append((p.name, st.st_ino, st.st_size, st.st_mtime_ns))
    return tuple(out)


def read_unchanged(path: Path, read: Callable[[], T]) -> T:
    """``read()`` of the episode at ``path``, refused (:class:`EpisodeError`, whatever the read
    raised) when its data files changed meanwhile or its recording marker appeared."""
    before = data_fingerprint(path)
    try:
        result = read()
    except EpisodeError:
        if data_fingerprint(path) == before and not recording_reason(path):
            raise
        result = None
    if result is None or data_fingerprint(path) != before or recording_reason(path):
        raise EpisodeError(f"{path}: its data files changed while it was read (still being "
                           "recorded?); skipped")
    return result


def facts_digest(custom: Mapping[str, str]) -> str:
    """First 16 hex digits of SHA-256 over the facts as read (sorted JSON)."""
    return hashlib.sha256(json.dumps(dict(custom), sort_keys=True).encode()).hexdigest()[:16]


def label_state(custom: Mapping[str, str]) -> dict[str, Any]:
    """The label state a curation read: label, its source and :func:`facts_digest`."""
    return {"label": custom.get(F.KEY_LABEL), "source": custom.get(F.KEY_LABEL_SOURCE),
            "facts_digest": facts_digest(custom)}
