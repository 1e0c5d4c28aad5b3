"""A validator of LeRobot v3.0 datasets written from LeRobot's own reading rules
(``lerobot.datasets.lerobot_dataset`` and ``lerobot.datasets.utils``), not from our reader's:
pandas reads the meta files as LeRobot does, and a sample's task text is
``meta.tasks.iloc[task_index].name`` (the pandas index of ``meta/tasks.parquet``).

:func:`violations` returns one line per broken rule, each starting with the rule's name
(``tasks_index``, ``stats``, ``episode_stats``, ``timestamps``, ...), so a test can say which
rule an export breaks.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

REQUIRED_INFO = ("codebase_version", "fps", "features", "data_path", "total_episodes",
                 "total_frames", "total_tasks", "chunks_size")
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                   "dataset_from_index", "dataset_to_index")
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
STATS_KEYS = ("min", "max", "mean", "std", "count")
TOLERANCE_S = 1e-4  # LeRobot's tolerance_s


def violations(root: Path) -> list[str]:
    """Every rule of LeRobot's reading that the dataset at ``root`` breaks."""
    import pandas as pd

    info = json.loads((root / "meta/info.json").read_text())
    out = [f"info: no {k!r}" for k in REQUIRED_INFO if k not in info]
    if info.get("codebase_version") != "v3.0":
        out.append(f"info: codebase_version {info.get('codebase_version')!r} is not v3.0")
    if out:
        return out
    features = info["features"]
    videos = [k for k, f in features.items() if f.get("dtype") == "video"]
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    tasks.index.name = "task"  # as lerobot.datasets.utils.load_tasks does
    episodes = pd.concat([pd.read_parquet(f) for f in
                          sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))])
    out += [f"episodes: no column {c!r}" for c in EPISODE_COLUMNS if c not in episodes]
    out += [f"episodes: no column 'videos/{k}/{c}'" for k in videos for c in VIDEO_COLUMNS
            if f"videos/{k}/{c}" not in episodes]
    if out:
        return out
    out += _task_rules(tasks, episodes)
    out += _stats_rules(root, features, episodes)
    data = pd.concat([pd.read_parquet(root / info["data_path"].format(
        chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"])))
        for _, r in episodes.drop_duplicates(["data/chunk_index", "data/file_index"]).iterrows()])
    out += _row_rules(info, features, episodes, data, tasks)
    out += _video_rules(root, info, videos, episodes)
    return out


def _task_rules(tasks, episodes) -> list[str]:
    out = []
    if "task_index" not in tasks:
        return ["tasks_index: meta/tasks.parquet has no task_index column"]
    for i, text in enumerate(tasks.index):
        if not isinstance(text, str):
            out.append(f"tasks_index: meta/tasks.parquet's index holds {text!r}, not a task "
                       "text (LeRobot reads a sample's task as tasks.iloc[task_index].name)")
            break
        if int(tasks.iloc[i]["task_index"]) != i:
            out.append(f"tasks_index: row {i} has task_index {tasks.iloc[i]['task_index']}")
    known = set(tasks.index)
    for _, ep in episodes.iterrows():
        missing = [t for t in ep["tasks"] if t not in known]
        if missing:
            out.append(f"tasks_index: episode {ep['episode_index']} names tasks {missing} that "
                       "meta/tasks.parquet does not index")
    return out


def _stats_rules(root: Path, features: dict, episodes) -> list[str]:
    out = []
    path = root / "meta/stats.json"
    stats = json.loads(path.read_text()) if path.is_file() else {}
    for key, feat in features.items():
        if feat["dtype"] == "string":
            continue
        got = stats.get(key)
        if not got or any(s not in got for s in STATS_KEYS):
            out.append(f"stats: meta/stats.json has no {'/'.join(STATS_KEYS)} for {key!r}")
        elif feat["dtype"] in ("video", "image") and np.shape(got["mean"]) != (3, 1, 1):
            out.append(f"stats: {key!r} image stats have shape {np.shape(got['mean'])}, "
                       "LeRobot's are (3, 1, 1) per channel")
        for s in STATS_KEYS:
            if f"stats/{key}/{s}" not in episodes:
                out.append(f"episode_stats: meta/episodes has no 'stats/{key}/{s}'")
    return out


def _row_rules(info, features, episodes, data, tasks) -> list[str]:
    out = [f"data: no column {k!r}" for k, f in features.items()
           if f["dtype"] not in ("video",) and k not in data]
    if out:
        return out
    if int(info["total_frames"]) != len(data) or int(info["total_episodes"]) != len(episodes):
        out.append("info: totals differ from the files")
    index = data.set_index("index")
    for _, ep in episodes.iterrows():
        lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        rows = index.loc[lo:hi - 1]
        if len(rows) != int(ep["length"]) or set(rows["episode_index"]) != {ep["episode_index"]}:
            out.append(f"rows: episode {ep['episode_index']}'s index range is not its rows")
            continue
        # __getitem__: item["task"] = meta.tasks.iloc[item["task_index"]].name
        texts = {tasks.iloc[int(t)].name for t in rows["task_index"]}
        if texts != set(ep["tasks"]):
            out.append(f"tasks_index: episode {ep['episode_index']}'s samples read task "
                       f"{sorted(map(str, texts))}, its metadata says {list(ep['tasks'])}")
        ts = rows["timestamp"].to_numpy(np.float64)
        if np.abs(ts - rows["frame_index"].to_numpy() / info["fps"]).max() > TOLERANCE_S:
            out.append(f"timestamps: episode {ep['episode_index']} is off its 1/fps grid")
    return out


def _video_rules(root: Path, info, videos, episodes) -> list[str]:
    import av

    out = []
    for key in videos:
        for _, ep in episodes.iterrows():
            rel = info["video_path"].format(video_key=key,
                                            chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                                            file_index=int(ep[f"videos/{key}/file_index"]))
            lo, hi = ep[f"videos/{key}/from_timestamp"], ep[f"videos/{key}/to_timestamp"]
            with av.open(str(root / rel)) as container:
                stream = container.streams.video[0]
                times = [float(f.pts * stream.time_base) for f in container.decode(stream)]
            # every sample's query time (from_timestamp + timestamp) has a frame within tolerance
            queries = lo + np.arange(int(ep["length"])) / info["fps"]
            near = np.abs(np.asarray(times)[None, :] - queries[:, None]).min(1)
            if near.max() > TOLERANCE_S or hi > times[-1] + 1.5 / info["fps"]:
                out.append(f"video: {rel} has no frame within {TOLERANCE_S} s of episode "
                           f"{ep['episode_index']}'s queries")
    return out
