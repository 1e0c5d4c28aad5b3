"""`athena-ros tag` turns bags recorded by other tools into a dataset."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from athena_ros.cli import main as cli
from athena_ros.episodes import facts as F
from athena_ros.episodes import set_label
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.reader import list_episodes, load_episodes
from athena_ros.episodes.tag import tag, tag_facts

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def lab_bags(tmp_path: Path) -> Path:
    root = tmp_path / "lab_day2"
    root.mkdir()
    script = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(script), str(root), "4"], check=True, timeout=120)
    return root


def _custom(bag: Path) -> dict[str, str]:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return meta.get("custom_data") or {}


def test_tag_makes_a_dataset_of_foreign_bags(lab_bags: Path, capsys) -> None:
    bags = sorted(p for p in lab_bags.iterdir() if p.is_dir())
    assert all(not _custom(b) for b in bags)  # what `ros2 bag record` writes
    assert cli(["tag", *map(str, bags[:2]), "--task", "transfer_cube"]) == 0
    assert cli(["tag", str(bags[2]), "--task", "transfer_cube", "--kind", "rollout",
                "--label", "success"]) == 0
    assert cli(["tag", str(bags[3]), "--task", "transfer_cube", "--kind", "rollout",
                "--label", "failure", "--dataset", "lab_day2"]) == 0
    assert "tagged" in capsys.readouterr().out
    assert _custom(bags[0]) == {F.KEY_EPISODE_ID: "episode_000", F.KEY_KIND: "demo",
                                F.KEY_TASK: "transfer_cube"}
    c = _custom(bags[3])
    assert (c[F.KEY_KIND], c[F.KEY_LABEL], c[F.KEY_LABEL_SOURCE], c[F.KEY_DATASET]) == (
        "rollout", "failure", "operator", "lab_day2")
    assert [h["label"] for h in json.loads(c[F.KEY_LABEL_HISTORY])] == ["failure"]
    # The rest of metadata.yaml is kept: the bag still reads, and the catalog sees the facts.
    episodes, bad = load_episodes(lab_bags, mapping=load_mapping("interbotix_aloha"))
    assert not bad
    assert [(e.kind, e.task, e.label) for e in episodes] == [
        ("demo", "transfer_cube", None), ("demo", "transfer_cube", None),
        ("rollout", "transfer_cube", "success"), ("rollout", "transfer_cube", "failure")]
    assert [i.kind for i in list_episodes(lab_bags)] == ["demo", "demo", "rollout", "rollout"]
    # Tagged rollouts are what the labeler accepts: an auto label does not replace the
    # operator's, an operator relabel through tag does.
    assert not set_label(bags[2], False, source="auto")
    assert tag([bags[2]], label="failure")[0][F.KEY_LABEL] == "failure"
    assert len(json.loads(_custom(bags[2])[F.KEY_LABEL_HISTORY])) == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--kind", "teleop"], "invalid choice"),
        (["--label", "ok"], "invalid choice"),
    ],
)
def test_unknown_kind_or_label_is_a_usage_error(lab_bags: Path, args, message, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        cli(["tag", str(lab_bags / "episode_000"), *args])
    assert exc.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"task": "../escape"}, "invalid task"),
        ({"task": "pick place"}, "invalid task"),
        ({"dataset": "a/b"}, "invalid dataset"),
        ({"kind": "teleop"}, "unknown kind"),
        ({"label": "ok", "kind": "rollout"}, "unknown label"),
        ({"label": "success"}, "only rollouts are labeled"),
        ({"label": "success", "kind": "demo"}, "only rollouts are labeled"),
    ],
)
def test_bad_values_refuse_and_write_nothing(lab_bags: Path, kw, message) -> None:
    bags = sorted(p for p in lab_bags.iterdir() if p.is_dir())
    before = [(b / "metadata.yaml").read_bytes() for b in bags]
    with pytest.raises(ValueError, match=message):
        tag(bags, **kw)
    assert [(b / "metadata.yaml").read_bytes() for b in bags] == before


def test_one_bad_path_refuses_the_whole_call(lab_bags: Path, tmp_path: Path, capsys) -> None:
    good = lab_bags / "episode_000"
    before = (good / "metadata.yaml").read_bytes()
    empty = tmp_path / "not_a_bag"
    empty.mkdir()
    bad_id = tmp_path / "bad id"
    bad_id.mkdir()
    (bad_id / "metadata.yaml").write_text((good / "metadata.yaml").read_text())
    garbled = tmp_path / "garbled"
    garbled.mkdir()
    (garbled / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    for other, message in ((empty, "no metadata.yaml"), (tmp_path / "absent", "not a bag"),
                           (bad_id, "invalid episode id 'bad id'"),
                           (garbled, "unreadable bag metadata")):
        assert cli(["tag", str(good), str(other), "--task", "t"]) == 1
        out = capsys.readouterr().out
        assert message in out and "nothing was written" in out
    assert (good / "metadata.yaml").read_bytes() == before


def test_demo_with_a_label_and_unknown_stored_kind_are_refused(lab_bags: Path) -> None:
    bag = lab_bags / "episode_001"
    tag([bag], kind="rollout", label="success")
    with pytest.raises(ValueError, match="carries label 'success'"):
        tag([bag], kind="demo")
    custom = tag_facts({F.KEY_KIND: "teleop"}, "x", kind="rollout")
    assert custom[F.KEY_KIND] == "rollout"
    with pytest.raises(ValueError, match="kind 'teleop'; set one"):
        tag_facts({F.KEY_KIND: "teleop"}, "x", task="t")


def test_rewrite_is_atomic_and_leaves_no_temporary_file(lab_bags: Path, monkeypatch) -> None:
    """A failure while writing the new metadata.yaml leaves the old one whole."""
    import os

    bag = lab_bags / "episode_002"
    before = (bag / "metadata.yaml").read_bytes()

    def broken_fsync(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="No space"):
        tag([bag], task="t")
    monkeypatch.undo()
    assert (bag / "metadata.yaml").read_bytes() == before
    assert sorted(p.name for p in bag.iterdir()) == sorted(
        ["metadata.yaml", *(p.name for p in bag.glob("*.mcap"))])
    tag([bag], task="t")
    assert _custom(bag)[F.KEY_TASK] == "t"
    assert not list(bag.glob(".*.tmp"))


def test_record_time_custom_data_reads_like_tagged(tmp_path: Path) -> None:
    """`ros2 bag record --custom-data athena.kind=rollout ...` writes the same keys."""
    bag = tmp_path / "rec"
    bag.mkdir()
    src = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(src), str(bag), "1"], check=True, timeout=60)
    meta_path = bag / "episode_000" / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    meta["rosbag2_bagfile_information"]["custom_data"] = {
        "athena.kind": "rollout", "athena.task": "transfer_cube"}
    meta_path.write_text(yaml.safe_dump(meta))
    assert set_label(bag / "episode_000", True, source="operator")
    (episode,), bad = load_episodes(bag, mapping=load_mapping("interbotix_aloha"))
    assert not bad and (episode.kind, episode.task, episode.label) == (
        "rollout", "transfer_cube", "success")
