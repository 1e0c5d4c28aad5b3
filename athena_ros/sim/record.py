"""Scripted simulator demonstrations written as episode bags (``athena-ros record-sim``).

Episode ``i`` of a task is ``demo-<task>-<i:04d>``; its defect and seed go into the bag's
simulator ground truth only. Re-running into the same directory skips complete episodes.
:func:`record_recipe` records a recipe of :mod:`athena_ros.sim.recipes` (the many-task pool,
the pretraining corpus).

``--cameras`` also records the simulator's cameras: each is rendered at every control step
at the simulator's resolution (240x320, what ``athena-ros eval`` renders) and downsampled to
``--image-size`` exactly as a vision policy's input is (bilinear, antialiased), then written
as rgb8 ``sensor_msgs/Image`` on ``/<camera>/camera/color/image_rect_raw`` with the step's
stamp, the topics ``sim_robot`` publishes and ``train --obs images`` reads.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

ALL_TASKS = ("lift_right", "lift_left", "transfer_cube", "place_on_target")

log = logging.getLogger(__name__)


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


def record_dataset(out: Path, tasks: Sequence[str], episodes: int, mix: str | None = None,
                   seed: int = 0, cameras: Sequence[str] | None = None,
                   image_size: tuple[int, int] = (24, 32)) -> dict:
    """Record ``episodes`` scripted demos per task into the dataset directory ``out``.

    ``mix`` is a defect-mix YAML (None: clean demos); ``cameras`` the simulator cameras also
    recorded (None: none; empty: all). Returns the summary: the dataset, per task the episodes
    written and the expert's successes, and how many complete episodes were skipped.
    Raises ValueError for an unknown camera.
    """
    from athena_ros.sim import load_task_mix, plan_dataset

    tasks = list(tasks)
    mix_of = {t: {"clean": 1.0} for t in tasks} if mix is None else load_task_mix(mix)
    plan = plan_dataset(tasks, episodes, mix_of, seed)
    return record_plan(out, plan, mix, cameras, image_size)


def record_recipe(out: Path, recipe: str, cameras: Sequence[str] | None = None,
                  image_size: tuple[int, int] = (24, 32)) -> dict:
    """Record a recipe (:mod:`athena_ros.sim.recipes`: the benchmark pool, the pretraining
    corpus) into ``out``, as :func:`record_dataset` does; a recipe that says
    ``only_successful`` writes no failed expert episode (counted as ``left_out``)."""
    from athena_ros.sim.recipes import load_recipe

    r = load_recipe(recipe)
    summary = record_plan(out, r.plan(), r.path, cameras, image_size, r.only_successful)
    return {**summary, "recipe": r.path}


def record_plan(out: Path, plan: Sequence[tuple[str, int, str]], mix: str | None = None,
                cameras: Sequence[str] | None = None, image_size: tuple[int, int] = (24, 32),
                only_successful: bool = False) -> dict:
    """Record the planned (task, seed, defect) episodes into ``out``, strengths from the
    defect-mix YAML ``mix`` (None: the default config). Episode ``i`` of a task in plan
    order is ``demo-<task>-<i:04d>``; with ``only_successful`` a failed one is not written.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless camera rendering, before mujoco loads
    from athena_ros import progress
    from athena_ros.episodes import list_episodes, write_episode
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.sim import AlohaSim, load_defect_params, run_expert
    from athena_ros.sim.env import CAMERAS

    cameras = () if cameras is None else tuple(cameras or CAMERAS)
    if unknown := [c for c in cameras if c not in CAMERAS]:
        raise ValueError(f"unknown camera(s) {unknown}; known: {sorted(CAMERAS)}")
    observe = camera_frames(cameras, image_size) if cameras else None
    tasks = list(dict.fromkeys(task for task, _, _ in plan))
    params = {t: load_defect_params(mix, t) for t in tasks}  # per-task strengths
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = {i.episode_id for i in list_episodes(out) if i.ok}
    sim = AlohaSim(render=False)
    counts: dict[str, int] = {}
    summary: dict[str, dict[str, int]] = {}
    for task, episode_seed, defect in progress.bar(plan, desc=f"record {out.name}"):
        index = counts.get(task, 0)
        counts[task] = index + 1
        episode_id = f"demo-{task}-{index:04d}"
        row = summary.setdefault(task, {"episodes": 0, "expert_success": 0})
        if episode_id in done:
            continue
        shutil.rmtree(out / episode_id, ignore_errors=True)  # an incomplete earlier attempt
        ep = run_expert(task, episode_seed, defect, sim, params[task][defect], observe)
        if only_successful and not ep.success:
            row["left_out"] = row.get("left_out", 0) + 1
            continue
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
    return {"dataset": str(out), "written": summary, "skipped": len(done)}
