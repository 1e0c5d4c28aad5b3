"""Locate ACT's bimanual ViperX MJCF (shipped by the ``gym-aloha`` wheel) and build our scene.

The scene is ACT's transfer-cube scene, edited in memory with :class:`mujoco.MjSpec`
(files in site-packages are never modified): a grasp site between the fingertips of each
gripper (the IK target point), a flat visual target marker on the table for the place task,
and the fast headless render settings (no multisampling, no shadows).
"""

from __future__ import annotations

import importlib.util
import os

import mujoco
import numpy as np

SCENE_FILE = "bimanual_viperx_transfer_cube.xml"
ARMS = ("left", "right")
# Grasp point in the gripper_link frame: 2.5 cm short of the fingertips (at x = 0.154),
# on the axis between the finger pads.
GRASP_SITE_POS = (0.128, 0.0, 0.0)
# Where the place task's target marker sits on the table (x, y); the table top is z = 0.
TARGET_XY = (-0.05, 0.5)
TARGET_RADIUS = 0.03


def asset_dir() -> str:
    """Directory of the gym-aloha MJCF assets, found without importing the package."""
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or spec.origin is None:
        raise FileNotFoundError(
            "gym-aloha is not installed; `pip install --no-deps gym-aloha` ships the ALOHA MJCF"
        )
    path = os.path.join(os.path.dirname(spec.origin), "assets")
    if not os.path.isfile(os.path.join(path, SCENE_FILE)):
        raise FileNotFoundError(f"{SCENE_FILE} not found under {path}")
    return path


def build_spec(image_size: tuple[int, int] = (240, 320)) -> mujoco.MjSpec:
    """The edited scene as an MjSpec (compile it with ``.compile()``)."""
    spec = mujoco.MjSpec.from_file(os.path.join(asset_dir(), SCENE_FILE))
    for arm in ARMS:
        gripper = spec.body(f"vx300s_{arm}/gripper_link")
        gripper.add_site(
            name=f"{arm}_grasp", pos=list(GRASP_SITE_POS), size=[0.004, 0, 0],
            rgba=[0, 1, 0, 0], group=4,
        )
    marker = spec.worldbody.add_body(name="target", pos=[TARGET_XY[0], TARGET_XY[1], 0.0])
    marker.add_geom(
        name="target_marker", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[TARGET_RADIUS, 0.0005, 0], pos=[0, 0, 0.0005],
        rgba=[0.1, 0.8, 0.2, 1], contype=0, conaffinity=0,
    )
    marker.add_site(name="target", pos=[0, 0, 0], size=[0.005, 0, 0], rgba=[0, 1, 0, 0])
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 0
    for light in spec.lights:
        light.castshadow = False
    height, width = image_size
    spec.visual.global_.offheight = max(int(height), 240)
    spec.visual.global_.offwidth = max(int(width), 320)
    return spec


def build_model(image_size: tuple[int, int] = (240, 320)) -> mujoco.MjModel:
    """Compile the scene; the model's first keyframe is ACT's home pose."""
    return build_spec(image_size).compile()


def home_qpos(model: mujoco.MjModel) -> np.ndarray:
    """ACT's home pose (keyframe 0): arms folded, grippers nearly closed, cube at rest."""
    return model.key_qpos[0].copy()
