"""LeRobot datasets (v2.1 and v3.0) written with pyarrow and PyAV directly, as LeRobot lays
them out (``lerobot.datasets.utils`` paths and meta files), not with athena_ros' own writer;
and the same episodes as rosbag2 bags for comparison."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from athena_ros.episodes import write_episode
from athena_ros.episodes.topics import JOINT_NAMES

FPS = 50
CAMERAS = ("cam_high", "cam_left_wrist")  # two of the simulator's, so bags read with our topics
HW = (16, 24)


@dataclass
class Ep:
    index: int
    task: str
    state: np.ndarray  # (T, 14) float32
    action: np.ndarray
    frames: dict[str, np.ndarray]  # camera -> (T, H, W, 3) uint8
    kind: str = "demo"
    label: str | None = None


def make_episodes(tasks=("lift_left", "lift_right"), demos=3, rollouts=2, length=30,
                  seed=0) -> list[Ep]:
    rng = np.random.default_rng(seed)
    out: list[Ep] = []
    for kind, n in (("demo", demos), ("rollout", rollouts)):
        for task in tasks:
            for k in range(n):
                state = np.cumsum(rng.normal(scale=0.03, size=(length, 14)), 0).astype(np.float32)
                state[:, [6, 13]] = rng.uniform(0.1, 0.9, size=(length, 2))
                action = (state + rng.normal(scale=0.01, size=state.shape)).astype(np.float32)
                frames = {}
                for c, cam in enumerate(CAMERAS):  # flat colours that move: codec friendly
                    f = np.full((length, *HW, 3), 40 + 60 * c, np.uint8)
                    for t in range(length):
                        x = (t * (k + 1)) % HW[1]
                        f[t, :, max(0, x - 4):x + 4] = (220, 180, 30)
                    frames[cam] = f
                label = None if kind == "demo" else ("success" if k % 2 == 0 else "failure")
                out.append(Ep(len(out), task, state, action, frames, kind, label))
    return out


def write_bags(root: Path, dataset: str, episodes: list[Ep]) -> Path:
    for e in episodes:
        write_episode(root, dataset, f"episode_{e.index:06d}", kind=e.kind, task=e.task,
                      qpos=e.state.astype(np.float64), actions=e.action.astype(np.float64),
                      images=e.frames, success=None if e.label is None else e.label == "success")
    return root / dataset


def write_mp4(path: Path, frames: np.ndarray, fps: int = FPS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "0", "g": "10"}
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def features(named: str = "list", images: str = "video") -> dict:
    names = {"list": list(JOINT_NAMES), "motors": {"motors": list(JOINT_NAMES)}}[named]
    vec = {"dtype": "float32", "shape": [14], "names": names}
    scalar = {"shape": [1], "names": None}
    return {
        "observation.state": vec, "action": vec,
        **{f"observation.images.{c}": {"dtype": images, "shape": [*HW, 3],
                                        "names": ["height", "width", "channels"],
                                        "info": {"video.fps": FPS, "video.codec": "h264"}}
           for c in CAMERAS},
        "timestamp": {"dtype": "float32", **scalar},
        **{k: {"dtype": "int64", **scalar}
           for k in ("frame_index", "episode_index", "index", "task_index")},
    }


def _rows(e: Ep, start: int, task_index: int) -> dict[str, pa.Array]:
    n = len(e.state)
    vec = pa.list_(pa.float32())
    return {
        "observation.state": pa.array(list(e.state), type=vec),
        "action": pa.array(list(e.action), type=vec),
        "timestamp": pa.array((np.arange(n) / FPS).astype(np.float32)),
        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        "episode_index": pa.array(np.full(n, e.index, dtype=np.int64)),
        "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
        "task_index": pa.array(np.full(n, task_index, dtype=np.int64)),
    }


def _info(version: str, episodes: list[Ep], tasks: list[str], images: str = "video",
          **paths) -> dict:
    return {"codebase_version": version, "robot_type": "aloha", "fps": FPS,
            "total_episodes": len(episodes), "total_frames": sum(len(e.state) for e in episodes),
            "total_tasks": len(tasks), "chunks_size": 1000,
            "splits": {"train": f"0:{len(episodes)}"}, **paths,
            "features": features("motors" if version == "v2.1" else "list", images)}


def write_v21(root: Path, episodes: list[Ep], images: str = "video") -> Path:
    """v2.1: one parquet and one mp4 per camera per episode (``images="image"``: PNG image
    columns in the parquet instead, as LeRobot's image features); episodes.jsonl,
    tasks.jsonl."""
    tasks = sorted({e.task for e in episodes})
    (root / "meta").mkdir(parents=True)
    start = 0
    for e in episodes:
        cols = _rows(e, start, tasks.index(e.task))
        if images == "image":
            image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            for cam in CAMERAS:
                cols[f"observation.images.{cam}"] = pa.array(
                    [{"bytes": png(f), "path": None} for f in e.frames[cam]], type=image)
        path = root / f"data/chunk-000/episode_{e.index:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)
        for cam in CAMERAS if images == "video" else ():
            write_mp4(root / f"videos/chunk-000/observation.images.{cam}/"
                      f"episode_{e.index:06d}.mp4", e.frames[cam])
        start += len(e.state)
    info = _info("v2.1", episodes, tasks, images,
                 data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 video_path="videos/chunk-{episode_chunk:03d}/{video_key}/"
                 "episode_{episode_index:06d}.mp4")
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e.index, "tasks": [e.task], "length": len(e.state)}) + "\n"
        for e in episodes))
    (root / "meta/tasks.jsonl").write_text("".join(
        json.dumps({"task_index": k, "task": t}) + "\n" for k, t in enumerate(tasks)))
    return root


def write_v30(root: Path, episodes: list[Ep], per_file: int = 6) -> Path:
    """v3.0: episodes concatenated, ``per_file`` to a data file and to a video file per
    camera; meta/episodes/chunk-000/file-000.parquet has each one's rows and video range."""
    tasks = sorted({e.task for e in episodes})
    groups = [episodes[i:i + per_file] for i in range(0, len(episodes), per_file)]
    meta_rows: dict[str, list] = {}
    start = 0
    for file_index, group in enumerate(groups):
        cols = [_rows(e, start + sum(len(g.state) for g in group[:k]), tasks.index(e.task))
                for k, e in enumerate(group)]
        table = pa.concat_tables([pa.table(c) for c in cols])
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for cam in CAMERAS:
            write_mp4(root / f"videos/observation.images.{cam}/chunk-000/"
                      f"file-{file_index:03d}.mp4", np.concatenate([e.frames[cam] for e in group]))
        t0 = 0.0
        for e in group:
            n = len(e.state)
            row = {"episode_index": e.index, "tasks": [e.task], "length": n,
                   "data/chunk_index": 0, "data/file_index": file_index,
                   "dataset_from_index": start, "dataset_to_index": start + n,
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for cam in CAMERAS:
                key = f"videos/observation.images.{cam}"
                row |= {f"{key}/chunk_index": 0, f"{key}/file_index": file_index,
                        f"{key}/from_timestamp": t0, f"{key}/to_timestamp": t0 + n / FPS}
            for k, v in row.items():
                meta_rows.setdefault(k, []).append(v)
            start += n
            t0 += n / FPS
    episodes_meta = root / "meta/episodes/chunk-000/file-000.parquet"
    episodes_meta.parent.mkdir(parents=True)
    pq.write_table(pa.table(meta_rows), episodes_meta)
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "task": tasks}),
                   root / "meta/tasks.parquet")
    info = _info("v3.0", episodes, tasks,
                 data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                 data_files_size_in_mb=100, video_files_size_in_mb=500)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root
