"""Episode and dataset names, and bag paths that never escape their dataset."""

from __future__ import annotations

import re
import secrets
import time
from pathlib import Path

#: Names of datasets and episodes: a letter or digit, then letters, digits, ``_ . -``;
#: no path separators, no ``..``, at most 128 characters.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


class InvalidNameError(ValueError):
    """An episode id or dataset name that is not a safe single path component."""


def validate_name(name: str, what: str = "episode id") -> str:
    """Return ``name`` if it matches :data:`NAME_RE` and contains no ``..``; raise otherwise."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name) or ".." in name:
        raise InvalidNameError(f"invalid {what} {name!r}: expected {NAME_RE.pattern} without '..'")
    return name


def episode_dir(bag_root: Path | str, dataset: str, episode_id: str) -> Path:
    """``<bag_root>/<dataset>/<episode_id>``, resolved: the dataset directory inside the bag
    root and the episode inside the dataset directory. An episode directory that is a symlink
    out of its dataset (into another dataset under the same bag root, say) is refused."""
    root = Path(bag_root).resolve()
    dataset_dir = (root / validate_name(dataset, "dataset")).resolve()
    if not dataset_dir.is_relative_to(root):
        raise InvalidNameError(f"dataset path {dataset_dir} escapes the bag root {root}")
    path = (dataset_dir / validate_name(episode_id)).resolve()
    if not path.is_relative_to(dataset_dir) or path == dataset_dir:
        raise InvalidNameError(
            f"episode {episode_id!r} resolves to {path}, outside its dataset {dataset_dir}"
        )
    return path


def new_episode_id(kind: str, task: str) -> str:
    """A fresh id ``<kind>-<task>-<UTC time>-<random hex>`` for a live recording."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return validate_name(f"{kind}-{task}-{stamp}-{secrets.token_hex(3)}")


def read_ids(path: Path) -> list[str]:
    """Episode ids from a file: one a line, blank lines and '#' comments ignored."""
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    return [line for line in lines if line]
