"""Scripted experts: damped-least-squares IK at waypoints, joint-space interpolation at 50 Hz.

An expert plans once from the cube pose at reset (like ACT's scripted policies): a list of
:class:`Segment` s, each moving both arms' 14-D joint targets to a waypoint with a smooth
(minimum-jerk) profile. IK solves the grasp site's position and the gripper's orientation
(mj_jacSite, 6x6 damped least squares), started from the previous waypoint's solution.
Defects (:mod:`athena_ros.sim.defects`) edit the plan's options, the segments or the actions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import mujoco
import numpy as np

from athena_ros.sim import assets, tasks
from athena_ros.sim.env import ARM_JOINTS, AlohaSim
from athena_ros.sim.tasks import TASKS

log = logging.getLogger(__name__)

OPEN, CLOSED = 1.0, 0.0
GRASP_Z = 0.012  # grasp site above the cube centre: fingertips 1 cm above the table
MEET = np.array(tasks.MEET)  # handover point of the transfer task (ACT's meet_xyz)
MEET_ALT = np.array([0.03, 0.5, 0.33])  # the alternate strategy: a higher handover
HANDOVER_HOLD = 0.03  # the giver grips the cube this far from its centre, away from the receiver


@dataclass
class Segment:
    """Move the joint targets to ``target`` over ``steps`` control steps (a pause if unchanged)."""

    phase: str
    steps: int
    target: np.ndarray  # (14,)


@dataclass
class PlanOptions:
    """Knobs the defect injectors turn; the defaults are the clean expert."""

    mode: int = 0  # 0: fingers close along world y; 1: along world x (wrist rotated 90 deg)
    grasp_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # sloppy grasps
    close_lead: int = 0  # steps the gripper closes before the descent ends (sloppy)
    blind: bool = False  # plan for the centre of the task's cube range, not the cube (blind)
    blind_offset: np.ndarray = field(default_factory=lambda: np.zeros(2))  # xy from the centre
    # regrasp: the first close this far (m) above the grasp point, on air; None: no miss
    miss_height: float | None = None


class Kinematics:
    """Damped-least-squares IK for one arm's grasp site on a scratch MjData."""

    def __init__(self, model: mujoco.MjModel, iters: int = 200, damping: float = 0.03):
        self.model = model
        self.data = mujoco.MjData(model)
        self.iters = iters
        self.damping = damping
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._arm = {}
        for arm in assets.ARMS:
            joints = [model.joint(f"vx300s_{arm}/{j}") for j in ARM_JOINTS[:-1]]
            self._arm[arm] = (
                np.array([j.qposadr[0] for j in joints]),
                np.array([j.dofadr[0] for j in joints]),
                model.jnt_range[[j.id for j in joints]],
                model.site(f"{arm}_grasp").id,
                model.body(f"vx300s_{arm}/gripper_link").id,
            )

    def solve(self, arm: str, q0: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Arm joints (6,) putting the grasp site at ``pos`` with gripper frame ``rot``."""
        qadr, dadr, limits, site, body = self._arm[arm]
        d = self.data
        d.qpos[qadr] = q0
        q_target = np.empty(4)
        mujoco.mju_mat2Quat(q_target, rot.reshape(-1))
        q_now = np.empty(4)
        err_rot = np.empty(3)
        eye = np.eye(6) * self.damping**2
        for _ in range(self.iters):
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            err_pos = pos - d.site_xpos[site]
            mat = d.xmat[body]
            mujoco.mju_mat2Quat(q_now, mat)
            mujoco.mju_subQuat(err_rot, q_target, q_now)
            err = np.concatenate([err_pos, mat.reshape(3, 3) @ err_rot])
            if np.linalg.norm(err_pos) < 2e-4 and np.linalg.norm(err[3:]) < 2e-3:
                break
            mujoco.mj_jacSite(self.model, d, self._jacp, self._jacr, site)
            jac = np.concatenate([self._jacp[:, dadr], self._jacr[:, dadr]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + eye, err)
            d.qpos[qadr] = np.clip(d.qpos[qadr] + dq, limits[:, 0], limits[:, 1])
        else:
            log.debug("IK for %s did not converge: %.4f m", arm, np.linalg.norm(err_pos))
        return d.qpos[qadr].copy()


def alternate_meet(meet: tuple[float, float, float], s: float = 1.0) -> np.ndarray:
    """The handover's other strategy (mode_mix): 3 cm towards the giver and 8 cm
    higher, or 8 cm lower where higher would leave the arms' comfortable reach (above 26 cm).
    ACT's meeting point gives :data:`MEET_ALT`; rounded so that it is exactly that."""
    dz = 0.08 if meet[2] <= 0.26 else -0.08
    return np.round(np.array(meet) + [s * 0.03, 0.0, dz], 6)


def gripper_frame(approach: np.ndarray, close_axis: np.ndarray) -> np.ndarray:
    """Rotation whose x is the approach direction and y the finger-closing axis."""
    x = approach / np.linalg.norm(approach)
    y = close_axis - x * (close_axis @ x)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def top_down(arm: str, mode: int) -> np.ndarray:
    """Gripper pointing straight down, fingers closing along world y (mode 0) or x (mode 1)."""
    sign = 1.0 if arm == "left" else -1.0
    close = np.array([0.0, sign, 0.0]) if mode == 0 else np.array([sign, 0.0, 0.0])
    return gripper_frame(np.array([0.0, 0.0, -1.0]), close)


class Planner:
    """Builds a task's segments from the sim state right after reset."""

    def __init__(self, sim: AlohaSim, options: PlanOptions):
        self.sim = sim
        self.opt = options
        self.ik = Kinematics(sim.model)
        self.ik.data.qpos[:] = sim.data.qpos
        self.q = sim.observe().qpos.copy()  # the running 14-D target
        self.segments: list[Segment] = []

    def move(self, phase: str, steps: int, **arms: tuple[np.ndarray, np.ndarray]) -> None:
        """Move arms (``right=(pos, rot)``) to grasp-site poses; other joints hold."""
        for arm, (pos, rot) in arms.items():
            k = assets.ARMS.index(arm)
            self.q[7 * k : 7 * k + 6] = self.ik.solve(arm, self.q[7 * k : 7 * k + 6], pos, rot)
        self.segments.append(Segment(phase, steps, self.q.copy()))

    def grip(self, phase: str, steps: int, **arms: float) -> None:
        """Set gripper openings (``right=0.0``)."""
        for arm, g in arms.items():
            self.q[7 * assets.ARMS.index(arm) + 6] = g
        self.segments.append(Segment(phase, steps, self.q.copy()))

    def pause(self, phase: str, steps: int) -> None:
        self.segments.append(Segment(phase, steps, self.q.copy()))

    @property
    def cube(self) -> np.ndarray:
        """Where the plan takes the cube to be: where it is, or (blind) where it usually is."""
        if not self.opt.blind:
            return self.sim.cube_pos
        spec = TASKS[self.sim.task]
        centre = [np.mean(spec.cube_x), np.mean(spec.cube_y)] + self.opt.blind_offset
        return np.array([*centre, self.sim.cube_pos[2]])

    def pick(self, arm: str, cube: np.ndarray) -> np.ndarray:
        """Open, approach above the cube, descend, close: returns the grasp frame."""
        # the handover's other strategy is its meeting point, not the grasp
        mode = self.opt.mode if TASKS[self.sim.task].family != "transfer" else 0
        rot = top_down(arm, mode)
        grasp = cube + np.array([0.0, 0.0, GRASP_Z]) + self.opt.grasp_offset
        above = 0.09 if mode == 0 else 0.13
        if mode == 1:  # seed the IK with the unrotated grasp: the wrist turns from there
            k = assets.ARMS.index(arm)
            self.q[7 * k : 7 * k + 6] = self.ik.solve(
                arm, self.q[7 * k : 7 * k + 6], grasp + [0, 0, above], top_down(arm, 0)
            )
        self.grip("open", 10, **{arm: OPEN})
        self.move("approach", 35, **{arm: (grasp + [0, 0, above], rot)})
        if self.opt.miss_height is not None:
            self.missed_grasp(arm, grasp, above, rot)
        self.move("descend", 25, **{arm: (grasp, rot)})
        self.grip("close", 15, **{arm: CLOSED})
        return rot

    def missed_grasp(self, arm: str, grasp: np.ndarray, above: float, rot: np.ndarray) -> None:
        """A first grasp that closes on air above the cube (``miss_height`` over the grasp
        point, fingertips clear of its top), rises as if holding it, and opens again above the
        cube: the regrasp defect. Every phase is named ``miss_*`` so the defect's frames can be
        found in the plan (:mod:`athena_ros.sim.local_defects`)."""
        self.move("miss_descend", 20, **{arm: (grasp + [0, 0, self.opt.miss_height], rot)})
        self.grip("miss_close", 15, **{arm: CLOSED})
        self.move("miss_lift", 20, **{arm: (grasp + [0, 0, above], rot)})
        self.grip("miss_open", 10, **{arm: OPEN})

    def lift(self, arm: str) -> None:
        cube = self.cube
        rot = self.pick(arm, cube)
        self.pause("settle", 8)
        self.move("lift", 40, **{arm: (cube + [0.0, 0.0, TASKS[self.sim.task].lift_z], rot)})
        self.pause("hold", 25)

    def transfer(self) -> None:
        """ACT's handover: the giver (right in ACT) picks the cube by its half away from the
        meeting side and brings it to the meeting point; the receiver, horizontal, grips the
        free half and the giver lets go. A left giver mirrors every offset along x (the arms
        face each other), ``s`` below."""
        spec = TASKS[self.sim.task]
        giver, taker = spec.arm, spec.receiver
        s = 1.0 if giver == "right" else -1.0
        cube = self.cube
        meet = np.array(spec.meet) if self.opt.mode == 0 else alternate_meet(spec.meet, s)
        hold_x = np.array([s * HANDOVER_HOLD, 0.0, 0.0])
        rot_g = self.pick(giver, cube + hold_x)
        self.pause("settle", 8)
        rot_t = gripper_frame(np.array([s, 0.0, 0.0]), np.array([0.0, s, 0.0]))
        taker_ready = meet + np.array([-s * 0.12, 0.0, 0.0])
        self.q[7 * assets.ARMS.index(taker) + 6] = OPEN
        self.move(
            "carry", 45, **{giver: (meet + hold_x + [0.0, 0.0, GRASP_Z], rot_g),
                            taker: (taker_ready, rot_t)},
        )
        # receiver fingertips (2.6 cm past its grasp site) stop 3 mm short of the cube's centre
        self.move("reach", 25, **{taker: (meet + np.array([-s * 0.029, 0.0, 0.0]), rot_t)})
        self.grip("close", 15, **{taker: CLOSED})
        self.pause("settle", 8)
        self.grip("release", 12, **{giver: OPEN})
        self.move("retreat", 20, **{giver: (meet + hold_x + [0.0, 0.0, 0.10], rot_g)})
        self.move("withdraw", 20, **{taker: (meet + np.array([-s * 0.08, 0.0, 0.0]), rot_t)})
        self.pause("hold", 15)

    def place(self, arm: str) -> None:
        cube = self.cube
        rot = self.pick(arm, cube)
        self.pause("settle", 8)
        self.move("lift", 25, **{arm: (cube + [0.0, 0.0, 0.10], rot)})
        target = self.sim.target_pos + np.array([0.0, 0.0, 0.02 + GRASP_Z])
        self.move("carry", 45, **{arm: (target + [0.0, 0.0, 0.08], rot)})
        self.move("lower", 25, **{arm: (target + [0.0, 0.0, 0.004], rot)})
        self.grip("release", 12, **{arm: OPEN})
        self.move("retreat", 25, **{arm: (target + [0.0, 0.0, 0.10], rot)})
        self.pause("hold", 10)


def build_plan(task: str, sim: AlohaSim, options: PlanOptions | None = None) -> list[Segment]:
    """The expert's segments for ``task`` from the sim's state just after reset."""
    if task not in TASKS:
        raise ValueError(f"no scripted expert for task {task!r}")
    planner = Planner(sim, options or PlanOptions())
    spec = TASKS[task]
    if spec.family == "lift":
        planner.lift(spec.arm)
    elif spec.family == "transfer":
        planner.transfer()
    else:
        planner.place(spec.arm)
    return planner.segments


def interpolate(start: np.ndarray, segments: list[Segment]) -> np.ndarray:
    """(T, 14) joint targets: minimum-jerk blend from each waypoint to the next."""
    out = []
    q = np.asarray(start, dtype=np.float64)
    for seg in segments:
        s = np.arange(1, seg.steps + 1) / seg.steps
        w = (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None]
        out.append(q + w * (seg.target - q))
        q = seg.target
    return np.concatenate(out)
