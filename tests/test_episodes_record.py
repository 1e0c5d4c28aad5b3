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


def test_record_sim_cameras_write_the_frames_a_live_policy_sees(tmp_path: Path, capsys) -> None:
    """--cameras: every step's frame of each camera, rendered and downsampled as a live
    policy's input, reads back through the vision spec pixel for pixel."""
    from athena_ros.episodes.observation import ObservationSpec, resize
    from athena_ros.episodes.topics import camera_topic
    from athena_ros.sim import AlohaSim, plan_dataset, run_expert

    out = tmp_path / "bags" / "cams"
    args = ["record-sim", "--tasks", "lift_right", "--episodes", "1", "--out", str(out),
            "--seed", "3", "--cameras", "cam_high", "cam_right_wrist", "--image-size", "6x8"]
    assert main(args) == 0
    capsys.readouterr()
    (info,) = list_episodes(out, verify=True)
    spec = ObservationSpec(object_pose=False, cameras=("cam_high", "cam_right_wrist"),
                           image_size=(6, 8))
    ep = read_episode(info.path, spec=spec)
    stack = ep.image_stack(spec)  # (T, 2, 3, 6, 8)
    assert stack.shape == (len(ep.actions), 2, 3, 6, 8)
    assert (np.abs(np.diff(stack[:, 1].astype(int), axis=0)).sum() > 0)  # the wrist moves
    task, seed, _ = plan_dataset(["lift_right"], 1, {"lift_right": {"clean": 1.0}}, 3)[0]
    sim = AlohaSim()
    try:
        expert = run_expert(task, seed, "clean", sim, observe=lambda s: resize(
            s.render("cam_right_wrist"), (6, 8)))
    finally:
        sim.close()
    want = np.stack(expert.frames).transpose(0, 3, 1, 2)
    np.testing.assert_array_equal(stack[:, 1], want)
    topics = set(yaml_topics(info.path))
    assert {camera_topic("cam_high"), camera_topic("cam_right_wrist")} <= topics
    assert camera_topic("cam_left_wrist") not in topics
    assert main([*args[:-5], "--cameras", "cam_nope"]) == 2
    assert "unknown camera" in capsys.readouterr().out


def yaml_topics(path: Path) -> list[str]:
    import yaml

    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return [t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]]
