"""record-sim writes simulator demos as bags that read back to the expert's arrays."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from athena_ros.cli import main
from athena_ros.episodes import list_episodes, read_episode
from athena_ros.episodes.topics import JOINT_NAMES


def test_joint_names_match_simulator() -> None:
    from athena_ros.sim import JOINT_NAMES as SIM_JOINT_NAMES

    assert tuple(SIM_JOINT_NAMES) == JOINT_NAMES


def test_record_sim_round_trip(tmp_path: Path, capsys) -> None:
    from athena_ros.sim import load_task_mix, plan_dataset, run_expert

    out = tmp_path / "bags" / "demo_mix"
    args = [
        "record-sim",
        "--tasks",
        "lift_left",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--mix",
        "config/sim_tasks.yaml",
        "--seed",
        "5",
    ]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["written"]["lift_left"]["episodes"] == 2
    catalog = list_episodes(out, verify=True)
    assert [i.episode_id for i in catalog] == ["demo-lift_left-0000", "demo-lift_left-0001"]
    task, seed, defect = plan_dataset(["lift_left"], 2, load_task_mix("config/sim_tasks.yaml"), 5)[
        1
    ]
    expert = run_expert(task, seed, defect)
    ep = read_episode(catalog[1].path)
    assert ep.kind == "demo" and ep.task == "lift_left" and ep.label is None
    assert ep.ground_truth["defect"] == defect and ep.ground_truth["seed"] == seed
    np.testing.assert_array_equal(ep.actions, expert.actions)
    np.testing.assert_array_equal(ep.observations(), [o.vector() for o in expert.observations])
    assert main(args) == 0  # a second run skips the complete episodes
    assert json.loads(capsys.readouterr().out)["skipped"] == 2
