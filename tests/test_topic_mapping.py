"""Bags recorded by other tools curate after a topic mapping (interbotix layout)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from athena_ros.cli import main as cli
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import TopicMapping
from athena_ros.episodes.reader import load_episodes, read_episode

REPO = Path(__file__).resolve().parents[1]
INTERBOTIX = REPO / "config" / "mappings" / "interbotix_aloha.yaml"


@pytest.fixture(scope="module")
def interbotix_bags(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("interbotix") / "aloha_lab"
    root.mkdir()
    script = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(script), str(root), "6"], check=True, timeout=120)
    return root


def test_mapping_reads_the_arrays_back_in_aloha_order(interbotix_bags: Path) -> None:
    expected = np.load(interbotix_bags / "expected.npz")
    mapping = TopicMapping.from_yaml(INTERBOTIX)
    episodes, bad = load_episodes(interbotix_bags, mapping=mapping, task="transfer_cube")
    assert not bad and len(episodes) == 6
    for episode in episodes:  # joint orders differ between episodes; names decide
        np.testing.assert_allclose(episode.qpos, expected[f"{episode.episode_id}/qpos"])
        np.testing.assert_allclose(episode.actions, expected[f"{episode.episode_id}/actions"])
        assert episode.kind == "demo" and episode.task == "transfer_cube"


def test_unmapped_bag_names_the_missing_topics(interbotix_bags: Path) -> None:
    with pytest.raises(EpisodeError, match="missing topic.*/action"):
        read_episode(interbotix_bags / "episode_000")


def test_curate_cli_with_the_interbotix_mapping(interbotix_bags: Path, tmp_path: Path) -> None:
    out = tmp_path / "tss.json"
    args = ["curate", "--bags", str(interbotix_bags), "--mapping", str(INTERBOTIX),
            "--method", "tss", "--ratio", "0.5", "--out", str(out)]
    assert cli([*args, "--task", "transfer_cube"]) == 0
    result = json.loads(out.read_text())
    assert len(result["demos"]) == 6 and sum(d["kept"] for d in result["demos"]) == 3
    assert result["tasks"] == {"transfer_cube": {"total": 6, "kept": 3}}


def test_curate_without_task_or_with_a_bad_mapping_is_refused(interbotix_bags: Path,
                                                              tmp_path: Path, capsys) -> None:
    assert cli(["curate", "--bags", str(interbotix_bags), "--mapping", str(INTERBOTIX),
                "--method", "distillation"]) == 1
    assert "--task" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nstate: [{topic: /a, joints: [a, b]}]\naction: []\n")
    assert cli(["curate", "--bags", str(interbotix_bags), "--mapping", str(bad),
                "--method", "tss", "--task", "t"]) == 1
    assert "expected 14" in capsys.readouterr().out
