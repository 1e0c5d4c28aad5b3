"""`athena-ros export`: the kept episodes as hard-linked bags (read by our reader and by the
mcap and rosbags libraries), as a LeRobot v3.0 dataset (checked with pyarrow alone, read back
and curated to the same scores) or as a list; the source is never modified."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from athena_ros.cli import main as cli
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.reader import list_episodes, load_episodes
from tests import lerobot_rules
from tests.bad_datasets import tree_digest
from tests.test_lerobot import SPEC, data  # noqa: F401 (the datasets and the checkpoint)


@pytest.fixture(scope="module")
def curated(data, tmp_path_factory) -> dict:  # noqa: F811
    out = tmp_path_factory.mktemp("export")
    result = out / "result.json"
    assert cli(["curate", "--bags", str(data["bags"]), "--checkpoint", str(data["ckpt"]),
                "--config", str(data["config"]), "--method", "athena", "--ratio", "0.34",
                "--out", str(result)]) == 0
    return {**data, "out": out, "result": result, "digest": tree_digest(data["bags"]),
            "kept": json.loads(result.read_text())}


def scores(result: Path) -> dict[str, float]:
    return {d["episode_id"]: d["score"] for d in json.loads(result.read_text())["demos"]}


def curate_again(curated, bags: Path, out: Path, *extra: str) -> dict[str, float]:
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(curated["ckpt"]),
                "--config", str(curated["config"]), "--method", "athena", "--ratio", "0.34",
                "--out", str(out), *extra]) == 0
    return scores(out)


def test_rosbag2_export_is_hard_linked_and_read_by_three_readers(curated) -> None:
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    to = curated["out"] / "bags_kept"
    assert cli(["export", str(curated["result"]), "--to", str(to), "--format", "rosbag2",
                "--rollouts"]) == 0
    kept = [d["episode_id"] for d in curated["kept"]["demos"] if d["kept"]]
    rollouts = [r["episode_id"] for r in curated["kept"]["rollouts"]]
    assert len(kept) == 4 and len(rollouts) == 4
    assert sorted(p.name for p in to.iterdir() if p.name != ".athena_export.json") == sorted(
        kept + rollouts)
    assert [i.episode_id for i in list_episodes(to) if i.ok] == sorted(kept + rollouts)
    for eid in kept:
        src, dst = curated["bags"] / eid, to / eid
        for f in src.iterdir():
            assert (dst / f.name).stat().st_ino == f.stat().st_ino  # a hard link
        with Reader(dst) as bag:
            assert bag.message_count > 0 and "/action" in {c.topic for c in bag.connections}
        with open(next(dst.glob("*.mcap")), "rb") as fh:
            n = sum(1 for _ in make_reader(fh).iter_messages(topics=["/action"]))
        assert n == 30
    assert tree_digest(curated["bags"]) == curated["digest"]


def check_lerobot_with_pyarrow_alone(root: Path, n: int) -> None:
    """The v3.0 layout's invariants, read with pyarrow and json only."""
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == n
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    rows = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pydict()
    assert episodes["episode_index"] == list(range(n))
    assert info["total_frames"] == len(rows["index"]) == sum(episodes["length"])
    assert rows["index"] == list(range(len(rows["index"])))
    for i in range(n):  # contiguous rows and video ranges, one task each
        lo, hi = episodes["dataset_from_index"][i], episodes["dataset_to_index"][i]
        assert hi - lo == episodes["length"][i]
        assert lo == (episodes["dataset_to_index"][i - 1] if i else 0)
        assert set(rows["episode_index"][lo:hi]) == {i}
        assert rows["frame_index"][lo:hi] == list(range(hi - lo))
        assert tasks["task"][rows["task_index"][lo]] == episodes["tasks"][i][0]
    assert set(info["features"]) >= {"observation.state", "action", "timestamp", "index"}
    assert all(len(v) == 14 for v in rows["action"])
    for key, feat in info["features"].items():
        if feat["dtype"] == "video":
            assert (root / "videos" / key / "chunk-000/file-000.mp4").stat().st_size > 0
            assert episodes[f"videos/{key}/to_timestamp"][-1] == pytest.approx(
                info["total_frames"] / info["fps"])


def test_lerobot_export_round_trips_to_the_same_scores(curated) -> None:
    to = curated["out"] / "lerobot_kept"
    assert cli(["export", str(curated["result"]), "--to", str(to), "--format", "lerobot",
                "--rollouts"]) == 0
    check_lerobot_with_pyarrow_alone(to, 8)
    assert lerobot_rules.violations(to) == []
    mapping = load_mapping("lerobot_aloha")
    read, bad = load_episodes(to, mapping=mapping)
    source, _ = load_episodes(curated["bags"], [e.episode_id for e in read])
    assert bad == [] and [e.episode_id for e in read] == [e.episode_id for e in source]
    for e, s in zip(read, source, strict=True):
        assert (e.kind, e.task, e.label) == (s.kind, s.task, s.label)
        np.testing.assert_array_equal(e.actions, s.actions)
        np.testing.assert_array_equal(e.qpos, s.qpos)
    assert (to / "videos/observation.images.cam_high/chunk-000/file-000.mp4").is_file()
    bags_kept = curated["out"] / "bags_for_scores"
    assert cli(["export", str(curated["result"]), "--to", str(bags_kept), "--format",
                "rosbag2", "--rollouts"]) == 0
    expected = curate_again(curated, bags_kept, curated["out"] / "a.json")
    got = curate_again(curated, to, curated["out"] / "b.json", "--mapping", "lerobot_aloha")
    assert got.keys() == expected.keys() and len(got) == 4
    for eid, s in expected.items():
        assert got[eid] == pytest.approx(s, rel=1e-6, abs=1e-9)
    assert tree_digest(curated["bags"]) == curated["digest"]


def test_lerobot_reads_the_task_text_not_its_row_number(curated, tmp_path: Path) -> None:
    """LeRobot reads a sample's task as meta.tasks.iloc[task_index].name: the export's text
    is that index; the earlier form (the text in a plain column) is refused by the rules."""
    import shutil

    import pandas as pd
    import pyarrow as pa

    to = tmp_path / "lerobot"
    assert cli(["export", str(curated["result"]), "--to", str(to), "--format", "lerobot"]) == 0
    tasks = pd.read_parquet(to / "meta/tasks.parquet")
    rows = pd.read_parquet(to / "data/chunk-000/file-000.parquet")
    texts = {tasks.iloc[int(i)].name for i in rows["task_index"]}
    kept_tasks = {d["task"] for d in curated["kept"]["demos"] if d["kept"]}
    assert texts == kept_tasks and all(isinstance(t, str) for t in texts)
    plain = tmp_path / "plain"
    shutil.copytree(to, plain)
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "task": list(tasks.index)}),
                   plain / "meta/tasks.parquet")
    found = lerobot_rules.violations(plain)
    assert found and all(v.startswith("tasks_index") for v in found), found


def test_list_export_and_refusals(curated, capsys) -> None:
    to = curated["out"] / "ids"
    assert cli(["export", str(curated["result"]), "--to", str(to), "--format", "list"]) == 0
    kept = [d["episode_id"] for d in curated["kept"]["demos"] if d["kept"]]
    assert (to / "episodes.txt").read_text().split() == kept
    assert json.loads((to / "episodes.json").read_text())["episode_ids"] == kept
    lerobot_result = curated["out"] / "lerobot_result.json"
    lerobot_result.write_text(json.dumps({**curated["kept"], "source": str(curated["v21"])}))
    assert cli(["export", str(lerobot_result), "--to", str(curated["out"] / "idx"),
                "--format", "list"]) == 0
    indices = json.loads((curated["out"] / "idx/episodes.json").read_text())["episode_indices"]
    assert indices == [int(k.rsplit("_", 1)[1]) for k in kept]
    capsys.readouterr()
    for target in (to, curated["bags"] / "inside"):  # not empty; inside the source
        assert cli(["export", str(curated["result"]), "--to", str(target)]) == 1
        assert "nothing was exported" in capsys.readouterr().out
    assert not (curated["bags"] / "inside").exists()
    # no export temporaries left (the report's .lock files are the report writer's flocks)
    assert not [p for p in curated["out"].iterdir()
                if p.name.startswith(".") and p.suffix != ".lock"]
    assert tree_digest(curated["bags"]) == curated["digest"]


def test_curate_exports_too_and_replaces_its_previous_export(curated, tmp_path: Path,
                                                              capsys) -> None:
    to = tmp_path / "for_the_trainer"
    for _ in range(2):  # the second curation replaces the first one's export
        assert curate_again(curated, curated["bags"], tmp_path / "r.json", "--export", "list",
                            "--export-to", str(to))
        kept = [d["episode_id"] for d in json.loads((tmp_path / "r.json").read_text())["demos"]
                if d["kept"]]
        assert (to / "episodes.txt").read_text().split() == kept
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("a user's file")
    capsys.readouterr()
    assert cli(["curate", "--bags", str(curated["bags"]), "--method", "tss", "--export",
                "rosbag2", "--export-to", str(tmp_path / "mine"),
                "--out", str(tmp_path / "t.json")]) == 1
    assert "is not an empty directory written by an export" in capsys.readouterr().out
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]
    assert tree_digest(curated["bags"]) == curated["digest"]


def test_a_lerobot_source_exports_as_bags(curated, tmp_path: Path) -> None:
    result = tmp_path / "r.json"
    assert cli(["curate", "--bags", str(curated["v30"]), "--mapping", "lerobot_aloha",
                "--method", "tss", "--ratio", "0.34", "--out", str(result)]) == 0
    digest = tree_digest(curated["v30"])
    to = tmp_path / "bags"
    assert cli(["export", str(result), "--to", str(to), "--format", "rosbag2",
                "--mapping", "lerobot_aloha"]) == 0
    read, bad = load_episodes(to, spec=SPEC)
    kept = [d["episode_id"] for d in json.loads(result.read_text())["demos"] if d["kept"]]
    source, _ = load_episodes(curated["v30"], kept, mapping=load_mapping("lerobot_aloha"),
                              spec=SPEC)
    assert bad == [] and [e.episode_id for e in read] == kept == [e.episode_id for e in source]
    for e, s in zip(read, source, strict=True):
        np.testing.assert_array_equal(e.actions, s.actions)
        np.testing.assert_array_equal(e.timestamps_ns, s.timestamps_ns)
        for cam in s.images:  # frames decoded once from the videos, then stored raw
            assert np.abs(e.images[cam].astype(int) - s.images[cam].astype(int)).max() <= 1
    assert tree_digest(curated["v30"]) == digest


def test_cameras_of_different_sizes_export_at_their_own_size(tmp_path: Path) -> None:
    """A wrist camera smaller than the top camera keeps its size (it was stretched to the
    largest camera's before): each camera is read at its recorded size."""
    from tests.lerobot_datasets import make_episodes, write_bags

    episodes = make_episodes(demos=2, rollouts=0, length=20)
    for e in episodes:
        e.frames["cam_left_wrist"] = e.frames["cam_left_wrist"][:, :12, :20]
    bags = write_bags(tmp_path / "bags", "ds", episodes)
    result = tmp_path / "r.json"
    assert cli(["curate", "--bags", str(bags), "--method", "random", "--ratio", "0",
                "--out", str(result)]) == 0
    to = tmp_path / "lerobot"
    assert cli(["export", str(result), "--to", str(to), "--format", "lerobot"]) == 0
    info = json.loads((to / "meta/info.json").read_text())
    shapes = {k: f["shape"][:2] for k, f in info["features"].items() if f["dtype"] == "video"}
    assert shapes == {"observation.images.cam_high": list(episodes[0].frames["cam_high"]
                                                          .shape[1:3]),
                      "observation.images.cam_left_wrist": [12, 20]}
    assert lerobot_rules.violations(to) == []
    read, _ = load_episodes(to, mapping=load_mapping("lerobot_aloha"),
                            spec=SPEC.__class__(object_pose=False, cameras=("cam_left_wrist",),
                                                image_size=(12, 20)))
    by_id = {f"episode_{s.index:06d}": s for s in episodes}
    assert sorted(e.episode_id for e in read) == sorted(by_id)
    for e in read:  # h264 of the source frames at their own size
        diff = np.abs(e.images["cam_left_wrist"].astype(int)
                      - by_id[e.episode_id].frames["cam_left_wrist"].astype(int))
        assert diff.mean() < 8, (e.episode_id, diff.mean())  # crf 18 on 12 x 20 frames
