"""MuJoCo ALOHA simulator, tasks, scripted experts and defect injectors (no rclpy).

Names are loaded on first use (PEP 562), so importing :mod:`athena_ros.sim.record` for
``athena-ros --help`` does not import mujoco.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "ARM_JOINTS": "env",
    "CONTROL_HZ": "env",
    "JOINT_NAMES": "env",
    "AlohaSim": "env",
    "Observation": "env",
    "FAMILIES": "tasks",
    "TASKS": "tasks",
    "TaskSpec": "tasks",
    "instance_key": "tasks",
    "EpisodeSpec": "recipes",
    "Recipe": "recipes",
    "corpus_specs": "recipes",
    "generate_corpus": "recipes",
    "load_recipe": "recipes",
    "DEFECTS": "defects",
    "ExpertEpisode": "dataset",
    "load_defect_params": "dataset",
    "load_task_mix": "dataset",
    "plan_dataset": "dataset",
    "run_expert": "dataset",
}
__all__ = [
    "ARM_JOINTS",
    "CONTROL_HZ",
    "DEFECTS",
    "FAMILIES",
    "JOINT_NAMES",
    "TASKS",
    "AlohaSim",
    "EpisodeSpec",
    "ExpertEpisode",
    "Observation",
    "Recipe",
    "TaskSpec",
    "corpus_specs",
    "generate_corpus",
    "instance_key",
    "load_defect_params",
    "load_recipe",
    "load_task_mix",
    "plan_dataset",
    "run_expert",
]

if TYPE_CHECKING:
    from athena_ros.sim.dataset import (
        ExpertEpisode,
        load_defect_params,
        load_task_mix,
        plan_dataset,
        run_expert,
    )
    from athena_ros.sim.defects import DEFECTS
    from athena_ros.sim.env import ARM_JOINTS, CONTROL_HZ, JOINT_NAMES, AlohaSim, Observation
    from athena_ros.sim.recipes import (
        EpisodeSpec,
        Recipe,
        corpus_specs,
        generate_corpus,
        load_recipe,
    )
    from athena_ros.sim.tasks import FAMILIES, TASKS, TaskSpec, instance_key


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value
