"""As a lab would do it: bags in the Interbotix ALOHA layout with four
cameras and no simulator topics, written by a rosbags-only script -> episode facts tagged ->
``train --mapping interbotix_aloha --obs images`` -> labeled rollouts -> ``curate --method
athena``: it works, is deterministic, refuses a mismatched checkpoint printing both specs, and
matches the curator node's result on the same bags."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from athena_ros.cli import main as cli
from tests.ros_required import require

REPO = Path(__file__).resolve().parents[1]
MAPPING = "interbotix_aloha"  # the installed mapping, found by name
MAPPING_FILE = REPO / "config" / "mappings" / "interbotix_aloha.yaml"
TASK = "transfer_cube"
ROLLOUTS = {"episode_005": "success", "episode_006": "failure", "episode_007": "success"}
INFLUENCE = {"projection": {"k_in": 6, "k_out": 6}, "hessian": {"rank": 16, "oversampling": 4},
             "featurize": {"num_draws": 2, "batch_size": 32}}


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lab")
    bags = root / "bags" / "aloha_lab"
    bags.mkdir(parents=True)
    script = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(script), str(bags), "8", "--cameras", "48x64"],
                   check=True, timeout=300)
    (bags / "expected.npz").unlink()
    demos = sorted(str(p) for p in bags.iterdir() if p.name not in ROLLOUTS)
    assert cli(["tag", *demos, "--task", TASK, "--kind", "demo"]) == 0
    for name, label in ROLLOUTS.items():
        assert cli(["tag", str(bags / name), "--task", TASK, "--kind", "rollout",
                    "--label", label]) == 0
    config = root / "influence.yaml"
    config.write_text(yaml.safe_dump(INFLUENCE))
    ckpt = root / "vision_policy"
    assert cli(["train", "--bags", str(bags), "--mapping", MAPPING, "--obs", "images",
                "--image-size", "24x32", "--out", str(ckpt), "--preset", "tiny", "--steps", "20",
                "--batch-size", "16", "--horizon", "8", "--execute", "4", "--no-progress"]) == 0
    return {"bags": bags, "ckpt": ckpt, "config": config, "root": root}


def curate(lab, out: Path, checkpoint: Path | None = None) -> int:
    return cli(["curate", "--bags", str(lab["bags"]), "--mapping", MAPPING, "--method", "athena",
                "--checkpoint", str(checkpoint or lab["ckpt"]), "--config", str(lab["config"]),
                "--ratio", "0.4", "--out", str(out)])


def test_vision_checkpoint_from_the_lab_bags(lab) -> None:
    config = json.loads((lab["ckpt"] / "config.json").read_text())
    spec = config["policy"]["observation"]
    assert spec["cameras"] == ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
    assert spec["image_size"] == [24, 32] and not spec["object_pose"]
    assert config["policy"]["tasks"] == [TASK] and len(config["episodes"]) == 5


def test_curate_athena_is_deterministic(lab, tmp_path: Path) -> None:
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    assert curate(lab, first) == 0 and curate(lab, second) == 0
    a, b = json.loads(first.read_text()), json.loads(second.read_text())
    assert a["rollouts_used"] == 3 and len(a["demos"]) == 5 and not a["skipped"]
    assert sum(d["kept"] for d in a["demos"]) == 3
    assert a["demos"] == b["demos"] and a["checkpoint_id"] == b["checkpoint_id"]


def test_a_checkpoint_of_another_spec_is_refused_printing_both(lab, tmp_path, capsys) -> None:
    state_ckpt = tmp_path / "proprio_policy"
    assert cli(["train", "--bags", str(lab["bags"]), "--mapping", MAPPING, "--obs", "proprio",
                "--out", str(state_ckpt), "--preset", "tiny", "--steps", "2", "--horizon", "8",
                "--execute", "4", "--no-progress"]) == 0
    sim_mapping = tmp_path / "no_cams.yaml"
    doc = yaml.safe_load(MAPPING_FILE.read_text())
    sim_mapping.write_text(yaml.safe_dump({**doc, "cameras": doc["cameras"][:2]}))
    capsys.readouterr()
    code = cli(["curate", "--bags", str(lab["bags"]), "--mapping", str(sim_mapping),
                "--checkpoint", str(lab["ckpt"]), "--out", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert code == 1
    assert "cameras cam_high,cam_low,cam_left_wrist,cam_right_wrist at 24x32" in out
    assert "the dataset provides qpos+qvel (28-D), cameras cam_high,cam_low at 24x32" in out


@pytest.mark.slow
def test_the_curator_node_matches_the_cli_on_the_same_bags(lab, tmp_path: Path) -> None:
    require("rclpy")

    from tests.nodes_harness import NodeProcess, first_curation_result

    out = tmp_path / "cli.json"
    assert curate(lab, out) == 0
    offline = json.loads(out.read_text())
    bags = lab["bags"]
    curator = NodeProcess("curator", tmp_path, {
        "bag_root": str(bags.parent), "dataset": bags.name, "checkpoint": str(lab["ckpt"]),
        "method": "athena", "ratio": 0.4, "influence_config": str(lab["config"]),
        "mapping": MAPPING, "task": TASK,
    })
    live = first_curation_result(curator)
    assert live.rollouts_used == 3 and live.checkpoint_id == offline["checkpoint_id"]
    assert sorted(d.episode_id for d in live.demos if d.kept) == sorted(
        d["episode_id"] for d in offline["demos"] if d["kept"])
    by_id = {d["episode_id"]: d["score"] for d in offline["demos"]}
    for d in live.demos:
        assert d.score == pytest.approx(by_id[d.episode_id], rel=1e-6)
