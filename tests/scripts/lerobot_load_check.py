"""Load an ``athena-ros export --format lerobot`` dataset with LeRobot itself and compare.

Run with a Python that has ``lerobot`` installed (``make lerobot-check`` makes one in
build/lerobot_env), never the project's: this script imports neither athena_ros nor the tests.

    lerobot_load_check.py EXPORT_DIR [--expected EXPECTED.npz]

Checks, reading the files themselves with pyarrow for the truth:

- ``LeRobotDataset(repo_id="local/athena_export", root=EXPORT_DIR)`` (hub offline) opens the
  export; its length, episodes, fps and features are those of ``meta/info.json``;
- every sample: ``task`` is the task TEXT of its episode (``meta/episodes``' ``tasks``, and the
  ``meta/tasks.parquet`` index at its ``task_index``), not a row number; ``observation.state``,
  ``action``, ``timestamp``, ``frame_index``, ``episode_index`` and ``index`` equal the parquet
  row; each camera decodes (LeRobot's default video backend) at the sample's timestamp to a
  (3, H, W) float frame of the feature's shape;
- with ``--expected`` (``lerobot_make_export.py``): the state, action and task equal the
  source episode's, and each decoded frame is within ``--reader-tol`` levels of the frame
  athena_ros' reader decodes from the same mp4, within ``--source-mean`` levels (mean) of
  the source bag's frame (H.264 is lossy) and closer to it than to its neighbours' frames;
- ``meta.stats`` has every feature, the cameras' per channel with shape (3, 1, 1) and a mean
  close to the decoded frames' mean;
- ``delta_timestamps`` (an action chunk, a past frame) pads at the episodes' ends as LeRobot
  does, a one-episode ``episodes=[..]`` subset reads that episode's rows, a DataLoader collates
  batches, and LeRobot's ``delete_episodes`` rewrites the export (reading ``meta/episodes``'
  stats) into a dataset that LeRobot loads again.

Prints a short summary; exits 1 on any mismatch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before huggingface_hub is imported
_HOME = tempfile.TemporaryDirectory(prefix="lerobot_check_hf_")
os.environ.setdefault("HF_HOME", _HOME.name)  # datasets' cache: not the user's
os.environ.setdefault("HF_LEROBOT_HOME", str(Path(_HOME.name) / "lerobot"))

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

REPO_ID = "local/athena_export"


class Check:
    def __init__(self) -> None:
        self.failures: list[str] = []
        self.counts: dict[str, int] = {}

    def __call__(self, what: str, ok: bool, detail: str = "") -> bool:
        self.counts[what] = self.counts.get(what, 0) + 1
        if not ok:
            self.failures.append((what, detail))
        return ok

    def report(self) -> list[str]:
        """One line per kind of failure: how many, and the first."""
        first: dict[str, tuple[int, str]] = {}
        for what, detail in self.failures:
            n, d = first.get(what, (0, detail))
            first[what] = (n + 1, d)
        return [f"FAIL {what} ({n} of {self.counts[what]}): first {d}"
                for what, (n, d) in first.items()]


def read_truth(root: Path) -> dict:
    """The export's files read with pyarrow and json only."""
    info = json.loads((root / "meta/info.json").read_text())
    rows = pq.ParquetDataset(sorted((root / "data").rglob("*.parquet"))).read().to_pydict()
    order = np.argsort(rows["index"])
    rows = {k: [v[i] for i in order] for k, v in rows.items()}
    episodes = pq.ParquetDataset(
        sorted((root / "meta/episodes").rglob("*.parquet"))).read().to_pydict()
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pandas()
    return {"info": info, "rows": rows, "episodes": episodes, "tasks": tasks}


def to_uint8(frame) -> np.ndarray:
    """LeRobot's (3, H, W) float frame in [0, 1] -> (H, W, 3) uint8."""
    return (frame.permute(1, 2, 0).numpy() * 255.0).round().clip(0, 255).astype(np.uint8)


def check_samples(ds, truth: dict, expected, args, check: Check) -> dict:
    import torch

    info, rows, episodes, tasks = (truth[k] for k in ("info", "rows", "episodes", "tasks"))
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    ep_task = dict(zip(episodes["episode_index"], (t[0] for t in episodes["tasks"]), strict=True))
    diffs = {k: {"reader_max": 0, "source_mean": 0.0, "source_max": 0} for k in video_keys}
    sums = {k: np.zeros(3) for k in video_keys}
    for i in range(len(ds)):
        item = ds[i]
        ep, frame = int(rows["episode_index"][i]), int(rows["frame_index"][i])
        where = f"sample {i} (episode {ep}, frame {frame})"
        task = item["task"]
        check("task is text", isinstance(task, str) and not task.isdigit(),
              f"{where}: task {task!r}")
        check("task of the episode", task == ep_task[ep], f"{where}: {task!r} != {ep_task[ep]!r}")
        check("task index", task == tasks.index[int(rows["task_index"][i])],
              f"{where}: {task!r} != tasks.parquet row {rows['task_index'][i]}")
        for key in ("observation.state", "action"):
            got = item[key].numpy()
            check(key, np.array_equal(got, np.asarray(rows[key][i], np.float32)),
                  f"{where}: {got} != parquet {rows[key][i]}")
        for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            got = item[key].item()
            want = np.float32(rows[key][i]) if key == "timestamp" else rows[key][i]
            check(key, got == want, f"{where}: {got} != parquet {want}")
        if expected is not None:
            check("task of the source", task == str(expected[f"task_{ep}"]),
                  f"{where}: {task!r} != source {str(expected[f'task_{ep}'])!r}")
            for key, name in (("observation.state", "state"), ("action", "action")):
                check(f"{key} of the source",
                      np.array_equal(item[key].numpy(), expected[f"{name}_{ep}"][frame]),
                      f"{where}: {key} differs from the source")
        for key in video_keys:
            h, w, c = info["features"][key]["shape"]
            img = item.get(key)
            if not check(f"{key} decoded", isinstance(img, torch.Tensor)
                         and tuple(img.shape) == (c, h, w) and img.dtype == torch.float32,
                         f"{where}: {None if img is None else (tuple(img.shape), img.dtype)}"):
                continue
            check(f"{key} in [0, 1]", 0.0 <= float(img.min()) and float(img.max()) <= 1.0,
                  f"{where}: [{float(img.min())}, {float(img.max())}]")
            px = to_uint8(img)
            sums[key] += px.reshape(-1, 3).mean(0) / 255.0
            if expected is None:
                continue
            cam = key.removeprefix("observation.images.")
            ours = expected[f"reader_{cam}_{ep}"][frame]
            d = int(np.abs(px.astype(int) - ours.astype(int)).max())
            diffs[key]["reader_max"] = max(diffs[key]["reader_max"], d)
            check(f"{key} vs our reader", d <= args.reader_tol,
                  f"{where}: max |LeRobot - athena reader| = {d} levels")
            src = expected[f"source_{cam}_{ep}"][frame]
            (sh, sw), (h, w) = src.shape[:2], px.shape[:2]
            if not check(f"{key} at the source's size", (h, w) == (sh + sh % 2, sw + sw % 2),
                         f"the export has {h}x{w} frames of the source's {sh}x{sw} (resized, "
                         "not kept at the recorded size padded to even)"):
                continue
            sd = np.abs(px[:sh, :sw].astype(int) - src.astype(int))
            diffs[key]["source_mean"] = max(diffs[key]["source_mean"], float(sd.mean()))
            diffs[key]["source_max"] = max(diffs[key]["source_max"], int(sd.max()))
            check(f"{key} vs the source", sd.mean() <= args.source_mean,
                  f"{where}: mean |LeRobot - source bag| = {sd.mean():.2f} levels")
            for t in (frame - 1, frame + 1):  # the frame of its own time, not a neighbour's
                if 0 <= t < len(expected[f"source_{cam}_{ep}"]):
                    other = expected[f"source_{cam}_{ep}"][t].astype(int)
                    od = float(np.abs(px[:sh, :sw].astype(int) - other).mean())
                    check(f"{key} frame alignment", sd.mean() <= od,
                          f"{where}: closer to the source's frame {t} ({od:.2f} levels) than "
                          f"to its own ({sd.mean():.2f})")
    means = {k: s / max(1, len(ds)) for k, s in sums.items()}
    return {"diffs": diffs, "means": means}


def check_stats(ds, truth: dict, means: dict, check: Check) -> None:
    stats = ds.meta.stats or {}
    for key, feat in truth["info"]["features"].items():
        if not check("stats present", key in stats, f"meta.stats has no {key!r}"):
            continue
        for s in ("min", "max", "mean", "std", "count"):
            check("stats present", s in stats[key], f"meta.stats[{key!r}] has no {s!r}")
        if feat["dtype"] == "video":
            for s in ("min", "max", "mean", "std"):
                shape = np.shape(stats[key].get(s))
                check("image stats shape", shape == (3, 1, 1),
                      f"meta.stats[{key!r}][{s!r}] has shape {shape}, not (3, 1, 1)")
            mean = np.asarray(stats[key]["mean"]).reshape(3)
            check("image stats mean", np.abs(mean - means[key]).max() < 0.03,
                  f"{key}: stats mean {mean.round(3)} vs decoded {means[key].round(3)}")


def check_training_use(root: Path, truth: dict, check: Check) -> None:
    """What a training script does with it: chunks and past frames, a subset, a DataLoader."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info, rows, episodes = truth["info"], truth["rows"], truth["episodes"]
    fps = info["fps"]
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    horizon = 5
    delta = {"action": [t / fps for t in range(horizon)],
             **{k: [-1 / fps, 0.0] for k in video_keys[:1]}}
    ds = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta)
    for ep, lo, hi in zip(episodes["episode_index"], episodes["dataset_from_index"],
                          episodes["dataset_to_index"], strict=True):
        for i in (lo, hi - 2):  # the first and the next-to-last sample of each episode
            item = ds[i]
            chunk, pad = item["action"].numpy(), item["action_is_pad"].numpy()
            want_pad = np.array([i + t >= hi for t in range(horizon)])
            check("action chunk padding", np.array_equal(pad, want_pad),
                  f"episode {ep} sample {i}: action_is_pad {pad} != {want_pad}")
            for t in range(horizon):
                j = min(i + t, hi - 1)  # LeRobot repeats the episode's last row as padding
                check("action chunk rows", np.array_equal(chunk[t], rows["action"][j]),
                      f"episode {ep} sample {i}+{t}: not parquet row {j}")
            for key in video_keys[:1]:
                frames = item[key]
                check("past frame", tuple(frames.shape)[0] == 2
                      and bool(item[f"{key}_is_pad"][0]) == (i == lo),
                      f"episode {ep} sample {i}: {tuple(frames.shape)}, "
                      f"pad {item[f'{key}_is_pad'].tolist()}")
    last = episodes["episode_index"][-1]
    sub = LeRobotDataset(REPO_ID, root=root, episodes=[last])
    lo, hi = episodes["dataset_from_index"][-1], episodes["dataset_to_index"][-1]
    check("episodes subset", len(sub) == hi - lo, f"episodes=[{last}]: {len(sub)} != {hi - lo}")
    for k in range(0, len(sub), max(1, len(sub) // 4)):
        item = sub[k]
        check("episodes subset", item["index"].item() == lo + k
              and np.array_equal(item["action"].numpy(), rows["action"][lo + k]),
              f"episodes=[{last}] sample {k}: index {item['index'].item()} != {lo + k}")
    loader = torch.utils.data.DataLoader(LeRobotDataset(REPO_ID, root=root), batch_size=16,
                                         shuffle=True, num_workers=0)
    batch = next(iter(loader))
    check("DataLoader batch", isinstance(batch["task"], list)
          and all(isinstance(t, str) and not t.isdigit() for t in batch["task"])
          and tuple(batch["action"].shape) == (16, len(rows["action"][0])),
          f"batch task {batch['task'][:3]}, action {tuple(batch['action'].shape)}")


def check_rewrite(root: Path, truth: dict, work: Path, check: Check) -> str:
    """LeRobot's own delete_episodes: rewrites data, videos and meta from our export."""
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes = truth["episodes"]
    if len(episodes["episode_index"]) < 2:
        return "skipped (one episode)"
    out = work / "deleted_first"
    try:
        new = delete_episodes(LeRobotDataset(REPO_ID, root=root), [0], output_dir=out,
                              repo_id="local/athena_export_deleted")
        new = LeRobotDataset("local/athena_export_deleted", root=out)
    except Exception as exc:  # noqa: BLE001 (reported as a failure, whatever LeRobot raised)
        check("delete_episodes", False, f"{type(exc).__name__}: {exc}")
        return "failed"
    n = episodes["dataset_to_index"][-1] - episodes["dataset_to_index"][0]
    check("delete_episodes", len(new) == n and new.num_episodes == len(episodes["length"]) - 1,
          f"{len(new)} samples in {new.num_episodes} episodes")
    first = episodes["dataset_to_index"][0]
    item = new[0]
    check("delete_episodes task", item["task"] == episodes["tasks"][1][0],
          f"first sample: task {item['task']!r} != {episodes['tasks'][1][0]!r}")
    check("delete_episodes rows", np.array_equal(item["action"].numpy(),
                                                 truth["rows"]["action"][first]),
          f"first sample: action differs from the export's row {first}")
    kept = np.asarray(truth["rows"]["action"][first:], np.float64)  # stats aggregated by
    stats = new.meta.stats or {}  # LeRobot from our meta/episodes stats/* columns
    for s, want in (("min", kept.min(0)), ("max", kept.max(0)), ("mean", kept.mean(0))):
        got = np.asarray(stats.get("action", {}).get(s, np.nan), np.float64)
        check("delete_episodes stats", np.allclose(got, want, rtol=1e-5, atol=1e-6),
              f"action {s} of the kept episodes: {got} != {want}")
    for key, feat in truth["info"]["features"].items():
        if feat["dtype"] == "video":
            got = np.shape(stats.get(key, {}).get("mean"))
            check("delete_episodes image stats", got == (3, 1, 1),
                  f"{key} mean of shape {got}, not (3, 1, 1)")
    return f"{new.num_episodes} episodes, {len(new)} samples"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("export", type=Path)
    ap.add_argument("--expected", type=Path, help="expected.npz of lerobot_make_export.py")
    ap.add_argument("--reader-tol", type=int, default=2,
                    help="largest |LeRobot - athena reader| per pixel, levels of 255")
    ap.add_argument("--source-mean", type=float, default=8.0,
                    help="largest mean |LeRobot - source frame|, levels of 255")
    args = ap.parse_args(argv)
    root = args.export.resolve()

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import get_safe_default_codec

    check = Check()
    truth = read_truth(root)
    info = truth["info"]
    expected = np.load(args.expected) if args.expected else None
    try:
        ds = LeRobotDataset(REPO_ID, root=root)
    except Exception as exc:  # noqa: BLE001
        print(f"FAIL: LeRobot {lerobot.__version__} refused {root}: {type(exc).__name__}: {exc}")
        return 1
    check("dataset", len(ds) == info["total_frames"] and ds.num_episodes
          == info["total_episodes"] and ds.fps == info["fps"],
          f"{len(ds)} samples, {ds.num_episodes} episodes, fps {ds.fps} vs info.json")
    check("features", set(ds.features) >= set(info["features"]),
          f"missing {set(info['features']) - set(ds.features)}")
    found = check_samples(ds, truth, expected, args, check)
    check_stats(ds, truth, found["means"], check)
    check_training_use(root, truth, check)
    with tempfile.TemporaryDirectory(prefix="lerobot_check_") as work:
        rewrite = check_rewrite(root, truth, Path(work), check)

    print(f"LeRobot {lerobot.__version__} (codebase {info['codebase_version']}, video backend "
          f"{get_safe_default_codec()}) read {root}:")
    print(f"  {ds.num_episodes} episodes, {len(ds)} samples at {ds.fps} fps, tasks "
          f"{sorted(set(truth['tasks'].index))}, cameras "
          f"{[k for k, f in info['features'].items() if f['dtype'] == 'video']}")
    for key, d in found["diffs"].items():
        if expected is not None:
            print(f"  {key}: max |LeRobot - athena reader| {d['reader_max']} levels; vs the "
                  f"source bag: mean <= {d['source_mean']:.2f}, max {d['source_max']}")
    print(f"  delete_episodes([0]) then reload: {rewrite}")
    print(f"  {sum(check.counts.values())} comparisons in {len(check.counts)} kinds, "
          f"{len(check.failures)} failed")
    for line in check.report():
        print(f"  {line}")
    return 1 if check.failures else 0


if __name__ == "__main__":
    sys.exit(main())
