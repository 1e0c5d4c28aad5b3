"""Write episodes as a LeRobot **v3.0** dataset (what ``athena-ros export --format lerobot``
produces), with pyarrow and PyAV.

Layout (:mod:`athena_ros.episodes.readers.lerobot_meta`): all rows in
``data/chunk-000/file-000.parquet`` (``observation.state`` and ``action`` as float32 lists
named in ALOHA order, ``timestamp`` from the episode's start, ``frame_index``,
``episode_index`` re-indexed 0..n-1 in the order given, global ``index``, ``task_index``);
per camera one concatenated mp4 ``videos/observation.images.<camera>/chunk-000/file-000.mp4``
(H.264, yuv420p); ``meta/episodes/chunk-000/file-000.parquet`` with each episode's length,
tasks, row range and video time range; ``meta/tasks.parquet``; ``meta/stats.json`` (min, max,
mean, std, count of the vector columns); ``meta/info.json`` with the totals. The episodes'
athena facts (source id, kind, label) go to the sidecar beside the dataset, as for any
LeRobot dataset, so reading the export back gives the source's ids.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.episodes import facts as F
from athena_ros.episodes.topics import JOINT_NAMES

VERSION = "v3.0"
DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def fps_of(episodes: Sequence[Any]) -> int:
    """The episodes' sample rate (median step of the first episode with two samples)."""
    for e in episodes:
        if e.length > 1:
            return max(1, int(round(1e9 / float(np.median(np.diff(e.timestamps_ns))))))
    return 50


def write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    """H.264 (yuv420p) of (N, H, W, 3) uint8 frames; odd sizes are padded by one pixel."""
    import av

    h, w = frames.shape[1:3]
    pad = ((0, 0), (0, h % 2), (0, w % 2), (0, 0))
    frames = np.pad(frames, pad, mode="edge") if h % 2 or w % 2 else frames
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18", "g": "10"}
        for img in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        container.mux(stream.encode())


def _stats(values: np.ndarray) -> dict[str, list[float]]:
    return {"min": values.min(0).tolist(), "max": values.max(0).tolist(),
            "mean": values.mean(0).tolist(), "std": values.std(0).tolist(),
            "count": [int(len(values))]}


def _features(cameras: Mapping[str, tuple[int, int]], fps: int) -> dict[str, Any]:
    vec = {"dtype": "float32", "shape": [len(JOINT_NAMES)], "names": list(JOINT_NAMES)}
    scalar = {"shape": [1], "names": None}
    return {
        "observation.state": vec, "action": vec,
        **{video_key(c): {"dtype": "video", "shape": [h, w, 3],
                          "names": ["height", "width", "channels"],
                          "info": {"video.fps": fps, "video.codec": "h264",
                                   "video.pix_fmt": "yuv420p"}}
           for c, (h, w) in cameras.items()},
        "timestamp": {"dtype": "float32", **scalar},
        **{k: {"dtype": "int64", **scalar}
           for k in ("frame_index", "episode_index", "index", "task_index")},
    }


def write_lerobot(root: Path, episodes: Sequence[Any],
                  frames: Mapping[str, Sequence[np.ndarray]] | None = None) -> dict[str, Any]:
    """Write ``episodes`` (:class:`~athena_ros.episodes.Episode`) as a v3.0 dataset at
    ``root`` (created); ``frames``: camera -> one (T, H, W, 3) array per episode. Returns the
    sidecar facts by new episode name (the caller writes them beside ``root``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    frames = frames or {}
    fps = fps_of(episodes)
    tasks = sorted({e.task for e in episodes})
    cols: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp",
                                             "frame_index", "episode_index", "index",
                                             "task_index")}
    meta: dict[str, list] = {}
    sidecar: dict[str, dict[str, str]] = {}
    start, t0 = 0, 0.0
    for i, e in enumerate(episodes):
        n = e.length
        cols["observation.state"] += list(e.qpos.astype(np.float32))
        cols["action"] += list(e.actions.astype(np.float32))
        cols["timestamp"] += list(((e.timestamps_ns - e.timestamps_ns[0]) / 1e9)
                                  .astype(np.float32))
        cols["frame_index"] += list(range(n))
        cols["episode_index"] += [i] * n
        cols["index"] += list(range(start, start + n))
        cols["task_index"] += [tasks.index(e.task)] * n
        row: dict[str, Any] = {
            "episode_index": i, "tasks": [e.task], "length": n, "data/chunk_index": 0,
            "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + n,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for cam in frames:
            key = f"videos/{video_key(cam)}"
            row |= {f"{key}/chunk_index": 0, f"{key}/file_index": 0,
                    f"{key}/from_timestamp": t0, f"{key}/to_timestamp": t0 + n / fps}
        for k, v in row.items():
            meta.setdefault(k, []).append(v)
        facts = {F.KEY_EPISODE_ID: e.episode_id, F.KEY_KIND: e.kind, F.KEY_TASK: e.task}
        if e.label:
            facts[F.KEY_LABEL] = e.label
        sidecar[f"episode_{i:06d}"] = facts
        start, t0 = start + n, t0 + n / fps
    vec = pa.list_(pa.float32())
    table = pa.table({
        "observation.state": pa.array(cols["observation.state"], type=vec),
        "action": pa.array(cols["action"], type=vec),
        "timestamp": pa.array(cols["timestamp"], type=pa.float32()),
        **{k: pa.array(cols[k], type=pa.int64())
           for k in ("frame_index", "episode_index", "index", "task_index")}})
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, root / DATA)
    pq.write_table(pa.table(meta), root / EPISODES)
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "task": tasks}),
                   root / "meta" / "tasks.parquet")
    sizes = {}
    for cam, per_episode in frames.items():
        video = np.concatenate(list(per_episode))
        sizes[cam] = tuple(int(s) + int(s) % 2 for s in video.shape[1:3])  # as encoded
        write_mp4(root / "videos" / video_key(cam) / "chunk-000" / "file-000.mp4", video, fps)
    stats = {k: _stats(np.stack(cols[k])) for k in ("observation.state", "action")}
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=1), encoding="utf8")
    info = {
        "codebase_version": VERSION, "robot_type": "aloha", "fps": fps,
        "total_episodes": len(episodes), "total_frames": start, "total_tasks": len(tasks),
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": ("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                       if frames else None),
        "features": _features(sizes, fps),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4), encoding="utf8")
    return sidecar
