"""Scripted experts, defects, task mix and dataset plans, and the `experts` verb."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import numpy as np
import pytest

from athena_ros.cli import main
from athena_ros.sim import (
    DEFECTS,
    TASKS,
    AlohaSim,
    load_defect_params,
    load_task_mix,
    plan_dataset,
    run_expert,
)
from athena_ros.sim.dataset import generate
from athena_ros.sim.tasks import ORIGINAL_TASKS


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    return AlohaSim()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_clean_expert_succeeds(sim, task):
    for seed in (0, 1, 2):
        episode = run_expert(task, seed, sim=sim)
        assert episode.success, f"{task} seed {seed}"
        assert len(episode.observations) == len(episode.actions) <= TASKS[task].max_steps
        assert episode.actions.shape[1] == 14
        assert episode.ground_truth["defect"] == "clean"
        # success is checkable in closed loop: the sim says so after the last step
        assert sim.success()


def test_same_seed_same_arrays(sim):
    a = run_expert("lift_left", 11, "jitter", sim)
    b = run_expert("lift_left", 11, "jitter", AlohaSim())
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(
        np.stack([o.vector() for o in a.observations]),
        np.stack([o.vector() for o in b.observations]),
    )
    assert a.ground_truth == b.ground_truth


def test_defects(sim):
    clean = run_expert("lift_right", 5, "clean", sim)
    jitter = run_expert("lift_right", 5, "jitter", sim)
    assert jitter.actions.shape == clean.actions.shape
    assert 0.005 < np.sqrt(np.mean((jitter.actions - clean.actions)[:, 7:13] ** 2)) < 0.1
    assert jitter.ground_truth["noise_rms"] > 0
    # the labels are wrong, the robot executed the clean targets: same states, success
    np.testing.assert_array_equal(jitter.executed, clean.actions)
    np.testing.assert_array_equal(
        np.stack([o.vector() for o in jitter.observations]),
        np.stack([o.vector() for o in clean.observations]),
    )
    assert jitter.success and clean.executed is None
    offset = np.array(jitter.ground_truth["label_offset"])
    assert offset.shape == (14,) and np.abs(offset[7:13]).max() > 0.02

    slow = run_expert("lift_right", 5, "hesitation", sim)
    assert slow.success and len(slow) > len(clean)
    assert slow.ground_truth["pauses"]

    sloppy = run_expert("lift_right", 5, "sloppy", sim)
    offset = np.array(sloppy.ground_truth["grasp_offset"])
    lo, hi = load_defect_params()["sloppy"]["offset"]
    assert lo <= np.linalg.norm(offset[:2]) <= hi

    mode = run_expert("lift_right", 5, "mode_mix", sim)
    assert mode.success and mode.ground_truth["mode"] == 1
    # the other strategy turns the wrist by a quarter turn at the grasp
    assert abs(abs(mode.actions[70, 12] - clean.actions[70, 12]) - np.pi / 2) < 0.3
    for episode in (clean, jitter, slow, sloppy, mode):  # goes into bag metadata
        assert json.loads(json.dumps(episode.ground_truth)) == episode.ground_truth


def test_jitter_labels_carry_the_station_offset(sim):
    """Mean of (labels - executed) over a jitter demo's arm joints is its ground-truth offset,
    within the AR(1) noise of a T-step mean; the offset is the config's, scaled."""
    params = load_defect_params()["jitter"]
    arm = [*range(0, 6), *range(7, 13)]
    for task, seed in (("lift_right", 5), ("lift_left", 7)):
        e = run_expert(task, seed, "jitter", sim)
        offset = np.array(e.ground_truth["label_offset"])
        mean = (e.actions - e.executed)[:, arm].mean(axis=0)
        c, sigma = params["correlation"], params["std"]
        tol = 4 * sigma * np.sqrt((1 + c) / (1 - c) / len(e.actions))  # 4 std of an AR(1) mean
        np.testing.assert_allclose(mean, offset[arm], atol=tol, rtol=0)
        assert np.abs(offset[arm]).max() > 2 * tol  # an offset this test can tell from none
        config = np.array(params["offset"] * 2)
        scale = offset[arm][config != 0] / config[config != 0]
        np.testing.assert_allclose(scale, scale[0], atol=1e-3)  # offsets rounded to 1e-5
        lo, hi = params["offset_scale"]
        assert lo - 1e-3 <= scale[0] <= hi + 1e-3
        assert np.all(offset[[6, 13]] == 0) and np.all(offset[arm][config == 0] == 0)


def test_sloppy_grasps_often_fail(sim):
    results = [run_expert("lift_right", s, "sloppy", sim).success for s in range(8)]
    assert 0 < sum(results) < len(results)


def test_harmful_defects_are_systematic(sim):
    """Sloppy offsets point the same way in every demo (an operator's consistent error), and
    jitter labels carry the same station offset, so they teach a bias rather than average out."""
    params = load_defect_params()
    offsets = [
        np.array(run_expert("lift_right", s, "sloppy", sim).ground_truth["grasp_offset"][:2])
        for s in range(4)
    ]
    centre = np.deg2rad(params["sloppy"]["direction_deg"])
    for o in offsets:
        angle = np.arctan2(o[1], o[0]) - centre
        assert abs(np.angle(np.exp(1j * angle))) <= np.deg2rad(
            params["sloppy"]["direction_spread_deg"]
        ) + 1e-9
    labels = [run_expert("lift_left", s, "jitter", sim) for s in (0, 1)]
    signs = [np.sign(np.array(e.ground_truth["label_offset"])) for e in labels]
    np.testing.assert_array_equal(signs[0], signs[1])


def test_bad_input(sim):
    with pytest.raises(ValueError, match="unknown task"):
        run_expert("juggle", 0, sim=sim)
    with pytest.raises(ValueError, match="unknown defect"):
        run_expert("lift_right", 0, "tired", sim=sim)


def test_task_mix_and_plan(tmp_path):
    mix = load_task_mix()
    assert set(mix) == set(ORIGINAL_TASKS) and set(mix) <= set(TASKS)  # the default mix
    for fractions in mix.values():
        assert set(fractions) == set(DEFECTS) and sum(fractions.values()) == pytest.approx(1)
    plan = plan_dataset(["lift_right", "transfer_cube"], 10, mix, seed=3)
    assert plan == plan_dataset(["lift_right", "transfer_cube"], 10, mix, seed=3)
    assert plan != plan_dataset(["lift_right", "transfer_cube"], 10, mix, seed=4)
    assert len(plan) == 20 and len({(t, s) for t, s, _ in plan}) == 20
    lift = [d for t, _, d in plan if t == "lift_right"]
    for defect, fraction in mix["lift_right"].items():
        assert abs(lift.count(defect) - fraction * 10) < 1  # largest remainder
    with pytest.raises(ValueError, match="unknown task"):
        plan_dataset(["juggle"], 1, mix, 0)

    bad = tmp_path / "mix.yaml"
    bad.write_text("tasks:\n  lift_right: {clean: 0.5, jitter: 0.2}\n")
    with pytest.raises(ValueError, match="sum to 1"):
        load_task_mix(str(bad))
    bad.write_text("tasks:\n  lift_right: {clean: 0.5, wobble: 0.5}\n")
    with pytest.raises(ValueError, match="unknown defect"):
        load_task_mix(str(bad))


def test_generate_runs_a_plan(sim):
    plan = [("lift_right", 1_000_001, "hesitation"), ("lift_left", 1_000_002, "clean")]
    episodes = list(generate(plan, sim))
    assert [(e.task, e.seed, e.defect) for e in episodes] == plan
    assert all(e.success for e in episodes)


def test_task_specific_strengths():
    assert (
        load_defect_params(task="transfer_cube")["jitter"]["std"]
        < load_defect_params()["jitter"]["std"]
    )


def test_experts_verb(tmp_path, capsys):
    out = tmp_path / "experts.json"
    assert main(["experts", "--tasks", "lift_left", "--seeds", "2", "--json", str(out)]) == 0
    assert "lift_left" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["tasks"]["lift_left"]["success"] == 2
    assert main(["experts", "--tasks", "juggle", "--seeds", "1"]) == 2
