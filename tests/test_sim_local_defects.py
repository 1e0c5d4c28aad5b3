"""Defect kinds local in time (pause, jitter_burst, regrasp, idle_ends): their defective frames
as recorded ground truth, checked against the episode as read back from its bag; the demos
still succeed; the segment study's recipe plans its mix; the other mixes leave them out."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import numpy as np
import pytest

from athena_ros.bench import segment_auc
from athena_ros.episodes.reader import load_episodes
from athena_ros.sim import DEFECTS, TASKS, AlohaSim, run_expert
from athena_ros.sim.dataset import load_defect_params, load_task_mix
from athena_ros.sim.local_defects import KEY, LOCAL_DEFECTS
from athena_ros.sim.recipes import POOL, PRETRAIN, load_recipe, recipe_path
from athena_ros.sim.record import record_plan

SEGMENTS = "sim_pool_segments.yaml"
SEED = 1_000_003  # a demo seed (DEMO_SEED_BASE + 3)
# one task per family, and the three families' different phases
TASKS_READ_BACK = ("lift_right", "place_right_to_left", "transfer_cube")


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    return AlohaSim()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Each local kind and a clean demo of each task, recorded as bags with the segment
    recipe's strengths, read back: {(task, defect): (Episode, in-memory ExpertEpisode)}."""
    out = tmp_path_factory.mktemp("bags") / "local"
    plan = [(t, SEED, d) for t in TASKS_READ_BACK for d in ("clean", *LOCAL_DEFECTS)]
    record_plan(out, plan, recipe_path(SEGMENTS))
    episodes, bad = load_episodes(out)
    assert not bad
    by_id = {e.episode_id: e for e in episodes}
    sim = AlohaSim()
    result = {}
    for task in TASKS_READ_BACK:
        params = load_defect_params(recipe_path(SEGMENTS), task)
        for i, defect in enumerate(("clean", *LOCAL_DEFECTS)):
            result[task, defect] = (by_id[f"demo-{task}-{i:04d}"],
                                    run_expert(task, SEED, defect, sim, params[defect]))
    sim.close()
    return result


def _frames(episode) -> list[list[int]]:
    frames = episode.ground_truth[KEY]
    assert frames and all(0 <= a < b <= len(episode.actions) for a, b in frames)
    return frames


@pytest.mark.parametrize("task", TASKS_READ_BACK)
def test_read_back_rows_are_the_experts_samples(recorded, task):
    """The truth's frame index is the episode's row index as load_episodes reads it: one row
    per recorded action, the expert's labels exactly, the truth in the bag's metadata."""
    for defect in ("clean", *LOCAL_DEFECTS):
        bag, expert = recorded[task, defect]
        np.testing.assert_array_equal(bag.actions, expert.actions)
        assert len(bag.timestamps_ns) == len(bag.actions) == len(expert)
        assert bag.ground_truth["defect"] == defect
        if defect != "clean":
            assert bag.ground_truth[KEY] == expert.ground_truth[KEY]
            assert bag.ground_truth["expert_success"]
    assert KEY not in recorded[task, "clean"][0].ground_truth


@pytest.mark.parametrize("task", TASKS_READ_BACK)
def test_pause_frames_are_the_held_pose(recorded, task):
    bag, _ = recorded[task, "pause"]
    clean, _ = recorded[task, "clean"]
    [[a, b]] = _frames(bag)
    lo, hi = bag.ground_truth["params"]["steps"]
    assert lo <= b - a <= hi and len(bag.actions) == len(clean.actions) + (b - a)
    held = bag.actions[a:b]
    assert np.all(held == held[0])  # one constant pose, exactly
    assert np.any(bag.actions[b] != held[0])  # the next motion starts right after
    # the frame before is the preceding motion's last step, reaching the pose (not held yet)
    np.testing.assert_allclose(bag.actions[a - 1], held[0], atol=1e-12)
    assert np.any(bag.actions[a - 2] != held[0])
    # mid-task: the frames before it are the clean demo's, the frames after it too (shifted)
    np.testing.assert_array_equal(bag.actions[:a], clean.actions[:a])
    np.testing.assert_array_equal(bag.actions[b:], clean.actions[a:])
    # the robot does hold still: the joints barely move over the pause's second half
    arm = [*range(0, 6), *range(7, 13)]
    assert np.abs(np.diff(bag.qpos[(a + b) // 2 : b, arm], axis=0)).max() < 1e-3


@pytest.mark.parametrize("task", TASKS_READ_BACK)
def test_jitter_burst_frames_are_the_noisy_labels(recorded, task):
    bag, expert = recorded[task, "jitter_burst"]
    clean, _ = recorded[task, "clean"]
    [[a, b]] = _frames(bag)
    assert bag.ground_truth["burst_phase"] in ("approach", "lift", "carry")
    # the follower executed the clean targets; the labels differ on the burst's frames only
    np.testing.assert_array_equal(expert.executed, clean.actions)
    np.testing.assert_array_equal(np.delete(bag.actions, np.s_[a:b], 0),
                                  np.delete(clean.actions, np.s_[a:b], 0))
    diff = np.abs(bag.actions[a:b] - clean.actions[a:b])
    assert diff[:, :6].max() > 0.03 or diff[:, 7:13].max() > 0.03
    assert np.all(diff.max(axis=1) > 0)  # every frame of the burst is noisy
    np.testing.assert_allclose(bag.qpos, clean.qpos)  # states are clean


@pytest.mark.parametrize("task", TASKS_READ_BACK)
def test_regrasp_frames_are_the_failed_grasp(recorded, task):
    """The first close happens on air: the cube stays put, the gripper closes further than
    it does on the cube, and the frames are exactly the miss's; the real grasp follows."""
    bag, _ = recorded[task, "regrasp"]
    clean, _ = recorded[task, "clean"]
    [[a, b]] = _frames(bag)
    gripper = 6 if TASKS[task].arm == "left" else 13
    assert b - a == 20 + 15 + 20 + 10 and len(bag.actions) == len(clean.actions) + (b - a)
    np.testing.assert_array_equal(bag.actions[:a], clean.actions[:a])  # open, approach
    assert bag.actions[a - 1, gripper] == 1.0 and bag.actions[b - 1, gripper] == 1.0
    assert bag.actions[a:b, gripper].min() == 0.0  # it closes in the stretch, then reopens
    cube = bag.object_pose[a:b + 1, :3]
    assert np.abs(cube - cube[0]).max() < 1e-3  # not touched, not lifted
    # closed on air: past the width at which the cube stops the fingers in the real grasp
    on_cube = clean.qpos[a + 25 + 15 - 1, gripper]  # end of the clean demo's close
    assert bag.qpos[a:b, gripper].min() < on_cube - 0.1


@pytest.mark.parametrize("task", TASKS_READ_BACK)
def test_idle_ends_frames_are_the_still_ends(recorded, task):
    bag, _ = recorded[task, "idle_ends"]
    clean, _ = recorded[task, "clean"]
    frames = _frames(bag)
    ends = bag.ground_truth["idle_ends"]
    n = len(bag.actions)
    assert [a == 0 for a, _ in frames] == {"start": [True], "end": [False],
                                           "both": [True, False]}[ends]
    assert len(bag.actions) == len(clean.actions) + sum(b - a for a, b in frames)
    for a, b in frames:
        assert np.all(bag.actions[a:b] == bag.actions[a])
        if a == 0:  # the pose at reset, held: the robot stands where it started
            np.testing.assert_allclose(bag.actions[0], bag.qpos[0], atol=1e-6)
        else:
            assert b == n
    head = frames[0][1] if frames[0][0] == 0 else 0
    np.testing.assert_array_equal(bag.actions[head:head + len(clean.actions)], clean.actions)


def test_truth_of_reads_the_recorded_ranges(recorded):
    episodes = [bag for bag, _ in recorded.values()]
    ranges, kinds = segment_auc.truth_of(episodes)
    assert len(ranges) == len(TASKS_READ_BACK) * len(LOCAL_DEFECTS)  # clean ones left out
    for bag in episodes:
        if bag.episode_id in ranges:
            assert ranges[bag.episode_id] == bag.ground_truth[KEY]
            assert kinds[bag.episode_id] == bag.ground_truth["defect"]
    assert segment_auc.KEY == KEY


def test_local_demos_succeed_at_the_stated_rate(sim):
    """Recoverable: every local kind still gets the task done, on each task of the segment
    recipe, at least as often as its clean expert's stated rate (10 seeds each)."""
    recipe = load_recipe(SEGMENTS)
    for task in recipe.tasks:
        params = load_defect_params(recipe.path, task)
        for defect in LOCAL_DEFECTS:
            results = [run_expert(task, 2_000 + s, defect, sim, params[defect])
                       for s in range(10)]
            ok = sum(e.success for e in results)
            assert ok >= math.ceil(recipe.expert_success[task] * 10), (task, defect, ok)
            assert all(len(e) <= TASKS[task].max_steps for e in results)


def test_lengths_fit_the_task_and_truth_follows_the_cut(sim):
    """Long idle ends are cut to what max_steps leaves, and the truth says what was kept."""
    task = "lift_right"
    params = {"steps": [400, 400], "ends": ["both"]}
    e = run_expert(task, SEED, "idle_ends", sim, params)
    clean = run_expert(task, SEED, "clean", sim)
    assert len(e) == TASKS[task].max_steps
    (a0, b0), (a1, b1) = e.ground_truth[KEY]
    assert a0 == 0 and b1 == len(e) and (b0 - a0) + (b1 - a1) == len(e) - len(clean)
    assert e.success


def test_segment_recipe_plans_its_mix():
    recipe = load_recipe(SEGMENTS)
    plan = recipe.plan()
    assert recipe.kind == "pool" and len(plan) == 200 and recipe.plan() == plan
    assert recipe.harmful == LOCAL_DEFECTS and recipe.harmful_share() == pytest.approx(0.36)
    for task in recipe.tasks:
        kinds = [s.defect for s in plan if s.task == task]
        assert {d: kinds.count(d) for d in set(kinds)} == {
            "clean": 32, "pause": 5, "jitter_burst": 5, "regrasp": 4, "idle_ends": 4}
    # tasks of the many-task pool, none of the pretraining corpus; distinct instances
    assert set(recipe.tasks) <= set(load_recipe(POOL).tasks)
    assert not set(recipe.tasks) & set(load_recipe(PRETRAIN).tasks)
    assert len({s.instance for s in plan}) == len(plan)


def test_other_mixes_leave_the_local_kinds_out():
    """New kinds are appended (a kind's index seeds its draws) with fraction 0 elsewhere."""
    assert DEFECTS[:7] == ("clean", "jitter", "hesitation", "sloppy", "mode_mix", "blind",
                           "drop") and DEFECTS[7:] == LOCAL_DEFECTS
    for name in ("sim_tasks.yaml", "sim_tasks_harmful.yaml", POOL, PRETRAIN):
        for fractions in load_task_mix(recipe_path(name)).values():
            assert all(fractions[d] == 0.0 for d in LOCAL_DEFECTS), name


def test_bad_local_params(sim):
    with pytest.raises(ValueError, match="none of the phases"):
        run_expert("lift_right", SEED, "jitter_burst", sim, {"phases": ["juggle"]})
