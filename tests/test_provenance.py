"""A result remembers how its data was read (format, mapping and its content hash, adapter):
a LeRobot dataset is curated without ``--mapping`` (the installed mapping that fits it), its
export needs none either, another mapping is refused by ``export`` and by the finetuner."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from athena_ros.cli import main as cli
from athena_ros.episodes.mapping import ATHENA, load_mapping
from athena_ros.episodes.source import MappingMismatch, SourceReading, mapping_for_reading
from tests.test_lerobot import data  # noqa: F401 (LeRobot v2.1/v3.0 datasets and a checkpoint)


def test_a_lerobot_dataset_is_curated_and_exported_without_a_mapping(
        data, tmp_path: Path, caplog) -> None:  # noqa: F811
    result = tmp_path / "r.json"
    with caplog.at_level(logging.INFO, logger="athena_ros.episodes.source"):
        assert cli(["curate", "--bags", str(data["v30"]), "--checkpoint", str(data["ckpt"]),
                    "--config", str(data["config"]), "--method", "athena", "--ratio", "0.34",
                    "--out", str(result)]) == 0
    assert "with the installed mapping lerobot_aloha, which fits its columns" in caplog.text
    outcome = json.loads(result.read_text())
    assert outcome["source_reading"] == {
        "format": "lerobot", "mapping": "lerobot_aloha",
        "mapping_hash": load_mapping("lerobot_aloha").digest}
    assert outcome["adapter"]["spec"] == "" and outcome["adapter"]["checkpoint_id"]
    assert outcome["adapter"]["class"].endswith("FlowMatchingAdapter")
    with_mapping = tmp_path / "m.json"
    assert cli(["curate", "--bags", str(data["v30"]), "--checkpoint", str(data["ckpt"]),
                "--config", str(data["config"]), "--method", "athena", "--ratio", "0.34",
                "--mapping", "lerobot_aloha", "--out", str(with_mapping)]) == 0
    scores = {d["episode_id"]: d["score"] for d in json.loads(with_mapping.read_text())["demos"]}
    assert {d["episode_id"]: d["score"] for d in outcome["demos"]} == scores
    to = tmp_path / "kept"
    assert cli(["export", str(result), "--to", str(to), "--format", "rosbag2"]) == 0
    kept = sorted(d["episode_id"] for d in outcome["demos"] if d["kept"])
    assert sorted(p.name for p in to.iterdir() if not p.name.startswith(".")) == kept


def test_export_refuses_another_mapping_than_the_one_that_read_the_data(
        data, tmp_path: Path, capsys) -> None:  # noqa: F811
    result = tmp_path / "r.json"
    assert cli(["curate", "--bags", str(data["bags"]), "--method", "jerk", "--ratio", "0.5",
                "--out", str(result)]) == 0
    assert json.loads(result.read_text())["source_reading"]["mapping"] == "athena"
    capsys.readouterr()
    assert cli(["export", str(result), "--to", str(tmp_path / "x"), "--format", "list",
                "--mapping", "interbotix_aloha"]) == 1
    out = capsys.readouterr().out
    assert "read with mapping 'athena'" in out and "nothing was exported" in out
    assert not (tmp_path / "x").exists()
    assert cli(["export", str(result), "--to", str(tmp_path / "y"), "--format", "list",
                "--mapping", "athena"]) == 0


def test_a_changed_mapping_file_is_refused(tmp_path: Path) -> None:
    lerobot = load_mapping("lerobot_aloha")
    path = tmp_path / "mine.yaml"
    text = Path("config/mappings/lerobot_aloha.yaml").read_text()
    path.write_text(text)
    reading = SourceReading("lerobot", str(path), load_mapping(path).digest)
    assert mapping_for_reading(reading, None, "r").digest == lerobot.digest  # same content
    path.write_text(text + "\nmax_gap_s: 0.5\n")  # reads a gap of 0.5 s as a hole now
    with pytest.raises(MappingMismatch, match="changed since it read the dataset"):
        mapping_for_reading(reading, None, "r")
    assert mapping_for_reading(None, None, "old result") is ATHENA


def test_the_digest_is_what_the_mapping_reads_not_its_name() -> None:
    lerobot = load_mapping("lerobot_aloha")
    import dataclasses

    assert dataclasses.replace(lerobot, name="renamed").digest == lerobot.digest
    assert dataclasses.replace(lerobot, max_gap_s=1.0).digest != lerobot.digest
    assert ATHENA.digest != lerobot.digest
