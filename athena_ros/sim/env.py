"""The simulated bimanual ALOHA: 14-D joint-position actions at 50 Hz, state observations.

Action and observation order is ALOHA's (:data:`JOINT_NAMES`). Grippers are normalized
0 closed .. 1 open with ACT's puppet-gripper map ``f = 0.01844 + g * (0.058 - 0.01844)``
(finger slide position in metres; the right finger mirrors at ``-f``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mujoco
import numpy as np

from athena_ros.sim import assets
from athena_ros.sim.tasks import TASKS, TaskSpec

log = logging.getLogger(__name__)

ARM_JOINTS = (
    "waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper",
)
JOINT_NAMES: tuple[str, ...] = tuple(f"{arm}_{j}" for arm in assets.ARMS for j in ARM_JOINTS)
CONTROL_HZ = 50
GRIPPER_CLOSED = 0.01844  # finger position (m) at normalized 0
GRIPPER_OPEN = 0.05800  # finger position (m) at normalized 1
CAMERAS = {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}


def gripper_to_finger(g: np.ndarray | float) -> np.ndarray | float:
    """Normalized gripper opening -> finger slide position (m)."""
    return GRIPPER_CLOSED + g * (GRIPPER_OPEN - GRIPPER_CLOSED)


def finger_to_gripper(f: np.ndarray | float) -> np.ndarray | float:
    """Finger slide position (m) -> normalized gripper opening."""
    return (f - GRIPPER_CLOSED) / (GRIPPER_OPEN - GRIPPER_CLOSED)


@dataclass
class Observation:
    """State at one control step; ``vector()`` is the policy's 35-D state input."""

    qpos: np.ndarray  # (14,) ALOHA order, grippers normalized 0 closed .. 1 open
    qvel: np.ndarray  # (14,) joint velocities, gripper velocity in normalized units / s
    object_pose: np.ndarray  # (7,) cube position xyz + quaternion wxyz
    time: float  # seconds since reset

    def vector(self) -> np.ndarray:
        """concat(qpos, qvel, object_pose) -> (35,) float64."""
        return np.concatenate([self.qpos, self.qvel, self.object_pose])


class AlohaSim:
    """MuJoCo ALOHA with the ACT transfer-cube scene plus a target marker.

    ``success()`` is the task's physics predicate evaluated *now* (not latched): an episode
    succeeds when it holds after the last step. ``ever_succeeded`` latches it as a diagnostic.
    """

    def __init__(self, render: bool = False, image_size: tuple[int, int] = (240, 320)):
        self.model = assets.build_model(image_size)
        self.data = mujoco.MjData(self.model)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.n_substeps = round(1.0 / (CONTROL_HZ * self.model.opt.timestep))
        m = self.model
        arm_joints = [f"vx300s_{arm}/{j}" for arm in assets.ARMS for j in ARM_JOINTS[:-1]]
        self._arm_qadr = np.array([m.joint(j).qposadr[0] for j in arm_joints]).reshape(2, 6)
        self._arm_dadr = np.array([m.joint(j).dofadr[0] for j in arm_joints]).reshape(2, 6)
        fingers = [f"vx300s_{arm}/left_finger" for arm in assets.ARMS]
        self._finger_qadr = np.array([m.joint(j).qposadr[0] for j in fingers])
        self._finger_dadr = np.array([m.joint(j).dofadr[0] for j in fingers])
        box = m.joint("red_box_joint")
        self._box_qadr = int(box.qposadr[0])
        self._box_geom = m.geom("red_box").id
        self._table_geom = m.geom("table").id
        self._finger_geoms = {
            arm: {m.geom(f"vx300s_{arm}/10_{s}_gripper_finger").id for s in ("left", "right")}
            for arm in assets.ARMS
        }
        self._target_site = m.site("target").id
        self._target_body = m.body("target").id
        self._renderer: mujoco.Renderer | None = None
        if render:
            self._renderer = mujoco.Renderer(m, *self.image_size)
        self.task = ""
        self.steps = 0
        self.ever_succeeded = False
        self._spec: TaskSpec | None = None

    # ---- episode control -------------------------------------------------------------
    def reset(self, task: str, seed: int) -> Observation:
        """Home pose, cube at a random pose from the task's range (deterministic for seed)."""
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
        self._spec = TASKS[task]
        self.task = task
        rng = np.random.default_rng([int(seed), self._spec.seed_salt])
        mujoco.mj_resetDataKeyframe(self.model, self.data, 0)
        # the marker is a static body: moving it in the model moves it for this episode
        self.model.body_pos[self._target_body] = (*self._spec.target_xy, 0.0)
        self.data.qpos[self._box_qadr : self._box_qadr + 7] = self._spec.sample_cube(rng)
        self.data.ctrl[:] = self._ctrl(self.qpos_to_action(self.data.qpos))
        mujoco.mj_forward(self.model, self.data)
        self.steps = 0
        self.ever_succeeded = False
        return self.observe()

    def step(self, action: np.ndarray) -> Observation:
        """Apply 14-D joint-position targets (grippers in [0, 1]) for 1/50 s."""
        if self._spec is None:
            raise RuntimeError("call reset(task, seed) before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (14,):
            raise ValueError(f"action must have shape (14,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        self.data.ctrl[:] = self._ctrl(a)
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self.steps += 1
        if self.success():
            self.ever_succeeded = True
        return self.observe()

    def _ctrl(self, a: np.ndarray) -> np.ndarray:
        ctrl = np.empty(16)
        for k in range(2):
            f = gripper_to_finger(np.clip(a[7 * k + 6], 0.0, 1.0))
            ctrl[8 * k : 8 * k + 6] = a[7 * k : 7 * k + 6]
            ctrl[8 * k + 6 : 8 * k + 8] = (f, -f)
        return ctrl

    def qpos_to_action(self, qpos: np.ndarray) -> np.ndarray:
        """Full MuJoCo qpos -> the 14-D ALOHA joint vector (grippers normalized)."""
        out = np.empty(14)
        for k in range(2):
            out[7 * k : 7 * k + 6] = qpos[self._arm_qadr[k]]
            out[7 * k + 6] = finger_to_gripper(qpos[self._finger_qadr[k]])
        return out

    def observe(self) -> Observation:
        """The current observation."""
        d = self.data
        qvel = np.empty(14)
        for k in range(2):
            qvel[7 * k : 7 * k + 6] = d.qvel[self._arm_dadr[k]]
            qvel[7 * k + 6] = d.qvel[self._finger_dadr[k]] / (GRIPPER_OPEN - GRIPPER_CLOSED)
        return Observation(
            qpos=self.qpos_to_action(d.qpos),
            qvel=qvel,
            object_pose=d.qpos[self._box_qadr : self._box_qadr + 7].copy(),
            time=self.steps / CONTROL_HZ,
        )

    # ---- task predicates ---------------------------------------------------------------
    @property
    def cube_pos(self) -> np.ndarray:
        return self.data.qpos[self._box_qadr : self._box_qadr + 3].copy()

    @property
    def target_pos(self) -> np.ndarray:
        """Centre of the place task's target marker on the table."""
        return self.data.site_xpos[self._target_site].copy()

    def cube_contacts(self) -> set[str]:
        """What touches the cube now: a subset of {"table", "left", "right"} (the grippers)."""
        touching: set[str] = set()
        for c in self.data.contact[: self.data.ncon]:
            if self._box_geom not in (c.geom1, c.geom2):
                continue
            other = c.geom2 if c.geom1 == self._box_geom else c.geom1
            if other == self._table_geom:
                touching.add("table")
            for arm, geoms in self._finger_geoms.items():
                if other in geoms:
                    touching.add(arm)
        return touching

    def success(self) -> bool:
        """The task's physics success predicate now."""
        if self._spec is None:
            raise RuntimeError("call reset(task, seed) before success()")
        return self._spec.success(self)

    # ---- rendering -----------------------------------------------------------------------
    def render(self, camera: str) -> np.ndarray:
        """HxWx3 uint8 image from ``cam_high``, ``cam_left_wrist`` or ``cam_right_wrist``."""
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; known: {sorted(CAMERAS)}")
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, *self.image_size)
        self._renderer.update_scene(self.data, camera=CAMERAS[camera])
        return self._renderer.render().copy()

    def close(self) -> None:
        """Free the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
