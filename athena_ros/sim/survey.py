"""Success of the scripted experts per task over seeds 0..N-1 (``athena-ros experts``)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any


def expert_success(
    tasks: Sequence[str],
    seeds: int,
    defect: str = "clean",
    config: str | None = None,
    on_task: Callable[[str, dict[str, Any], float], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """task -> success, episodes, rate, mean steps and failed seeds of the expert with
    ``defect`` (strengths from ``config``). Where the recorded labels differ from what the
    robot executed (jitter), also how many of them succeed replayed open loop.
    ``on_task(task, result, seconds)`` is called after each task.

    Raises ValueError for an unknown defect or task, or fewer than one seed.
    """
    from athena_ros.sim.dataset import load_defect_params, run_expert
    from athena_ros.sim.defects import check_defect
    from athena_ros.sim.env import AlohaSim
    from athena_ros.sim.tasks import TASKS

    check_defect(defect)
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; known: {sorted(TASKS)}")
    if seeds < 1:
        raise ValueError("--seeds must be at least 1")
    sim = AlohaSim()
    results = {}
    for task in tasks:
        params = load_defect_params(config, task)[defect]
        start = time.perf_counter()
        episodes = [run_expert(task, s, defect, sim, params) for s in range(seeds)]
        ok = sum(e.success for e in episodes)
        relabelled = [e for e in episodes if e.executed is not None]
        results[task] = {
            "success": ok,
            "episodes": len(episodes),
            "rate": ok / len(episodes),
            "mean_steps": sum(len(e) for e in episodes) / len(episodes),
            "failed_seeds": [e.seed for e in episodes if not e.success],
        }
        if relabelled:  # labels differ from what the robot executed: would they work?
            results[task]["labels_replayed_success"] = sum(
                _replay_labels(sim, e) for e in relabelled)
            results[task]["labels_replayed"] = len(relabelled)
        if on_task is not None:
            on_task(task, results[task], time.perf_counter() - start)
    return results


def _replay_labels(sim, episode) -> bool:
    """Success of executing an episode's recorded labels open loop from its reset."""
    sim.reset(episode.task, episode.seed)
    for action in episode.actions:
        sim.step(action)
    return bool(sim.success())
