"""LeRobot datasets (v2.1 and v3.0, written here with pyarrow and PyAV) as input: read as the
same episodes as their bags, curated and trained to the same results, inspected; bad inputs
give a named skip or a clear refusal and nothing in the dataset is modified."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from athena_ros.cli import main as cli
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.reader import load_episodes
from athena_ros.episodes.readers.lerobot.read import task_name
from tests import lerobot_datasets as LD
from tests.bad_datasets import tree_digest
from tests.lerobot_datasets import CAMERAS, make_episodes, write_bags, write_mp4

INFLUENCE = {"projection": {"k_in": 6, "k_out": 6}, "hessian": {"rank": 16, "oversampling": 4},
             "featurize": {"num_draws": 2, "batch_size": 32}}
TRAIN = ["--preset", "tiny", "--steps", "20", "--batch-size", "16", "--horizon", "8",
         "--execute", "4", "--no-progress"]
SPEC = ObservationSpec(object_pose=False, cameras=CAMERAS, image_size=(8, 12))
LAYOUTS = ("v21", "v30")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("lerobot")
    episodes = make_episodes()
    out = {"root": root, "episodes": episodes, "bags": write_bags(root / "bags", "ds", episodes)}
    for name, write in (("v21", LD.write_v21), ("v30", LD.write_v30)):
        ds = write(root / name / "ds", episodes)
        before = tree_digest(ds)
        for e in (e for e in episodes if e.kind == "rollout"):
            assert cli(["tag", str(ds / f"episode_{e.index:06d}"), "--kind", "rollout",
                        "--label", e.label]) == 0
        assert tree_digest(ds) == before  # the facts went to the sidecar beside it
        out[name] = ds
    config = root / "influence.yaml"
    config.write_text(yaml.safe_dump(INFLUENCE))
    out["config"] = config
    out["ckpt"] = root / "ckpt_bags"
    assert cli(["train", "--bags", str(out["bags"]), "--obs", "proprio", "--out",
                str(out["ckpt"]), *TRAIN]) == 0
    return out


@pytest.mark.parametrize("layout", LAYOUTS)
def test_reads_the_same_episodes_as_the_bags(data, layout: str) -> None:
    bags, _ = load_episodes(data["bags"], spec=SPEC)
    read, bad = load_episodes(data[layout], mapping=load_mapping("lerobot_aloha"), spec=SPEC)
    assert bad == [] and len(read) == len(bags) == 10
    sidecar = json.loads((data[layout].parent / "ds.athena.json").read_text())
    assert sidecar["episode_000006"]["athena.label"] == "success"
    for b, e in zip(bags, read, strict=True):
        assert (e.episode_id, e.task, e.kind, e.label) == (b.episode_id, b.task, b.kind, b.label)
        np.testing.assert_array_equal(e.qpos, b.qpos)
        np.testing.assert_array_equal(e.actions, b.actions)
        np.testing.assert_array_equal(e.timestamps_ns, b.timestamps_ns)
        assert e.sync_gaps == {c: 0 for c in CAMERAS}
        for cam in CAMERAS:  # h264 of flat colours: within a few levels of the bag's frames
            diff = np.abs(e.images[cam].astype(int) - b.images[cam].astype(int))
            assert diff.mean() < 3 and diff.max() < 40


def test_image_columns_read_as_camera_frames(data, tmp_path: Path) -> None:
    ds = LD.write_v21(tmp_path / "ds", data["episodes"][:3], images="image")
    ids = ["episode_000000", "episode_000001", "episode_000002"]
    bags, _ = load_episodes(data["bags"], ids, spec=SPEC)
    read, bad = load_episodes(ds, mapping=load_mapping("lerobot_aloha"), spec=SPEC)
    assert bad == [] and [e.episode_id for e in read] == ids
    for b, e in zip(bags, read, strict=True):  # PNG is lossless: the same pixels
        for cam in CAMERAS:
            np.testing.assert_array_equal(e.images[cam], b.images[cam])


def scores(path: Path) -> dict[str, float]:
    return {d["episode_id"]: d["score"] for d in json.loads(path.read_text())["demos"]}


def test_curate_and_train_give_the_bags_results(data, tmp_path: Path) -> None:
    common = ["--checkpoint", str(data["ckpt"]), "--config", str(data["config"]),
              "--method", "athena", "--ratio", "0.34"]
    assert cli(["curate", "--bags", str(data["bags"]), *common,
                "--out", str(tmp_path / "bags" / "r.json")]) == 0
    expected = scores(tmp_path / "bags" / "r.json")
    assert len(expected) == 6
    for layout in LAYOUTS:
        out = tmp_path / layout / "r.json"
        assert cli(["curate", "--bags", str(data[layout]), "--mapping", "lerobot_aloha",
                    *common, "--out", str(out)]) == 0
        got = scores(out)
        assert got.keys() == expected.keys()
        for eid, s in expected.items():
            assert got[eid] == pytest.approx(s, rel=1e-6, abs=1e-9)
        result = json.loads(out.read_text())
        assert result["rollouts_used"] == 4
        assert set(result["demos"][0]["components"]) == {"local", "cross", "u_local", "u_cross"}
        assert (out.parent / "index.html").is_file()
    ckpt = tmp_path / "ckpt_v30"
    assert cli(["train", "--bags", str(data["v30"]), "--mapping", "lerobot_aloha", "--out",
                str(ckpt), *TRAIN]) == 0
    a = torch.load(data["ckpt"] / "weights.pt", weights_only=True)
    b = torch.load(ckpt / "weights.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_inspect_a_lerobot_dataset(data, layout: str, capsys) -> None:
    capsys.readouterr()
    assert cli(["inspect", str(data[layout]), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["format"] == "lerobot"
    assert report["facts"]["codebase_version"] == {"v21": "v2.1", "v30": "v3.0"}[layout]
    fits = {f["mapping"]: f for f in report["mappings"]}
    assert fits["lerobot_aloha"]["fits"] and not fits["athena"]["fits"]
    assert len(fits["lerobot_aloha"]["cameras"]) == 2
    assert [e["kind"] for e in report["episodes"]].count("rollout") == 4
    streams = {s["name"]: s for s in report["streams"]}
    assert streams["action"]["count"] == 300 and streams["action"]["rate_hz"] == 50
    assert all(g["late"] == 0 and g["before_first"] == 0 for g in report["sync_gaps"])


def copy(data, layout: str, tmp_path: Path) -> Path:
    ds = tmp_path / layout / "ds"
    shutil.copytree(data[layout], ds)
    return ds


def test_bad_inputs_are_named_skips_or_refusals(data, tmp_path: Path, capsys) -> None:
    mapping = load_mapping("lerobot_aloha")
    v21 = copy(data, "v21", tmp_path)
    part = v21 / "data/chunk-000/episode_000001.parquet"
    pq.write_table(pq.read_table(part).drop_columns(["action"]), part)
    write_mp4(v21 / "videos/chunk-000/observation.images.cam_high/episode_000002.mp4",
              data["episodes"][2].frames["cam_high"][:20])
    v30 = copy(data, "v30", tmp_path)
    meta = v30 / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(meta).to_pydict()
    table["dataset_to_index"][5] += 7  # the last episode of data file-000, past its end
    import pyarrow as pa

    pq.write_table(pa.table(table), meta)
    unknown = copy(data, "v21", tmp_path / "unknown")
    info = json.loads((unknown / "meta/info.json").read_text())
    (unknown / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v9.9"}))
    digests = {p: tree_digest(p) for p in (v21, v30, unknown)}

    read, bad = load_episodes(v21, mapping=mapping, spec=SPEC)
    reasons = {b.episode_id: b.error for b in bad}
    assert len(read) == 8 and set(reasons) == {"episode_000001", "episode_000002"}
    assert "missing column(s) action" in reasons["episode_000001"]
    assert "episode_000001.parquet" in reasons["episode_000001"]
    assert "has 20 frames for episode 2's 30 samples" in reasons["episode_000002"]
    read, bad = load_episodes(v30, mapping=mapping)
    assert len(read) == 9 and [b.episode_id for b in bad] == ["episode_000005"]
    assert "point past the file's rows [0, 180)" in bad[0].error
    capsys.readouterr()
    assert cli(["curate", "--bags", str(unknown), "--mapping", "lerobot_aloha", "--method",
                "tss", "--out", str(tmp_path / "u.json")]) == 1
    assert "unknown LeRobot codebase_version 'v9.9'" in capsys.readouterr().out
    assert cli(["curate", "--bags", str(v21), "--method", "tss", "--out",
                str(tmp_path / "a.json")]) == 0  # no --mapping: the installed one that fits
    reading = json.loads((tmp_path / "a.json").read_text())["source_reading"]
    assert reading["mapping"] == "lerobot_aloha" and reading["format"] == "lerobot"
    assert "episode_000001.parquet: missing column(s) action" in capsys.readouterr().out
    for ds in (v21, v30):  # inspect reports on broken datasets too
        assert cli(["inspect", str(ds)]) == 0
    (v21.parent / "ds.athena.json").write_text(json.dumps(
        {"episode_000003": {"athena.episode_id": "../escape"}}))
    read, bad = load_episodes(v21, mapping=mapping)
    assert "episode_000003" in {b.episode_id for b in bad}
    assert any("invalid episode id '../escape'" in b.error for b in bad)
    assert {p: tree_digest(p) for p in digests} == digests


def test_task_texts_become_names() -> None:
    assert task_name("lift_left") == "lift_left"
    assert task_name("Pick up the cube, then hand it over.") == "pick_up_the_cube_then_hand_it_over"
    assert task_name("../..") == "task"
