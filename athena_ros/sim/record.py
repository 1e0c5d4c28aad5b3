"""``athena-ros record-sim``: scripted simulator demonstrations written as episode bags.

Episode ``i`` of a task is ``demo-<task>-<i:04d>``; its defect and seed go into the bag's
simulator ground truth only. Re-running into the same directory skips complete episodes.

``--cameras`` also records the simulator's cameras: each is rendered at every control step
at the simulator's resolution (240x320, what ``athena-ros eval`` renders) and downsampled to
``--image-size`` exactly as a vision policy's input is (bilinear, antialiased), then written
as rgb8 ``sensor_msgs/Image`` on ``/<camera>/camera/color/image_rect_raw`` with the step's
stamp, the topics ``sim_robot`` publishes and ``train --obs images`` reads.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
from pathlib import Path

ALL_TASKS = ("lift_right", "lift_left", "transfer_cube", "place_on_target")

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", nargs="+", default=list(ALL_TASKS), help="task names")
    parser.add_argument("--episodes", type=int, required=True, help="episodes per task")
    parser.add_argument("--out", type=Path, required=True, help="dataset directory bags/<name>")
    parser.add_argument(
        "--mix", default=None, help="defect mix YAML (e.g. config/sim_tasks.yaml); default clean"
    )
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (episode seeds, order)")
    parser.add_argument(
        "--cameras", nargs="*", default=None, metavar="CAM",
        help="also record these simulator cameras (no names: all of cam_high, cam_left_wrist, "
        "cam_right_wrist), for training a policy with --obs images",
    )
    parser.add_argument("--image-size", default="24x32",
                        help="HxW the recorded camera frames are downsampled to")


def parse_size(text: str) -> tuple[int, int]:
    """``24x32`` -> (24, 32)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must be HxW, got {text!r}") from None
    if h < 4 or w < 4:
        raise ValueError(f"--image-size must be at least 4x4, got {text!r}")
    return h, w


def camera_frames(cameras: tuple[str, ...], size: tuple[int, int]):
    """``observe`` callback of ``run_expert``: camera -> (H, W, 3) uint8, rendered and
    resized as ``athena_ros.policy.rollout.camera_images`` does for a live policy."""
    from athena_ros.episodes.observation import resize

    def observe(sim) -> dict:
        return {c: resize(sim.render(c), size) for c in cameras}

    return observe


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless camera rendering, before mujoco loads
    from tqdm import tqdm

    from athena_ros.episodes import list_episodes, write_episode
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.sim import AlohaSim, load_defect_params, load_task_mix, plan_dataset, run_expert
    from athena_ros.sim.env import CAMERAS

    logging.basicConfig(level=logging.WARNING)
    cameras = () if args.cameras is None else tuple(args.cameras or CAMERAS)
    if unknown := [c for c in cameras if c not in CAMERAS]:
        print(f"record-sim: unknown camera(s) {unknown}; known: {sorted(CAMERAS)}")
        return 2
    try:
        size = parse_size(args.image_size)
    except ValueError as exc:
        print(f"record-sim: {exc}")
        return 2
    observe = camera_frames(cameras, size) if cameras else None
    mix = {t: {"clean": 1.0} for t in args.tasks} if args.mix is None else load_task_mix(args.mix)
    params = {t: load_defect_params(args.mix, t) for t in args.tasks}  # per-task strengths
    plan = plan_dataset(args.tasks, args.episodes, mix, args.seed)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    done = {i.episode_id for i in list_episodes(out) if i.ok}
    sim = AlohaSim(render=False)
    counts: dict[str, int] = {}
    summary: dict[str, dict[str, int]] = {}
    for task, seed, defect in tqdm(plan, desc=f"record {out.name}", dynamic_ncols=True):
        index = counts.get(task, 0)
        counts[task] = index + 1
        episode_id = f"demo-{task}-{index:04d}"
        row = summary.setdefault(task, {"episodes": 0, "expert_success": 0})
        if episode_id in done:
            continue
        shutil.rmtree(out / episode_id, ignore_errors=True)  # an incomplete earlier attempt
        ep = run_expert(task, seed, defect, sim, params[task][defect], observe)
        row["episodes"] += 1
        row["expert_success"] += int(ep.success)
        obs = ep.observations
        write_episode(
            out.parent,
            out.name,
            episode_id,
            kind=KIND_DEMO,
            task=task,
            qpos=[o.qpos for o in obs],
            qvel=[o.qvel for o in obs],
            object_pose=[o.object_pose for o in obs],
            actions=ep.actions,
            timestamps_ns=[round(o.time * 1e9) for o in obs],
            ground_truth={**ep.ground_truth, "seed": ep.seed, "expert_success": ep.success},
            images={c: [f[c] for f in ep.frames] for c in cameras},
        )
    sim.close()
    print(json.dumps({"dataset": str(out), "written": summary, "skipped": len(done)}, indent=2))
    return 0
