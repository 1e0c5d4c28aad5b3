"""Topic mappings are installed with the package and found by name or path
from any directory; a mapping that names an absent joint or topic skips the episode, naming it."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from athena_ros.cli import main as cli
from athena_ros.episodes.mapping import ATHENA, load_mapping, mapping_dirs, mapping_file
from athena_ros.episodes.reader import load_episodes

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / "config" / "mappings" / "interbotix_aloha.yaml"
INSTALLED = Path(sys.prefix) / "share" / "athena_ros" / "config" / "mappings"


@pytest.fixture(scope="module")
def lab_bags(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lab") / "lab_day1"
    root.mkdir()
    script = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(script), str(root), "4"], check=True, timeout=120)
    return root


def test_every_mapping_is_installed_beside_the_package() -> None:
    """`make setup` installs athena_ros with pip: the data files land in the prefix."""
    sources = sorted(p.name for p in (REPO / "config" / "mappings").glob("*.yaml"))
    assert sources and sorted(p.name for p in INSTALLED.glob("*.yaml")) == sources
    assert (INSTALLED / "interbotix_aloha.yaml").read_text() == SOURCE.read_text()


def test_installed_copy_found_by_name_from_another_directory(tmp_path: Path) -> None:
    """In a fresh interpreter in an empty directory the installed athena_ros is imported
    (not this checkout), so the name can only resolve through the installed share dir."""
    code = (
        "import athena_ros, json; from athena_ros.episodes.mapping import mapping_file, "
        "load_mapping; m = load_mapping('interbotix_aloha'); print(json.dumps([athena_ros.__file__,"
        " str(mapping_file('interbotix_aloha')), m.name, list(m.topics)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, check=True, timeout=60, env={"PATH": "/usr/bin:/bin"})
    module, found, name, topics = json.loads(out.stdout)
    assert not Path(module).is_relative_to(REPO / "athena_ros"), "the checkout was imported"
    assert Path(found).parent in {INSTALLED, *(Path(d) for d in mapping_dirs())}
    assert Path(found).is_relative_to(sys.prefix)
    assert name == "interbotix_aloha" and "/leader_left/joint_states" in topics


def test_name_path_and_default_resolve_to_the_same_mapping(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    by_name = load_mapping("interbotix_aloha")
    assert load_mapping("interbotix_aloha.yaml") == by_name
    assert load_mapping(SOURCE) == by_name == load_mapping(str(SOURCE))
    assert load_mapping(None) is ATHENA and load_mapping("athena") is ATHENA
    own = tmp_path / "interbotix_aloha.yaml"  # a file in the cwd wins over the installed one
    own.write_text(SOURCE.read_text().replace("name: interbotix_aloha", "name: mine"))
    assert load_mapping("interbotix_aloha.yaml").name == "mine"
    assert mapping_file("interbotix_aloha") != own  # a bare name is never a cwd file


@pytest.mark.parametrize("spec", ["no_such_robot", "../config/mappings/interbotix_aloha",
                                  "sub/interbotix_aloha.yaml", ".."])
def test_unknown_names_and_missing_paths_are_refused(spec: str, tmp_path: Path,
                                                     monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"no such file.*known: athena, .*interbotix_aloha"):
        load_mapping(spec)


def test_curate_by_mapping_name_from_a_temp_cwd(lab_bags: Path, tmp_path: Path,
                                                monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "r.json"
    assert cli(["curate", "--bags", str(lab_bags), "--mapping", "interbotix_aloha", "--task",
                "transfer_cube", "--method", "tss", "--ratio", "0.5", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["tasks"] == {"transfer_cube": {"total": 4, "kept": 2}}
    assert cli(["curate", "--bags", str(lab_bags), "--mapping", "interbotix", "--task", "t",
                "--method", "tss"]) == 1
    assert "known: athena, interbotix_aloha" in capsys.readouterr().out


def _variant(tmp_path: Path, edit) -> Path:
    data = yaml.safe_load(SOURCE.read_text())
    edit(data)
    path = tmp_path / "variant.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_absent_joint_or_topic_skips_the_episode_naming_it(lab_bags: Path,
                                                           tmp_path: Path) -> None:
    def joint(d):
        d["state"][1]["joints"][2] = "elbow_extra"

    def topic(d):
        d["action"][0]["topic"] = "/leader_left/joint_states_relaxed"

    for edit, named in ((joint, "lacks joint 'elbow_extra'"),
                        (topic, "missing topic(s) /leader_left/joint_states_relaxed")):
        episodes, bad = load_episodes(lab_bags, mapping=load_mapping(_variant(tmp_path, edit)),
                                      task="t")
        assert not episodes and len(bad) == 4
        assert all(named in b.error for b in bad), [b.error for b in bad]


def drop_topic(src: Path, dst: Path, topic: str) -> None:
    """Copy bag ``src`` to ``dst`` without ``topic`` (a recording where that stream was off)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(src) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=store)
                 for c in reader.connections if c.topic != topic}
        for conn, ts, raw in reader.messages():
            if conn.id in conns:
                w.write(conns[conn.id], ts, raw)


def test_curate_skips_and_lists_episodes_without_a_mapped_topic(lab_bags: Path,
                                                                tmp_path: Path) -> None:
    import shutil

    bags = tmp_path / "mixed"
    bags.mkdir()
    for k, src in enumerate(sorted(p for p in lab_bags.iterdir() if p.is_dir())):
        if k % 2:
            drop_topic(src, bags / src.name, "/follower_right/joint_states")
        else:
            shutil.copytree(src, bags / src.name)
    out = tmp_path / "r.json"
    assert cli(["curate", "--bags", str(bags), "--mapping", "interbotix_aloha", "--task", "t",
                "--method", "tss", "--ratio", "0.5", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert sorted(d["episode_id"] for d in result["demos"]) == ["episode_000", "episode_002"]
    assert len(result["skipped"]) == 2
    for name, reason in zip(("episode_001", "episode_003"), sorted(result["skipped"]),
                            strict=True):
        assert name in reason and "/follower_right/joint_states" in reason


def test_readme_names_the_mapping_topics() -> None:
    readme = (REPO / "README.md").read_text()
    mapping = load_mapping(SOURCE)
    for topic in (*mapping.topics, *mapping.cameras):
        assert topic in readme or re.sub(r"_(left|right)/", "_{left,right}/", topic) in readme, (
            f"README does not name {topic}"
        )
