"""MuJoCo ALOHA simulator, tasks, scripted experts and defect injectors (no rclpy)."""

from athena_ros.sim.dataset import (
    ExpertEpisode,
    load_defect_params,
    load_task_mix,
    plan_dataset,
    run_expert,
)
from athena_ros.sim.defects import DEFECTS
from athena_ros.sim.env import ARM_JOINTS, CONTROL_HZ, JOINT_NAMES, AlohaSim, Observation
from athena_ros.sim.tasks import TASKS, TaskSpec

__all__ = [
    "ARM_JOINTS",
    "CONTROL_HZ",
    "DEFECTS",
    "JOINT_NAMES",
    "TASKS",
    "AlohaSim",
    "ExpertEpisode",
    "Observation",
    "TaskSpec",
    "load_defect_params",
    "load_task_mix",
    "plan_dataset",
    "run_expert",
]
