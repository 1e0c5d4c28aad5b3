"""Make a small LeRobot export for ``make lerobot-check`` (run with the project's venv).

Writes, under OUT (replaced):

- ``bags/ds``: 8 episodes as rosbag2 bags (2 tasks, 3 demos and 1 labeled rollout each,
  40 steps at 50 Hz; two cameras, by default both 45 x 61: odd, so the export pads them
  to 46 x 62; ``--sizes`` sets others), with textured frames that move;
- ``result.json``: ``athena-ros curate --method random`` (no checkpoint needed);
- ``export``: ``athena-ros export result.json --format lerobot --rollouts``;
- ``expected.npz``: what the export must read as, per exported episode ``i``: ``task_i``,
  ``state_i``, ``action_i``, ``source_<camera>_i`` (the bag's frames at their recorded size;
  the source) and ``reader_<camera>_i`` (the frames athena_ros' own reader decodes from the
  export's mp4, mapping ``lerobot_aloha``, at the size ``meta/info.json`` gives).

``tests/scripts/lerobot_load_check.py OUT/export --expected OUT/expected.npz`` then loads the
export with LeRobot itself and compares.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from athena_ros.cli import main as cli
from athena_ros.episodes import write_episode
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.reader import load_episodes

CAMERAS = ("cam_high", "cam_left_wrist")
TASKS = ("lift_left", "lift_right")
LENGTH = 40


def frames_of(rng: np.random.Generator, hw: tuple[int, int], shade: int) -> np.ndarray:
    """(LENGTH, H, W, 3) uint8: a smooth gradient background with a bright bar that moves."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx * 255 // max(1, w - 1)), (yy * 255 // max(1, h - 1)),
                     np.full_like(xx, shade)], -1).astype(np.uint8)
    out = np.repeat(base[None], LENGTH, 0)
    speed = int(rng.integers(1, 4))
    for t in range(LENGTH):
        x = (t * speed) % w
        out[t, :, max(0, x - 3):x + 3] = (230, 200, 40)
    return out


def write_bags(root: Path, sizes: dict[str, tuple[int, int]]) -> Path:
    rng = np.random.default_rng(0)
    n = 0
    for task in TASKS:
        for kind, count in (("demo", 3), ("rollout", 1)):
            for _ in range(count):
                state = np.cumsum(rng.normal(scale=0.03, size=(LENGTH, 14)), 0)
                state[:, [6, 13]] = rng.uniform(0.1, 0.9, size=(LENGTH, 2))
                action = state + rng.normal(scale=0.01, size=state.shape)
                images = {c: frames_of(rng, hw, 40 + 80 * i)
                          for i, (c, hw) in enumerate(sizes.items())}
                write_episode(root, "ds", f"episode_{n:06d}", kind=kind, task=task,
                              qpos=state, actions=action, images=images,
                              success=None if kind == "demo" else bool(n % 2))
                n += 1
    return root / "ds"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--sizes", default="45x61,45x61",
                    help=f"HxW of {', '.join(CAMERAS)}, comma-separated")
    args = ap.parse_args(argv)
    sizes = {c: tuple(int(x) for x in hw.split("x"))
             for c, hw in zip(CAMERAS, args.sizes.split(","), strict=True)}
    out: Path = args.out
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    bags = write_bags(out / "bags", sizes)
    result, export = out / "result.json", out / "export"
    if cli(["curate", "--bags", str(bags), "--method", "random", "--ratio", "0.34",
            "--out", str(result), "--no-progress"]) != 0:
        return 1
    if cli(["export", str(result), "--to", str(export), "--format", "lerobot", "--rollouts",
            "--no-progress"]) != 0:
        return 1
    sidecar = json.loads((export.parent / f"{export.name}.athena.json").read_text())
    ids = [sidecar[f"episode_{i:06d}"]["athena.episode_id"] for i in range(len(sidecar))]
    features = json.loads((export / "meta/info.json").read_text())["features"]
    expected: dict[str, np.ndarray] = {}
    for cam in CAMERAS:  # one camera at a time: each read at its own size, not resized
        written = tuple(features[f"observation.images.{cam}"]["shape"][:2])
        for name, root, mapping, hw in (("source", bags, None, sizes[cam]),
                                         ("reader", export, "lerobot_aloha", written)):
            spec = ObservationSpec(object_pose=False, cameras=(cam,), image_size=hw)
            read, bad = load_episodes(root, ids, spec=spec, **(
                {"mapping": load_mapping(mapping)} if mapping else {}))
            by_id = {e.episode_id: e for e in read}
            if bad or sorted(by_id) != sorted(ids):
                print(f"{name}: {bad or sorted(by_id)} != {sorted(ids)}")
                return 1
            for i, e in enumerate(by_id[eid] for eid in ids):
                expected[f"{name}_{cam}_{i}"] = e.images[cam]
                if name == "source":
                    expected |= {f"task_{i}": np.array(e.task),
                                 f"state_{i}": e.qpos.astype(np.float32),
                                 f"action_{i}": e.actions.astype(np.float32)}
    np.savez_compressed(out / "expected.npz", **expected)
    print(f"lerobot export of {len(ids)} episodes: {export} (expected: {out / 'expected.npz'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
