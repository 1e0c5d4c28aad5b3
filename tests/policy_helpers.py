"""Tiny synthetic episodes and policies for the policy tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from athena_ros.episodes import Episode, write_episode
from athena_ros.policy.config import PRESETS, PolicyConfig

TASK_NAMES = ("lift_left", "lift_right")


def synthetic_episode(
    task: str, seed: int, length: int = 30, episode_id: str | None = None
) -> Episode:
    rng = np.random.default_rng(seed)
    qpos = np.cumsum(rng.normal(scale=0.01, size=(length, 14)), axis=0)
    pose = np.tile([0.1, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0], (length, 1)) + rng.normal(
        scale=1e-3, size=(length, 7)
    )
    return Episode(
        path=Path("/nonexistent") / (episode_id or f"demo-{task}-{seed:04d}"),
        episode_id=episode_id or f"demo-{task}-{seed:04d}",
        dataset="synthetic",
        kind="demo",
        task=task,
        timestamps_ns=np.arange(length) * 20_000_000,
        qpos=qpos,
        qvel=rng.normal(size=(length, 14)),
        actions=qpos + 0.05,
        object_pose=pose,
    )


def write_synthetic_dataset(root: Path, dataset: str, per_task: int = 2, length: int = 30) -> Path:
    for task in TASK_NAMES:
        for i in range(per_task):
            ep = synthetic_episode(task, i, length)
            write_episode(
                root,
                dataset,
                ep.episode_id,
                kind="demo",
                task=task,
                qpos=ep.qpos,
                qvel=ep.qvel,
                actions=ep.actions,
                object_pose=ep.object_pose,
            )
    return root / dataset


def tiny_config(**kw) -> PolicyConfig:
    return PolicyConfig(
        tasks=TASK_NAMES, **{**PRESETS["tiny"], "horizon": 4, "execute": 2, "sample_steps": 2, **kw}
    )
