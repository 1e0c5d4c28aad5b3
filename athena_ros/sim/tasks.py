"""Tasks in the ALOHA scene: cube ranges at reset and physics success predicates."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from athena_ros.sim.assets import TARGET_RADIUS

if TYPE_CHECKING:
    from athena_ros.sim.env import AlohaSim

CUBE_HALF = 0.02  # the cube is 4 cm wide; resting on the table its centre is at z = 0.02
LIFT_HEIGHT = 0.08  # cube centre above this counts as lifted (6 cm off the table)


@dataclass(frozen=True)
class TaskSpec:
    """One task: name, instruction, episode cap at 50 Hz, cube range and success predicate."""

    name: str
    description: str
    max_steps: int
    cube_x: tuple[float, float] = (0.0, 0.2)
    cube_y: tuple[float, float] = (0.4, 0.6)
    predicate: Callable[[AlohaSim], bool] | None = None
    seed_salt: int = 0  # mixed into the reset RNG so tasks draw different cubes per seed

    def sample_cube(self, rng: np.random.Generator) -> np.ndarray:
        """Cube free-joint qpos (xyz, quat wxyz): uniform position in range, resting, unrotated."""
        x = rng.uniform(*self.cube_x)
        y = rng.uniform(*self.cube_y)
        return np.array([x, y, CUBE_HALF, 1.0, 0.0, 0.0, 0.0])

    def success(self, sim: AlohaSim) -> bool:
        assert self.predicate is not None
        return bool(self.predicate(sim))


def _lifted_by(arm: str) -> Callable[[AlohaSim], bool]:
    def predicate(sim: AlohaSim) -> bool:
        touching = sim.cube_contacts()
        return sim.cube_pos[2] > LIFT_HEIGHT and arm in touching and "table" not in touching

    return predicate


def _transferred(sim: AlohaSim) -> bool:
    """ACT's full reward: held by the left gripper only, off the table."""
    touching = sim.cube_contacts()
    return "left" in touching and "right" not in touching and "table" not in touching


def _placed(sim: AlohaSim) -> bool:
    """Cube released, resting on the table, centre within the target marker's radius."""
    touching = sim.cube_contacts()
    pos = sim.cube_pos
    near = np.linalg.norm(pos[:2] - sim.target_pos[:2]) < TARGET_RADIUS
    resting = pos[2] < CUBE_HALF + 0.005 and "table" in touching
    return bool(near and resting and not touching & {"left", "right"})


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            "lift_right", "lift the cube with the right arm", 250,
            cube_x=(0.0, 0.2), predicate=_lifted_by("right"), seed_salt=1,
        ),
        TaskSpec(
            "lift_left", "lift the cube with the left arm", 250,
            cube_x=(-0.2, 0.0), predicate=_lifted_by("left"), seed_salt=2,
        ),
        TaskSpec(
            "transfer_cube", "pick the cube with the right arm and hand it to the left arm", 400,
            cube_x=(0.0, 0.2), predicate=_transferred, seed_salt=3,
        ),
        TaskSpec(
            "place_on_target", "pick the cube with the right arm and place it on the green target",
            350, cube_x=(0.05, 0.2), predicate=_placed, seed_salt=4,
        ),
    )
}
