"""Write episodes as a LeRobot **v3.0** dataset (what ``athena-ros export --format lerobot``
produces), with pyarrow, pandas and PyAV, laid out as LeRobot's own writer lays it out and
read back by LeRobot's rules (``lerobot.datasets``: ``meta.tasks.iloc[task_index].name``
is a sample's task text, so the text is ``meta/tasks.parquet``'s pandas index).

Layout (:mod:`.meta`): all rows in ``data/chunk-000/file-000.parquet`` (``observation.state``
and ``action`` as float32 lists named in ALOHA order, ``timestamp`` from the episode's start,
``frame_index``, ``episode_index`` re-indexed 0..n-1 in the order given, global ``index``,
``task_index``); per camera one concatenated mp4 ``videos/observation.images.<camera>/
chunk-000/file-000.mp4`` (H.264, yuv420p); ``meta/episodes/chunk-000/file-000.parquet`` with
each episode's length, tasks, row range, video time range and its ``stats/<feature>/<stat>``
columns; ``meta/tasks.parquet`` (index ``task``: the text; column ``task_index``);
``meta/stats.json`` (min, max, mean, std, count and the q01..q99 quantiles of every numeric
feature, and of each camera per channel in [0, 1] with shape (3, 1, 1), as LeRobot computes
image stats); ``meta/info.json`` with the totals. The episodes' athena facts (source id,
kind, label) go to the sidecar beside the dataset, as for any LeRobot dataset, so reading the
export back gives the source's ids (an exported stretch's: its own, with its source and range).
With ``weights`` (a ``weights`` curation) every row also has a ``sample_weight`` (float32, in
[0, 1]), a feature with its stats like the others.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.episodes import facts as F
from athena_ros.episodes.readers.lerobot import meta as M
from athena_ros.episodes.topics import JOINT_NAMES

CHUNK = {"chunk_index": 0, "file_index": 0}
DATA = M.V3_DATA.format(**CHUNK)
EPISODES = M.V3_EPISODES.format(**CHUNK)
NUMERIC = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
           "task_index")
WEIGHT = "sample_weight"  # the frame's weight of a ``weights`` curation, when exported with one
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: Frames per episode and camera that image stats are computed from (LeRobot samples too).
IMAGE_SAMPLES = 100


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


def stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature stats of rows ``values`` (N, D) over the rows: min, max, mean,
    std, count and the quantiles ``q01`` .. ``q99``."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
    out |= {f"q{round(q * 100):02d}": np.quantile(v, q, axis=0) for q in QUANTILES}
    return {**{k: a.tolist() for k, a in out.items()}, "count": [len(v)]}


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """Stats of a camera's (T, H, W, 3) uint8 frames as LeRobot computes them: up to
    :data:`IMAGE_SAMPLES` evenly spaced frames, values in [0, 1], per channel, each of shape
    (3, 1, 1); ``count`` is the frames sampled."""
    pick = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), IMAGE_SAMPLES)).round())
    px = frames[pick.astype(int)].reshape(-1, 3) / 255.0
    flat = stats(px)
    return {k: ([[[x]] for x in v] if k != "count" else [len(pick)]) for k, v in flat.items()}


def _features(cameras: Mapping[str, tuple[int, int]], fps: int, weighted: bool = False
              ) -> dict[str, Any]:
    vec = {"dtype": "float32", "shape": [len(JOINT_NAMES)], "names": list(JOINT_NAMES)}
    scalar = {"shape": [1], "names": None}
    return {
        "observation.state": vec, "action": vec,
        **{video_key(c): {"dtype": "video", "shape": [h, w, 3],
                          "names": ["height", "width", "channels"],
                          "info": {"video.height": h, "video.width": w, "video.fps": fps,
                                   "video.codec": "h264", "video.pix_fmt": "yuv420p",
                                   "video.is_depth_map": False, "video.channels": 3,
                                   "has_audio": False}}
           for c, (h, w) in cameras.items()},
        "timestamp": {"dtype": "float32", **scalar},
        **{k: {"dtype": "int64", **scalar}
           for k in ("frame_index", "episode_index", "index", "task_index")},
        **({WEIGHT: {"dtype": "float32", **scalar}} if weighted else {}),
    }


def _columns(episodes: Sequence[Any], tasks: list[str],
             weights: Sequence[np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The data file's columns, all episodes' rows concatenated (``sample_weight`` too when
    ``weights`` gives each episode's)."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in NUMERIC}
    if weights is not None:
        cols[WEIGHT] = [np.asarray(w, dtype=np.float32) for w in weights]
    start = 0
    for i, e in enumerate(episodes):
        n = e.length
        cols["observation.state"].append(e.qpos.astype(np.float32))
        cols["action"].append(e.actions.astype(np.float32))
        cols["timestamp"].append(((e.timestamps_ns - e.timestamps_ns[0]) / 1e9)
                                 .astype(np.float32))
        cols["frame_index"].append(np.arange(n))
        cols["episode_index"].append(np.full(n, i))
        cols["index"].append(np.arange(start, start + n))
        cols["task_index"].append(np.full(n, tasks.index(e.task)))
        start += n
    return {k: np.concatenate(v) for k, v in cols.items()}


def _episode_rows(episodes: Sequence[Any], cols: dict[str, np.ndarray],
                  frames: Mapping[str, Sequence[np.ndarray]], fps: int) -> dict[str, list]:
    """``meta/episodes``' columns: each episode's facts, files, ranges and stats."""
    meta: dict[str, list] = {}
    start, t0 = 0, 0.0
    for i, e in enumerate(episodes):
        n = e.length
        row: dict[str, Any] = {
            "episode_index": i, "tasks": [e.task], "length": n,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": start, "dataset_to_index": start + n,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for cam in frames:
            key = f"videos/{video_key(cam)}"
            row |= {f"{key}/chunk_index": 0, f"{key}/file_index": 0,
                    f"{key}/from_timestamp": t0, f"{key}/to_timestamp": t0 + n / fps}
        for k in cols:
            row |= {f"stats/{k}/{s}": v for s, v in stats(cols[k][start:start + n]).items()}
        for cam, per_episode in frames.items():
            row |= {f"stats/{video_key(cam)}/{s}": v
                    for s, v in image_stats(per_episode[i]).items()}
        for k, v in row.items():
            meta.setdefault(k, []).append(v)
        start, t0 = start + n, t0 + n / fps
    return meta


def write_lerobot(root: Path, episodes: Sequence[Any],
                  frames: Mapping[str, Sequence[np.ndarray]] | None = None,
                  weights: Sequence[np.ndarray] | None = None) -> dict[str, Any]:
    """Write ``episodes`` (:class:`~athena_ros.episodes.Episode`) as a v3.0 dataset at
    ``root`` (created); ``frames``: camera -> one (T, H, W, 3) array per episode;
    ``weights``: one (T,) array of sample weights per episode (the ``sample_weight`` column).
    Returns the sidecar facts by new episode name (the caller writes them beside ``root``)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    frames = frames or {}
    fps = fps_of(episodes)
    tasks = sorted({e.task for e in episodes})
    cols = _columns(episodes, tasks, weights)
    vec = pa.list_(pa.float32())
    table = pa.table({
        "observation.state": pa.array(list(cols["observation.state"]), type=vec),
        "action": pa.array(list(cols["action"]), type=vec),
        "timestamp": pa.array(cols["timestamp"], type=pa.float32()),
        **{k: pa.array(cols[k], type=pa.int64())
           for k in ("frame_index", "episode_index", "index", "task_index")},
        **({WEIGHT: pa.array(cols[WEIGHT], type=pa.float32())} if WEIGHT in cols else {})})
    for rel in (DATA, EPISODES):
        (root / rel).parent.mkdir(parents=True)
    pq.write_table(table, root / DATA)
    pq.write_table(pa.table(_episode_rows(episodes, cols, frames, fps)), root / EPISODES)
    # LeRobot's own form: the text is the index (meta.tasks.iloc[task_index].name).
    pd.DataFrame({"task_index": range(len(tasks))},
                 index=pd.Index(tasks, name="task")).to_parquet(root / M.TASKS)
    sizes = {}
    for cam, per_episode in frames.items():
        video = np.concatenate(list(per_episode))
        sizes[cam] = tuple(int(s) + int(s) % 2 for s in video.shape[1:3])  # as encoded
        write_mp4(root / M.V3_VIDEO.format(video_key=video_key(cam), **CHUNK), video, fps)
    all_stats = {k: stats(cols[k]) for k in cols}
    all_stats |= {video_key(c): image_stats(np.concatenate(list(v))) for c, v in frames.items()}
    (root / M.STATS).write_text(json.dumps(all_stats, indent=1), encoding="utf8")
    n_frames = int(len(cols["index"]))
    info = {
        "codebase_version": M.WRITTEN, "robot_type": "aloha", "fps": fps,
        "total_episodes": len(episodes), "total_frames": n_frames, "total_tasks": len(tasks),
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": M.V3_DATA, "video_path": M.V3_VIDEO if frames else None,
        "features": _features(sizes, fps, WEIGHT in cols),
    }
    (root / M.INFO).write_text(json.dumps(info, indent=4), encoding="utf8")
    return {f"episode_{i:06d}": _facts(e) for i, e in enumerate(episodes)}


def _facts(e: Any) -> dict[str, str]:
    facts = {F.KEY_EPISODE_ID: e.episode_id, F.KEY_KIND: e.kind, F.KEY_TASK: e.task}
    if e.label:
        facts[F.KEY_LABEL] = e.label
    for key in (F.KEY_SOURCE_EPISODE_ID, F.KEY_SOURCE_RANGE):  # an exported stretch's origin
        if key in e.custom_data:
            facts[key] = e.custom_data[key]
    return facts
