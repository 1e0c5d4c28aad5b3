"""The metadata of a LeRobot dataset: versions, features, tasks, episodes and their files.

A LeRobot dataset root holds ``meta/info.json`` (``codebase_version``, ``fps``, ``features``
with each column's dtype, shape and names, the ``data_path`` and ``video_path`` templates,
``chunks_size``). Two layouts are read:

* **v2.0 / v2.1**: one parquet file per episode (``data/chunk-{episode_chunk:03d}/episode_
  {episode_index:06d}.parquet``), one mp4 per episode and camera, ``meta/episodes.jsonl``
  (``episode_index``, ``tasks``, ``length``) and ``meta/tasks.jsonl`` (``task_index``,
  ``task``); ``episode_chunk = episode_index // chunks_size``.
* **v3.0**: episodes concatenated in chunked files (``data/chunk-{chunk_index:03d}/file-
  {file_index:03d}.parquet``, ``videos/{video_key}/chunk-.../file-....mp4``); the parquet
  files of ``meta/episodes/`` give each episode's ``data/chunk_index``, ``data/file_index``,
  its rows as the global ``index`` range ``[dataset_from_index, dataset_to_index)``, and per
  camera ``videos/{key}/chunk_index``, ``file_index``, ``from_timestamp`` and
  ``to_timestamp`` (seconds inside the concatenated video); ``meta/tasks.parquet`` maps task
  strings to ``task_index``.

Any other ``codebase_version`` is refused by name. Every path built from the templates must
stay inside the dataset root. The dataset's own files are never written: episode facts (kind,
label, task override) live in the sidecar ``<root>.athena.json`` beside the root, one object
of ``custom_data`` keys per episode id (:func:`update_sidecar`, written by ``athena-ros tag``).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from athena_ros.episodes.errors import EpisodeError

INFO = Path("meta") / "info.json"
V2, V3 = ("v2.0", "v2.1"), ("v3.0",)
VERSIONS = (*V2, *V3)
#: The version :mod:`.write` produces (and :mod:`.read` reads back).
WRITTEN = V3[0]
#: Episodes are named ``episode_<index, 6 digits>`` as LeRobot names their files.
EPISODE_RE = re.compile(r"^episode_(\d{6,})$")
V2_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V3_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_EPISODES = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS = "meta/tasks.parquet"
STATS = "meta/stats.json"


@dataclass(frozen=True)
class Video:
    """Where one camera's frames of one episode are: the file and its time range (s)."""

    file: Path
    from_s: float = 0.0
    to_s: float | None = None


@dataclass(frozen=True)
class EpisodeMeta:
    index: int
    length: int
    tasks: tuple[str, ...]
    data_file: Path
    rows: tuple[int, int] | None = None  # v3.0: global index range [from, to) in data_file
    videos: dict[str, Video] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"episode_{self.index:06d}"


@dataclass(frozen=True)
class LeRobotMeta:
    root: Path
    version: str
    fps: float
    features: dict[str, dict[str, Any]]
    episodes: dict[int, EpisodeMeta]

    def kind(self, key: str) -> str:
        return str(self.features.get(key, {}).get("dtype", ""))

    @property
    def cameras(self) -> list[str]:
        """Camera feature keys (``observation.images.<name>``): videos and image columns."""
        return [k for k in self.features if self.kind(k) in ("video", "image")]

    def names(self, key: str) -> list[str]:
        """The names of a vector column's entries (flattened from LeRobot's list, list of
        lists or ``{"motors": [...]}`` forms), else ``0 .. n-1``."""
        feat = self.features.get(key, {})
        names = feat.get("names")
        if isinstance(names, dict):
            names = next(iter(names.values()), None)
        if isinstance(names, list) and names and isinstance(names[0], list):
            names = names[0]
        if isinstance(names, list) and all(isinstance(n, str) for n in names) and names:
            return names
        dim = int((feat.get("shape") or [0])[0])
        return [str(i) for i in range(dim)]


def is_root(path: Path) -> bool:
    """True for a LeRobot dataset root (it has ``meta/info.json``)."""
    return (Path(path) / INFO).is_file()


def inside(root: Path, rel: str, where: str) -> Path:
    """``root / rel``, refused when it resolves outside the dataset root."""
    path = (root / rel).resolve()
    if not path.is_relative_to(root.resolve()):
        raise EpisodeError(f"{where}: path {rel!r} escapes the dataset root {root}")
    return path


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EpisodeError(f"{path}: unreadable ({exc})") from None


def _jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        lines = path.read_text(encoding="utf8").splitlines()
        return [json.loads(line) for line in lines if line.strip()]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EpisodeError(f"{path}: unreadable ({exc})") from None


def _parquet_rows(path: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path).to_pylist()
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError ... on damaged files
        raise EpisodeError(f"{path}: unreadable parquet file ({exc})") from None


def _v2_episodes(root: Path, info: dict[str, Any], cameras: list[str]) -> dict[int, EpisodeMeta]:
    tasks = {int(t["task_index"]): str(t["task"]) for t in _jsonl(root / "meta/tasks.jsonl")}
    data_t, video_t = info.get("data_path", V2_DATA), info.get("video_path") or V2_VIDEO
    chunk = int(info.get("chunks_size", 1000))
    out = {}
    for row in _jsonl(root / "meta/episodes.jsonl"):
        i = int(row["episode_index"])
        fmt = {"episode_chunk": i // chunk, "episode_index": i}
        out[i] = EpisodeMeta(
            index=i, length=int(row["length"]),
            tasks=tuple(str(t) for t in row.get("tasks") or ()) or (tasks.get(0, ""),),
            data_file=inside(root, data_t.format(**fmt), str(root)),
            videos={k: Video(inside(root, video_t.format(**fmt, video_key=k), str(root)))
                    for k in cameras})
    return out


def _v3_episodes(root: Path, info: dict[str, Any], cameras: list[str]) -> dict[int, EpisodeMeta]:
    data_t, video_t = info.get("data_path", V3_DATA), info.get("video_path") or V3_VIDEO
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise EpisodeError(f"{root}: v3.0 dataset without meta/episodes/*/*.parquet")
    out = {}
    for row in (r for f in files for r in _parquet_rows(f)):
        i = int(row["episode_index"])
        fmt = {"chunk_index": int(row["data/chunk_index"]),
               "file_index": int(row["data/file_index"])}
        videos = {}
        for k in cameras:
            vfmt = {"chunk_index": int(row[f"videos/{k}/chunk_index"]),
                    "file_index": int(row[f"videos/{k}/file_index"]), "video_key": k}
            videos[k] = Video(inside(root, video_t.format(**vfmt), str(root)),
                              float(row[f"videos/{k}/from_timestamp"]),
                              float(row[f"videos/{k}/to_timestamp"]))
        out[i] = EpisodeMeta(
            index=i, length=int(row["length"]), tasks=tuple(str(t) for t in row["tasks"]),
            data_file=inside(root, data_t.format(**fmt), str(root)),
            rows=(int(row["dataset_from_index"]), int(row["dataset_to_index"])), videos=videos)
    return out


def load_meta(root: Path | str) -> LeRobotMeta:
    """The metadata of the dataset at ``root``; EpisodeError for an unknown version or
    malformed meta files, naming the file."""
    root = Path(root)
    stamp = tuple((p.stat().st_mtime_ns if p.exists() else 0)
                  for p in (root / INFO, root / "meta/episodes.jsonl", root / "meta/episodes"))
    return _load(root.resolve(), stamp)


@lru_cache(maxsize=8)
def _load(root: Path, _stamp: tuple[int, ...]) -> LeRobotMeta:
    info = _json(root / INFO)
    if not isinstance(info, dict):
        raise EpisodeError(f"{root / INFO}: not a JSON object")
    version = str(info.get("codebase_version"))
    if version not in VERSIONS:
        raise EpisodeError(f"{root / INFO}: unknown LeRobot codebase_version {version!r}; "
                           f"this reader knows {', '.join(VERSIONS)}")
    features = info.get("features")
    if not isinstance(features, dict):
        raise EpisodeError(f"{root / INFO}: no features")
    cameras = [k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "video"]
    try:
        episodes = (_v3_episodes if version in V3 else _v2_episodes)(root, info, cameras)
    except (KeyError, TypeError, ValueError) as exc:
        raise EpisodeError(f"{root}: malformed LeRobot {version} episode metadata "
                           f"({type(exc).__name__}: {exc})") from None
    return LeRobotMeta(root, version, float(info.get("fps", 30)), features, episodes)


# ---- facts sidecar ----------------------------------------------------------------------
def sidecar_path(root: Path | str) -> Path:
    """``<root>.athena.json`` beside the dataset root."""
    root = Path(root)
    return root.parent / f"{root.name}.athena.json"


def read_sidecar(root: Path | str) -> dict[str, dict[str, str]]:
    """Episode id -> facts of the dataset (empty without a sidecar); EpisodeError if bad."""
    path = sidecar_path(root)
    if not path.exists():
        return {}
    data = _json(path)
    if not isinstance(data, dict) or not all(
        isinstance(v, dict) and all(isinstance(x, str) and isinstance(y, str)
                                    for x, y in v.items()) for v in data.values()):
        raise EpisodeError(f"{path}: episode facts must be a JSON object of objects of strings")
    return data


def update_sidecar(root: Path | str, episode: str,
                   update: Callable[[dict[str, str]], dict[str, str]]) -> dict[str, str]:
    """Rewrite the facts of ``episode`` as ``update(facts)`` under a lock on the directory
    holding the dataset, atomically (the other episodes' facts are kept)."""
    from athena_ros.atomic import write_atomic

    root = Path(root)
    fd = os.open(root.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        data = read_sidecar(root)
        data[episode] = update(dict(data.get(episode, {})))
        write_atomic(sidecar_path(root), json.dumps(data, indent=1, sort_keys=True) + "\n")
    finally:
        os.close(fd)
    return data[episode]
