"""Tasks in the ALOHA scene: cube ranges at reset, variant parameters, success predicates.

Three families share their skills (open, approach, descend, close, carry):

- ``lift``: one arm picks the cube and holds it up (``lift_z`` above the cube, success when
  the cube's centre is above ``success_z``).
- ``place``: one arm picks the cube and sets it down on the green target at ``target_xy``.
- ``transfer``: the giving ``arm`` picks the cube and hands it over to the other arm at the
  meeting point ``meet``.

A task instance is its name, its variant parameters (:meth:`TaskSpec.variant`) and a reset
seed (:func:`instance_key`). The predicates read the scene through :class:`Scene`, so this
module does not import the simulator (``env`` imports it).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from athena_ros.sim.assets import TARGET_RADIUS, TARGET_XY  # TARGET_XY: unless a task moves it

CUBE_HALF = 0.02  # the cube is 4 cm wide; resting on the table its centre is at z = 0.02
LIFT_HEIGHT = 0.08  # cube centre above this counts as lifted (6 cm off the table)
MEET = (0.0, 0.5, 0.25)  # the handover point of the transfer task (ACT's meet_xyz)
FAMILIES = ("lift", "place", "transfer")
ORIGINAL_TASKS = ("lift_right", "lift_left", "transfer_cube", "place_on_target")


class Scene(Protocol):
    """What a success predicate reads of the simulator (:class:`athena_ros.sim.env.AlohaSim`)."""

    @property
    def cube_pos(self) -> np.ndarray: ...

    @property
    def target_pos(self) -> np.ndarray: ...

    def cube_contacts(self) -> set[str]: ...


@dataclass(frozen=True)
class TaskSpec:
    """One task: name, instruction, episode cap at 50 Hz, cube range, family and variant."""

    name: str
    description: str
    max_steps: int
    cube_x: tuple[float, float] = (0.0, 0.2)
    cube_y: tuple[float, float] = (0.4, 0.6)
    predicate: Callable[[Scene], bool] | None = None
    seed_salt: int = 0  # mixed into the reset RNG so tasks draw different cubes per seed
    family: str = "lift"
    arm: str = "right"  # the arm that picks the cube (the giver of a transfer)
    target_xy: tuple[float, float] = TARGET_XY  # place: the target marker's centre
    meet: tuple[float, float, float] = MEET  # transfer: the handover point
    lift_z: float = 0.16  # lift: how far above the cube the grasp site is raised
    success_z: float = LIFT_HEIGHT  # lift: the cube centre's height that counts as lifted

    def sample_cube(self, rng: np.random.Generator) -> np.ndarray:
        """Cube free-joint qpos (xyz, quat wxyz): uniform position in range, resting, unrotated."""
        x = rng.uniform(*self.cube_x)
        y = rng.uniform(*self.cube_y)
        return np.array([x, y, CUBE_HALF, 1.0, 0.0, 0.0, 0.0])

    def success(self, sim: Scene) -> bool:
        """The task's physics predicate now."""
        predicate = self.predicate or _family_predicate(self)
        return bool(predicate(sim))

    @property
    def receiver(self) -> str:
        """The arm that takes the cube over in a transfer."""
        return "left" if self.arm == "right" else "right"

    def variant(self) -> dict:
        """The parameters that make this task what it is (JSON-serializable): family, arm,
        cube range and the family's own parameters."""
        out: dict = {"family": self.family, "arm": self.arm,
                     "cube_x": list(self.cube_x), "cube_y": list(self.cube_y)}
        if self.family == "lift":
            out.update(lift_z=self.lift_z, success_z=self.success_z)
        elif self.family == "place":
            out["target_xy"] = list(self.target_xy)
        else:
            out["meet"] = list(self.meet)
        return out

    def descriptor(self) -> np.ndarray:
        """(12,) float64 numeric description of the variant, for a policy that conditions on
        what a task asks rather than on its name: family one-hot (3), arm (+1 right, -1
        left), cube range centre (2) and half-widths (2), the family's goal point (3: lift
        height at the range centre, the target on the table, the meeting point) and
        ``success_z`` (lift; 0 otherwise)."""
        centre = [np.mean(self.cube_x), np.mean(self.cube_y)]
        half = [np.ptp(self.cube_x) / 2, np.ptp(self.cube_y) / 2]
        if self.family == "lift":
            goal = [*centre, CUBE_HALF + self.lift_z]
        elif self.family == "place":
            goal = [*self.target_xy, 0.0]
        else:
            goal = list(self.meet)
        onehot = [float(self.family == f) for f in FAMILIES]
        arm = 1.0 if self.arm == "right" else -1.0
        lifted = self.success_z if self.family == "lift" else 0.0
        return np.array([*onehot, arm, *centre, *half, *goal, lifted], dtype=np.float64)


def instance_key(task: str, seed: int) -> str:
    """A task instance's identity: name, variant parameters and reset seed, as one string
    (two episodes with the same key start from the same scene)."""
    return json.dumps([task, TASKS[task].variant(), int(seed)], sort_keys=True)


def _lifted_by(arm: str, height: float = LIFT_HEIGHT) -> Callable[[Scene], bool]:
    def predicate(sim: Scene) -> bool:
        touching = sim.cube_contacts()
        return sim.cube_pos[2] > height and arm in touching and "table" not in touching

    return predicate


def _transferred_to(arm: str) -> Callable[[Scene], bool]:
    """ACT's full reward: held by the receiving gripper only, off the table."""
    other = "left" if arm == "right" else "right"

    def predicate(sim: Scene) -> bool:
        touching = sim.cube_contacts()
        return arm in touching and other not in touching and "table" not in touching

    return predicate


def _placed(sim: Scene) -> bool:
    """Cube released, resting on the table, centre within the target marker's radius."""
    touching = sim.cube_contacts()
    pos = sim.cube_pos
    near = np.linalg.norm(pos[:2] - sim.target_pos[:2]) < TARGET_RADIUS
    resting = pos[2] < CUBE_HALF + 0.005 and "table" in touching
    return bool(near and resting and not touching & {"left", "right"})


def _family_predicate(spec: TaskSpec) -> Callable[[Scene], bool]:
    if spec.family == "lift":
        return _lifted_by(spec.arm, spec.success_z)
    if spec.family == "place":
        return _placed
    return _transferred_to(spec.receiver)


_transferred = _transferred_to("left")

# The original four tasks, exactly as before (names, ranges, salts, predicates).
_ORIGINAL = (
    TaskSpec(
        "lift_right", "lift the cube with the right arm", 250,
        cube_x=(0.0, 0.2), predicate=_lifted_by("right"), seed_salt=1,
    ),
    TaskSpec(
        "lift_left", "lift the cube with the left arm", 250,
        cube_x=(-0.2, 0.0), predicate=_lifted_by("left"), seed_salt=2, arm="left",
    ),
    TaskSpec(
        "transfer_cube", "pick the cube with the right arm and hand it to the left arm", 400,
        cube_x=(0.0, 0.2), predicate=_transferred, seed_salt=3, family="transfer",
    ),
    TaskSpec(
        "place_on_target", "pick the cube with the right arm and place it on the green target",
        350, cube_x=(0.05, 0.2), predicate=_placed, seed_salt=4, family="place",
    ),
)


def _lift(name: str, salt: int, arm: str, x: tuple, y: tuple = (0.4, 0.6),
          high: bool = False) -> TaskSpec:
    where = f"from x {x[0]:+.2f}..{x[1]:+.2f}, y {y[0]:.2f}..{y[1]:.2f}"
    # the high variant raises the cube 12 cm further and counts it lifted above 20 cm
    lift_z, success_z = (0.28, 0.20) if high else (0.16, LIFT_HEIGHT)
    how = "high " if high else ""
    return TaskSpec(name, f"lift the cube {how}with the {arm} arm {where}", 250, x, y,
                    seed_salt=salt, family="lift", arm=arm, lift_z=lift_z, success_z=success_z)


def _place(name: str, salt: int, arm: str, x: tuple, y: tuple, target: tuple) -> TaskSpec:
    text = (f"pick the cube with the {arm} arm and place it on the green target at "
            f"x {target[0]:+.2f}, y {target[1]:.2f}")
    return TaskSpec(name, text, 350, x, y, seed_salt=salt, family="place", arm=arm,
                    target_xy=target)


def _transfer(name: str, salt: int, arm: str, meet: tuple) -> TaskSpec:
    other = "left" if arm == "right" else "right"
    # the giver picks from its own half of the table, as in ACT's transfer task
    x = (0.0, 0.2) if arm == "right" else (-0.2, 0.0)
    text = (f"pick the cube with the {arm} arm and hand it to the {other} arm at "
            f"x {meet[0]:+.2f}, {meet[2] * 100:.0f} cm high")
    return TaskSpec(name, text, 400, x, (0.4, 0.6), seed_salt=salt, family="transfer",
                    arm=arm, meet=meet)


# Variants: each family varies arm, placement region, target or height. Salts are unique,
# so no two tasks draw the same cube for one seed. Regions stay where the top-down IK
# converges: an arm's own side with the cube more than ~8 cm off its axis (y = 0.5), or a
# handover point off that axis, leaves the 6-DoF arm no top-down solution (measured: 60-70%
# and 0% expert success there).
_VARIANTS = (
    # lift
    _lift("lift_right_high", 11, "right", (0.0, 0.2), high=True),
    _lift("lift_left_high", 12, "left", (-0.2, 0.0), high=True),
    _lift("lift_right_centre", 13, "right", (-0.08, 0.08)),
    _lift("lift_left_centre", 14, "left", (-0.08, 0.08)),
    _lift("lift_right_far", 15, "right", (-0.05, 0.12), (0.56, 0.64)),
    _lift("lift_left_near", 16, "left", (-0.12, 0.05), (0.36, 0.44)),
    # place
    _place("place_right_to_left", 21, "right", (0.05, 0.2), (0.4, 0.6), (-0.15, 0.5)),
    _place("place_left_to_centre", 22, "left", (-0.2, -0.05), (0.4, 0.6), (0.05, 0.5)),
    _place("place_left_to_right", 23, "left", (-0.2, -0.05), (0.4, 0.6), (0.15, 0.5)),
    _place("place_right_to_near", 24, "right", (0.05, 0.2), (0.46, 0.6), (-0.05, 0.38)),
    _place("place_left_to_far", 25, "left", (-0.2, -0.05), (0.4, 0.54), (0.05, 0.62)),
    _place("place_right_to_right", 26, "right", (-0.1, 0.0), (0.4, 0.6), (0.15, 0.5)),
    _place("place_left_to_left", 27, "left", (0.0, 0.1), (0.4, 0.6), (-0.15, 0.5)),
    # transfer
    _transfer("transfer_left_to_right", 31, "left", MEET),
    _transfer("transfer_cube_low", 32, "right", (0.0, 0.5, 0.18)),
    _transfer("transfer_left_to_right_high", 33, "left", (0.0, 0.5, 0.32)),
    _transfer("transfer_cube_high", 34, "right", (0.0, 0.5, 0.32)),
    _transfer("transfer_left_to_right_low", 35, "left", (0.0, 0.5, 0.18)),
    _transfer("transfer_cube_offset", 36, "right", (-0.05, 0.5, 0.25)),
)

TASKS: dict[str, TaskSpec] = {spec.name: spec for spec in (*_ORIGINAL, *_VARIANTS)}
assert len({s.seed_salt for s in TASKS.values()}) == len(TASKS), "seed salts must be unique"
