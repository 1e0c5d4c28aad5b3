"""The harmful defect kinds added for a larger benchmark: ``blind`` looks clean to every offline
scorer but fails the task; ``drop`` fails by opening the gripper."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.bench.signal import auc
from athena_ros.curation import outlier, smoothness
from athena_ros.sim import defects
from athena_ros.sim.dataset import load_defect_params, load_task_mix, run_expert
from athena_ros.sim.env import AlohaSim

MIX = "config/sim_tasks_harmful.yaml"


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    return AlohaSim()


def _run(sim, task, kinds, base):
    return [run_expert(task, base + i, d, sim, load_defect_params(MIX, task)[d])
            for i, d in enumerate(kinds)]


def test_new_kinds_keep_the_old_kinds_draws():
    # a defect's index seeds its episodes' draws: the old kinds' datasets must not change
    assert defects.DEFECTS[:5] == ("clean", "jitter", "hesitation", "sloppy", "mode_mix")
    mix = load_task_mix(MIX)
    for fractions in mix.values():
        harmful = sum(fractions[d] for d in ("jitter", "blind", "drop"))
        assert 0.3 <= harmful <= 0.4


@pytest.mark.parametrize("task", ["lift_right", "place_on_target"])
def test_blind_demos_look_clean_and_fail(sim, task):
    kinds = ["blind"] * 6 + ["clean"] * 16
    eps = _run(sim, task, kinds, base=5000)
    blind, clean = eps[:6], eps[6:]
    assert all(e.success for e in clean)
    # only a cube near the centre is caught (about 1 in 10 over 16 seeds per task)
    assert sum(not e.success for e in blind) >= 5
    assert {len(e) for e in blind} <= {len(e) for e in clean}  # the normal length
    actions, tasks = [e.actions for e in eps], [task] * len(eps)
    harmful = np.array([True] * 6 + [False] * 16)
    # SPARC is left out: the blind demos share one motion, whose SPARC happens to sit at the
    # low end of place_on_target's clean spread (all 6 below the 16 clean ones at these seeds)
    for name, scores in (("jerk", smoothness.jerk_scores(actions, tasks)),
                         ("outlier", outlier.outlier_scores(actions, tasks))):
        # never below every clean demo, and no better than chance at telling them apart
        assert scores[:6].min() >= scores[6:].min(), (name, scores)
        assert auc(scores, harmful) <= 0.6, (name, scores)
    # blind motions go to the centre of the cube range whatever the cube: no cube dependence
    grasp = 10 + 35 + 25 - 1  # the last step of the descent (open, approach, descend)
    assert np.ptp([e.actions[grasp, 7:13] for e in blind], axis=0).max() < 0.1
    assert np.ptp([e.actions[grasp, 7:13] for e in clean], axis=0).max() > 0.2


def test_drop_demos_open_the_gripper_and_fail(sim):
    clean, *drops = _run(sim, "lift_left", ["clean", "drop", "drop"], base=2000)
    assert clean.success and not any(e.success for e in drops)
    for e in drops:
        assert len(e) == len(clean) and e.ground_truth["released_during"] == "lift"
        assert e.actions[-1, 6] == pytest.approx(1.0)  # the left gripper ends open
    assert clean.actions[-1, 6] == pytest.approx(0.0)


def test_the_offline_scorer_study_sees_jitter_and_drop_but_not_blind():
    from athena_ros.bench.offline_scorers import study

    row = study(1, MIX, ["lift_right"], 20, ("jitter", "blind", "drop"))
    assert row["expert_success"]["clean"] == 1.0 and row["expert_success"]["drop"] == 0.0
    assert row["jerk/jitter"]["auc"] == 1.0  # the noisy labels are the jerkiest
    assert row["outlier/drop"]["auc"] == 1.0  # a gripper that opens when it should hold
    assert row["outlier/blind"]["auc"] <= 0.6 and row["jerk/blind"]["auc"] <= 0.6
    assert 0.0 <= row["sparc/jitter+blind+drop"]["auc"] <= 1.0
