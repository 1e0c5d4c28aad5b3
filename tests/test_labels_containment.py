"""Labels: containment by resolved path inside the dataset directory, and the
journal of pending labels (core, no ROS)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from athena_ros.episodes import EpisodeError, InvalidNameError, episode_dir, set_label
from athena_ros.episodes import facts as F
from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.pending import (
    JOURNAL_NAME,
    PendingLabel,
    PendingLabels,
    episode_state,
    recording_kind,
)
from athena_ros.episodes.recording import INCOMPLETE_DIR, MARKER
from athena_ros.episodes.writer import write_episode


def _rollout(root: Path, dataset: str, eid: str) -> Path:
    rng = np.random.default_rng(0)
    return write_episode(root, dataset, eid, kind="rollout", task="lift_right",
                         qpos=rng.normal(size=(6, 14)), qvel=rng.normal(size=(6, 14)),
                         actions=rng.normal(size=(5, 14)), object_pose=rng.normal(size=(6, 7)))


def _two_datasets(tmp_path: Path) -> tuple[Path, Path, bytes]:
    """Dataset ``a`` whose ``rollout-x`` is a symlink to dataset ``b``'s ``rollout-y``."""
    target = _rollout(tmp_path, "b", "rollout-y")
    (tmp_path / "a").mkdir()
    link = tmp_path / "a" / "rollout-x"
    link.symlink_to(Path("..") / "b" / "rollout-y")
    return link, target, (target / "metadata.yaml").read_bytes()


def test_episode_dir_refuses_a_symlink_into_another_dataset(tmp_path: Path) -> None:
    _two_datasets(tmp_path)
    with pytest.raises(InvalidNameError, match="outside its dataset"):
        episode_dir(tmp_path, "a", "rollout-x")
    assert episode_dir(tmp_path, "b", "rollout-y") == (tmp_path / "b" / "rollout-y").resolve()


def test_episode_dir_refuses_a_dataset_outside_the_bag_root(tmp_path: Path) -> None:
    (tmp_path / "root").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "root" / "ds").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(InvalidNameError, match="escapes the bag root"):
        episode_dir(tmp_path / "root", "ds", "rollout-1")


def test_set_label_within_the_dataset_refuses_a_symlinked_bag(tmp_path: Path) -> None:
    link, target, before = _two_datasets(tmp_path)
    with pytest.raises(EpisodeError, match="outside the dataset"):
        set_label(link, True, F.SOURCE_OPERATOR, within=tmp_path / "a")
    assert (target / "metadata.yaml").read_bytes() == before
    assert set_label(target, True, F.SOURCE_OPERATOR, within=tmp_path / "b")
    assert read_metadata(target)["custom_data"][F.KEY_LABEL] == F.LABEL_SUCCESS


def test_set_label_refuses_a_symlinked_metadata_file(tmp_path: Path) -> None:
    _link, target, before = _two_datasets(tmp_path)
    other = _rollout(tmp_path, "a", "rollout-z")
    (other / "metadata.yaml").unlink()
    (other / "metadata.yaml").symlink_to(target / "metadata.yaml")
    with pytest.raises(EpisodeError, match="unreadable bag metadata"):
        set_label(other, True, F.SOURCE_OPERATOR, within=tmp_path / "a")
    assert (target / "metadata.yaml").read_bytes() == before


@pytest.mark.parametrize("history", ["not json", "{\"a\": 1}"])
def test_set_label_refuses_an_unreadable_history(tmp_path: Path, history: str) -> None:
    path = _rollout(tmp_path, "ds", "rollout-h")
    doc = yaml.safe_load((path / "metadata.yaml").read_text())
    doc["rosbag2_bagfile_information"]["custom_data"][F.KEY_LABEL_HISTORY] = history
    (path / "metadata.yaml").write_text(yaml.safe_dump(doc))
    before = (path / "metadata.yaml").read_bytes()
    with pytest.raises(EpisodeError, match="unreadable label history"):
        set_label(path, True, F.SOURCE_OPERATOR)
    assert (path / "metadata.yaml").read_bytes() == before
    assert not [p for p in path.iterdir() if p.name.endswith(".tmp")]


def test_pending_labels_survive_a_reload_and_vanish_when_taken(tmp_path: Path) -> None:
    journal = PendingLabels(tmp_path)
    journal.add(PendingLabel("rollout-1", True, "auto", "", 5))
    journal.add(PendingLabel("rollout-2", False, "operator", "slipped", 6))
    journal.add(PendingLabel("rollout-1", False, "operator", "", 7))
    again = PendingLabels(tmp_path)
    assert again.load() == []
    assert again.labels == journal.labels and again.episode_ids() == ["rollout-1", "rollout-2"]
    assert [p.stamp_ns for p in again.of("rollout-1")] == [5, 7]
    again.remove("rollout-1")
    fresh = PendingLabels(tmp_path)
    fresh.load()
    assert [p.episode_id for p in fresh.labels] == ["rollout-2"]
    fresh.remove("rollout-2")
    assert not (tmp_path / JOURNAL_NAME).exists()  # empty: no file left in the dataset


def test_pending_journal_that_is_garbage_is_reported_not_fatal(tmp_path: Path) -> None:
    (tmp_path / JOURNAL_NAME).write_text(json.dumps(
        [{"episode_id": "r", "success": True, "source": "auto", "note": "", "stamp_ns": 1},
         {"episode_id": "r", "bogus": 1}, {"episode_id": 3, "success": "yes", "source": "auto",
                                           "note": "", "stamp_ns": 1}]))
    journal = PendingLabels(tmp_path)
    problems = journal.load()
    assert len(problems) == 2 and all("dropped" in p for p in problems)
    assert [p.episode_id for p in journal.labels] == ["r"]
    (tmp_path / JOURNAL_NAME).write_text("{not json")
    assert "unreadable" in PendingLabels(tmp_path).load()[0]


def test_episode_state_follows_recording_recovery_and_discard(tmp_path: Path) -> None:
    path = tmp_path / "ds" / "rollout-1"
    path.mkdir(parents=True)
    (path / MARKER).write_text(json.dumps({"kind": "rollout"}))
    assert episode_state(path)[0] == "wait" and recording_kind(path) == "rollout"
    (path / MARKER).unlink()
    assert episode_state(path)[0] == "gone"  # neither marker nor metadata
    path.rename(tmp_path / "ds" / "moved")
    state, reason = episode_state(path)
    assert state == "gone" and "discarded" in reason
    (tmp_path / "ds" / INCOMPLETE_DIR / "rollout-1").mkdir(parents=True)
    state, reason = episode_state(path)
    assert state == "gone" and "could not be recovered" in reason
    done = _rollout(tmp_path, "ds", "rollout-2")
    assert episode_state(done) == ("ready", "")
    (tmp_path / "ds" / "bad").mkdir()
    (tmp_path / "ds" / "bad" / MARKER).write_text("{")
    with pytest.raises(EpisodeError, match="unreadable recording marker"):
        recording_kind(tmp_path / "ds" / "bad")
