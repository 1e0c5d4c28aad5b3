"""LeRobot datasets (v2.0, v2.1 and v3.0) read as episodes, beside bags and HDF5 files.

A directory with ``meta/info.json`` is one LeRobot dataset (:mod:`.lerobot_meta` has the
layouts); its episodes are named ``episode_<index:06d>`` and addressed as
``<root>/episode_<index:06d>`` (a name, not a file). Rows come from the parquet files with
pyarrow: ``timestamp``, ``episode_index``, ``task_index`` and the mapping's columns. The state
and action columns become the 14 ALOHA columns through a topic mapping whose "topics" are
column names and whose joints are the column's feature ``names`` (the installed
``lerobot_aloha`` mapping has LeRobot's ALOHA names), so joints are found by name as in bags.
The sample clock is ``timestamp`` (snapped to the ``1/fps`` grid when it lies within LeRobot's
1e-4 s tolerance of it, so a 50 Hz episode has the same stamps as its bag). Camera frames come
from the videos (decoded with PyAV; in v3.0 the episode's time range of the concatenated file)
or from image columns, and are synchronized to the samples by timestamp as a bag's are
(:func:`~.base.synchronize`); a camera is named by its key without ``observation.images.``.

Facts (kind, label, task override) come from the sidecar beside the dataset
(:func:`.lerobot_meta.read_sidecar`); without one an episode is a demo of its LeRobot task,
whose text becomes a name (lower case, runs of other characters as ``_``) when it is not one.
Malformed input is refused naming the file: a missing column, rows that are not the
episode's, a v3.0 row range past the end of its file, a video with fewer frames than the
episode has samples, an unknown codebase version.
"""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from athena_ros.episodes import facts as F
from athena_ros.episodes.episode import Episode
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import NAME_RE, validate_name
from athena_ros.episodes.mapping import TopicMapping, episode_arrays
from athena_ros.episodes.observation import ObservationSpec, camera_name, resize
from athena_ros.episodes.readers.base import ARRAYS, EpisodeReader, check_finite, synchronize
from athena_ros.episodes.readers.lerobot import meta as M

#: LeRobot's tolerance between a timestamp and its frame time (``tolerance_s``).
TOLERANCE_S = 1e-4
REQUIRED = ("timestamp", "episode_index")


def task_name(text: str) -> str:
    """A LeRobot task text as a task name: itself when it is one, else a slug of it."""
    if NAME_RE.fullmatch(text) and ".." not in text:
        return text
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", text.strip().lower()).strip("_.-")
    return re.sub(r"\.{2,}", ".", slug)[:128] or "task"


def stamps_ns(seconds: np.ndarray, fps: float) -> np.ndarray:
    """Times in ns; on the exact ``1/fps`` grid when every time is within 1e-4 s of it."""
    t = np.asarray(seconds, dtype=np.float64)
    k = np.round(t * fps)
    if len(t) and np.abs(t - k / fps).max() < TOLERANCE_S:
        return np.round(k * (1e9 / fps)).astype(np.int64)
    return np.round(t * 1e9).astype(np.int64)


def split(path: Path) -> tuple[Path, int]:
    """(dataset root, episode index) of an episode path ``<root>/episode_NNNNNN``."""
    match = M.EPISODE_RE.fullmatch(path.name)
    if not match or not M.is_root(path.parent):
        raise EpisodeError(f"{path}: not an episode of a LeRobot dataset")
    return path.parent, int(match.group(1))


def episode_meta(path: Path) -> tuple[M.LeRobotMeta, M.EpisodeMeta]:
    root, index = split(path)
    meta = M.load_meta(root)
    if index not in meta.episodes:
        raise EpisodeError(f"{path}: episode {index} is not in {root / 'meta'}")
    return meta, meta.episodes[index]


def _index_range(path: Path) -> tuple[int, int]:
    """[first, last + 1) of a data file's global ``index`` column, from the row groups'
    statistics when written, else from the column itself."""
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(path).metadata
    col = meta.schema.names.index("index")
    stats = [meta.row_group(g).column(col).statistics for g in range(meta.num_row_groups)]
    if stats and all(s is not None and s.has_min_max for s in stats):
        return int(min(s.min for s in stats)), int(max(s.max for s in stats)) + 1
    index = pq.read_table(path, columns=["index"]).column("index").to_numpy()
    return (int(index.min()), int(index.max()) + 1) if len(index) else (0, 0)


def _table(meta: M.LeRobotMeta, ep: M.EpisodeMeta, columns: list[str]) -> Any:
    """The episode's rows of ``columns`` (pyarrow Table), checked: columns present, rows the
    episode's, a v3.0 range inside its file."""
    import pyarrow.parquet as pq

    where = str(ep.data_file)
    try:
        schema = pq.read_schema(ep.data_file)
    except Exception as exc:  # missing or damaged file
        raise EpisodeError(f"{where}: unreadable parquet file ({exc})") from None
    wanted = list(dict.fromkeys([*REQUIRED, *columns, "task_index", "index"]))
    if missing := [c for c in (*REQUIRED, *columns) if c not in schema.names]:
        raise EpisodeError(f"{where}: missing column(s) {', '.join(missing)} (it has "
                           f"{', '.join(schema.names)})")
    present = [c for c in wanted if c in schema.names]
    try:
        if ep.rows is None:
            table = pq.read_table(ep.data_file, columns=present)
        else:  # v3.0: only the episode's rows, after checking they are in the file
            if "index" not in schema.names:
                raise EpisodeError(f"{where}: missing column index (v3.0 rows are found by it)")
            first, end = _index_range(ep.data_file)
            lo, hi = ep.rows
            if hi > end or lo < first or hi <= lo:
                raise EpisodeError(
                    f"{where}: episode {ep.index}'s rows [{lo}, {hi}) (meta/episodes) point "
                    f"past the file's rows [{first}, {end})")
            table = pq.read_table(ep.data_file, columns=present,
                                  filters=[("index", ">=", lo), ("index", "<", hi)])
    except EpisodeError:
        raise
    except Exception as exc:
        raise EpisodeError(f"{where}: unreadable parquet file ({exc})") from None
    owners = np.unique(table.column("episode_index").to_numpy())
    if list(owners) != [ep.index]:
        raise EpisodeError(f"{where}: rows of episode(s) {owners.tolist()} where episode "
                           f"{ep.index} was expected")
    if table.num_rows != ep.length:
        raise EpisodeError(f"{where}: episode {ep.index} has {table.num_rows} rows, "
                           f"meta says length {ep.length}")
    return table


def vectors(table: Any, column: str, where: str) -> np.ndarray:
    """A list-of-numbers column as a (rows, dim) float64 array."""
    col = table.column(column).combine_chunks()
    if col.null_count:
        raise EpisodeError(f"{where}: column {column} has {col.null_count} empty rows")
    try:
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    except Exception as exc:  # not a list column
        raise EpisodeError(f"{where}: column {column} is not a list of numbers ({exc})") from None
    n = table.num_rows
    if n == 0 or flat.size % n:
        raise EpisodeError(f"{where}: column {column} has rows of different lengths")
    return flat.reshape(n, flat.size // n)


def decode_video(video: M.Video, fps: float, size: tuple[int, int] | None, where: str,
                 limit: int | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """(stamps ns from the episode's start, frames) of one camera of one episode (its first
    ``limit`` frames when given)."""
    import av

    frames: list[np.ndarray] = []
    times: list[float] = []
    half = 0.5 / fps
    try:
        with av.open(str(video.file)) as container:
            stream = container.streams.video[0]
            if video.from_s > 0:
                container.seek(int(max(0.0, video.from_s - half) / stream.time_base),
                               stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else frame.time
                if t < video.from_s - half:
                    continue
                if (video.to_s is not None and t >= video.to_s - half) or len(frames) == limit:
                    break
                pixels = frame.to_ndarray(format="rgb24")
                frames.append(resize(pixels, size) if size else pixels)
                times.append(t - video.from_s)
    except (OSError, av.error.FFmpegError, IndexError) as exc:
        raise EpisodeError(f"{video.file}: unreadable video ({exc}) for {where}") from None
    return stamps_ns(np.asarray(times), fps), frames


def first_frame(path: Path) -> np.ndarray | None:
    """The first frame of an episode's first camera (a report's thumbnail), or None."""
    meta, ep = episode_meta(Path(path))
    for video in ep.videos.values():
        _, frames = decode_video(video, meta.fps, None, str(path), limit=1)
        return frames[0] if frames else None
    return None


class LeRobotReader(EpisodeReader):
    """A LeRobot dataset root: its episodes, by index."""

    name = "lerobot"

    def recognizes(self, path: Path) -> bool:
        return bool(M.EPISODE_RE.fullmatch(path.name)) and M.is_root(path.parent)

    def claims_dataset(self, root: Path) -> bool:
        return M.is_root(root)

    def episodes(self, root: Path) -> list[Path]:
        if not M.is_root(root):
            return []
        return [root / ep.name for _, ep in sorted(M.load_meta(root).episodes.items())]

    def facts(self, path: Path) -> dict[str, str]:
        meta, ep = episode_meta(path)
        where = str(M.sidecar_path(meta.root))
        try:
            custom = F.check_facts(M.read_sidecar(meta.root).get(ep.name, {}), where)
            if F.KEY_EPISODE_ID in custom:  # ids name files of exports and caches
                validate_name(custom[F.KEY_EPISODE_ID])
        except ValueError as exc:
            raise EpisodeError(f"{where}: {ep.name}: {exc}") from None
        custom.setdefault(F.KEY_TASK, task_name(ep.tasks[0] if ep.tasks else ""))
        custom[F.KEY_LENGTH] = str(ep.length)
        return custom

    def read(self, path: Path, mapping: TopicMapping, task: str | None,
             spec: ObservationSpec | None) -> Episode:
        meta, ep = episode_meta(path)
        custom = self.facts(path)
        where = f"{path} (episode {ep.index}, {ep.data_file})"
        if missing := [t for t in mapping.topics if t not in meta.features]:
            raise EpisodeError(
                f"{path}: mapping {mapping.name} reads column(s) {', '.join(missing)}, which "
                f"the dataset does not have ({', '.join(meta.features)}); LeRobot ALOHA "
                "datasets read with --mapping lerobot_aloha")
        table = _table(meta, ep, list(mapping.topics))
        clock = stamps_ns(table.column("timestamp").to_numpy(), meta.fps)
        msgs = {}
        for topic in mapping.topics:
            values, names = vectors(table, topic, where), meta.names(topic)
            if values.shape[1] != len(names):
                raise EpisodeError(f"{where}: column {topic} has {values.shape[1]} values, "
                                   f"info.json names {len(names)}")
            msgs[topic] = [SimpleNamespace(name=names, position=row, velocity=()) for row in values]
        arrays = episode_arrays(mapping, {t: clock for t in mapping.topics}, msgs, where)
        series = {"qpos": arrays.qpos, "qvel": arrays.qvel, "actions": arrays.actions,
                  "object_pose": None}
        clock, images, gaps = arrays.clock, {}, {}
        if spec is not None and spec.cameras:
            frames = self._frames(meta, ep, table, spec, where)
            clock, series, images, gaps = synchronize(path, clock, series, frames, spec)
        check_finite({k: series[k] for k in ARRAYS}, ep.name, path)
        return Episode(
            path=path, episode_id=custom.get(F.KEY_EPISODE_ID, ep.name),
            dataset=custom.get(F.KEY_DATASET, meta.root.name),
            kind=custom.get(F.KEY_KIND, F.KIND_DEMO),
            task=custom.get(F.KEY_TASK) or task or "", timestamps_ns=clock,
            qpos=series["qpos"], qvel=series["qvel"], actions=series["actions"],
            object_pose=None, custom_data=custom, warnings=arrays.warnings, images=images,
            sync_gaps=gaps)

    def _frames(self, meta: M.LeRobotMeta, ep: M.EpisodeMeta, table: Any,
                spec: ObservationSpec, where: str) -> dict[str, tuple[list[int], list]]:
        by_name = {camera_name(k): k for k in meta.cameras}
        if missing := [c for c in spec.cameras if c not in by_name]:
            raise EpisodeError(f"{where}: no camera {', '.join(missing)} (the dataset has "
                               f"{sorted(by_name) or 'none'})")
        out = {}
        for cam in spec.cameras:
            key = by_name[cam]
            if meta.kind(key) == "video":
                stamps, frames = decode_video(ep.videos[key], meta.fps, spec.image_size, where)
                if len(frames) < ep.length:
                    raise EpisodeError(
                        f"{ep.videos[key].file}: camera {cam} has {len(frames)} frames for "
                        f"episode {ep.index}'s {ep.length} samples (the video is shorter)")
            else:
                stamps, frames = _image_column(meta, ep, key, spec, where)
            out[cam] = (list(stamps), frames)
        return out


def _image_column(meta: M.LeRobotMeta, ep: M.EpisodeMeta, key: str, spec: ObservationSpec,
                  where: str) -> tuple[np.ndarray, list[np.ndarray]]:
    """Frames of an image column (structs of PNG/JPEG ``bytes``), stamped by ``timestamp``."""
    import io

    from PIL import Image

    table = _table(meta, ep, [key])
    frames = []
    for i, cell in enumerate(table.column(key).to_pylist()):
        try:
            raw = cell["bytes"] if isinstance(cell, dict) else cell
            with Image.open(io.BytesIO(raw)) as img:
                frames.append(resize(np.asarray(img.convert("RGB")), spec.image_size))
        except Exception as exc:  # Pillow raises many kinds on damaged data
            raise EpisodeError(f"{where}: image {key} of row {i} does not decode: {exc}"
                               ) from None
    return stamps_ns(table.column("timestamp").to_numpy(), meta.fps), frames
