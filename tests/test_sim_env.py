"""AlohaSim: names, determinism, bad input, gripper mapping, success at reset, rendering."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import numpy as np
import pytest

from athena_ros.sim import ARM_JOINTS, CONTROL_HZ, JOINT_NAMES, TASKS, AlohaSim


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    return AlohaSim()


def test_names_and_tasks():
    assert len(JOINT_NAMES) == 14 and CONTROL_HZ == 50
    assert JOINT_NAMES[0] == "left_waist" and JOINT_NAMES[6] == "left_gripper"
    assert JOINT_NAMES[7] == "right_waist" and JOINT_NAMES[13] == "right_gripper"
    assert len(ARM_JOINTS) == 7
    assert {"lift_right", "lift_left", "transfer_cube", "place_on_target"} <= set(TASKS)
    assert all(spec.max_steps <= 400 for spec in TASKS.values())


def test_reset_is_deterministic_and_randomized(sim):
    a = sim.reset("lift_right", 7)
    b = sim.reset("lift_right", 7)
    c = sim.reset("lift_right", 8)
    np.testing.assert_array_equal(a.vector(), b.vector())
    assert not np.allclose(a.object_pose, c.object_pose)
    assert a.vector().shape == (35,) and a.time == 0.0 and sim.steps == 0
    assert 0.0 <= a.object_pose[0] <= 0.2 and 0.4 <= a.object_pose[1] <= 0.6
    left = sim.reset("lift_left", 7)
    assert -0.2 <= left.object_pose[0] <= 0.0


def test_steps_are_deterministic(sim):
    def rollout() -> np.ndarray:
        obs = sim.reset("transfer_cube", 3)
        target = obs.qpos.copy()
        target[[0, 7]] += 0.3
        return np.stack([sim.step(target).vector() for _ in range(20)])

    np.testing.assert_array_equal(rollout(), rollout())
    assert sim.steps == 20 and sim.observe().time == pytest.approx(20 / CONTROL_HZ)


def test_bad_input(sim):
    with pytest.raises(ValueError, match="unknown task"):
        sim.reset("juggle", 0)
    sim.reset("lift_right", 0)
    with pytest.raises(ValueError, match=r"shape \(14,\)"):
        sim.step(np.zeros(16))
    with pytest.raises(ValueError, match="NaN"):
        sim.step(np.full(14, np.nan))
    with pytest.raises(ValueError, match="unknown camera"):
        sim.render("cam_low")
    with pytest.raises(RuntimeError, match="reset"):
        AlohaSim().step(np.zeros(14))


def test_gripper_normalization_and_tracking(sim):
    obs = sim.reset("lift_right", 0)
    target = obs.qpos.copy()
    target[[6, 13]] = 1.0
    target[8] += 0.2  # left shoulder
    for _ in range(CONTROL_HZ):
        obs = sim.step(target)
    assert obs.qpos[[6, 13]] == pytest.approx([0.975, 0.975], abs=0.03)  # joint limit 0.057 m
    assert obs.qpos[8] == pytest.approx(target[8], abs=0.01)


def test_no_task_succeeds_at_reset(sim):
    for task in TASKS:
        sim.reset(task, 0)
        assert not sim.success()


def test_render_all_cameras():
    sim = AlohaSim(render=True, image_size=(120, 160))
    try:
        sim.reset("place_on_target", 0)
        for camera in ("cam_high", "cam_left_wrist", "cam_right_wrist"):
            image = sim.render(camera)
            assert image.shape == (120, 160, 3) and image.dtype == np.uint8
            assert image.std() > 5  # not a blank frame
    finally:
        sim.close()
