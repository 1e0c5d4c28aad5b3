"""`athena-ros export` of a curation inside demonstrations (segment and weights results, made
by hand): each kept stretch becomes a new episode that reads back as the same frames as the
source's slice (rosbag2: a time-ranged copy that passes the bag checks; LeRobot: re-indexed
episodes that pass the LeRobot validator), a stretch shorter than the chunk is dropped with a
note, and the weights go in a column and a plain file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from athena_ros.cli import main as cli
from athena_ros.curation import trim
from athena_ros.curation.job import CurationOutcome, DemoResult
from athena_ros.curation.stretches import DemoFrames, Stretch
from athena_ros.episodes import EpisodeWriter
from athena_ros.episodes.inspect import inspect_path
from athena_ros.episodes.mapping import ATHENA, load_mapping
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.reader import list_episodes, load_episodes
from athena_ros.episodes.source import reading_of
from athena_ros.episodes.topics import (
    ACTION,
    IMAGE_TYPE,
    JOINT_NAMES,
    JOINT_STATE_TYPE,
    LEFT_JOINT_NAMES,
    LEFT_JOINT_STATES,
    RIGHT_JOINT_NAMES,
    RIGHT_JOINT_STATES,
    camera_topic,
    sensor_data_qos,
)
from athena_ros.episodes.writer import image_cdr, joint_state_cdr
from athena_ros.policy.data import TrainingSet
from tests import lerobot_rules
from tests.bad_datasets import tree_digest
from tests.lerobot_datasets import CAMERAS, HW, make_episodes

LENGTH, MIN = 40, 8  # frames per demo; --min-frames (the chunk H of the policy)
SPEC = ObservationSpec(object_pose=False, cameras=CAMERAS, image_size=HW)
T0, STEP, EARLY = 1_000_000_000, 20_000_000, 7_000_000


def write_bag(root: Path, ep, name: str) -> None:
    """A bag whose joint states and camera frames arrive 7 ms before each /action: a
    stretch's first sample pairs with messages from before its time range."""
    with EpisodeWriter(root, "ds", name, kind=ep.kind, task=ep.task) as w:
        for t in range(LENGTH):
            when = T0 + t * STEP
            for cam in CAMERAS:
                w.write_raw(camera_topic(cam), IMAGE_TYPE,
                            image_cdr(ep.frames[cam][t], when - EARLY, cam), when - EARLY,
                            qos=[sensor_data_qos()])
            for topic, names, cols in ((LEFT_JOINT_STATES, LEFT_JOINT_NAMES, slice(0, 7)),
                                       (RIGHT_JOINT_STATES, RIGHT_JOINT_NAMES, slice(7, 14))):
                w.write_raw(topic, JOINT_STATE_TYPE,
                            joint_state_cdr(names, ep.state[t, cols].astype(float), when - EARLY),
                            when - EARLY)
            w.write_raw(ACTION, JOINT_STATE_TYPE,
                        joint_state_cdr(JOINT_NAMES, ep.action[t].astype(float), when), when)


def cuts(source, *spans: tuple[int, int, bool]) -> list[Stretch]:
    ts = source.timestamps_ns
    return [Stretch(a, b, k, 0.5, int(ts[a]), int(ts[b - 1])) for a, b, k in spans]


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("stretches")
    episodes = make_episodes(demos=2, rollouts=0, length=LENGTH)  # 4 demos, 2 tasks
    for e in episodes:
        write_bag(root / "bags", e, f"episode_{e.index:06d}")
    bags = root / "bags" / "ds"
    source, bad = load_episodes(bags, spec=SPEC)
    assert bad == [] and [e.length for e in source] == [LENGTH] * 4
    return {"root": root, "bags": bags, "source": {e.episode_id: e for e in source},
            "digest": tree_digest(bags)}


def write_result(ds: dict, name: str, granularity: str, frames: list[DemoFrames],
                 kept: dict[str, bool]) -> Path:
    demos = [DemoResult(eid, ds["source"][eid].task, 0.0, k) for eid, k in kept.items()]
    outcome = CurationOutcome(
        dataset="ds", method="hand", ratio=0.3, checkpoint_id="", demos=demos, tasks={},
        rollouts_used=0, source=str(ds["bags"].resolve()),
        source_reading=reading_of(ds["bags"], ATHENA, ATHENA.name).to_dict(),
        granularity=granularity, frames=[f.to_dict() for f in frames])
    path = ds["root"] / f"{name}.json"
    path.write_text(json.dumps(outcome.to_dict()))
    return path


@pytest.fixture(scope="module")
def segment(ds) -> Path:
    """episode 0: kept 0..12 and 26..40, 20..25 kept but shorter than the chunk; episode 1
    kept whole (not curated frame by frame); episode 2 removed as a whole; episode 3 not kept."""
    s = ds["source"]
    frames = [
        DemoFrames("episode_000000", LENGTH, cuts(s["episode_000000"], (0, 12, True),
                                                  (12, 20, False), (20, 25, True),
                                                  (25, 26, False), (26, 40, True))),
        DemoFrames("episode_000002", LENGTH, cuts(s["episode_000002"], (0, 40, False))),
    ]
    return write_result(ds, "segment", "segment", frames, {
        "episode_000000": True, "episode_000001": True, "episode_000002": True,
        "episode_000003": False})


def export(result: Path, to: Path, fmt: str, capsys) -> dict:
    capsys.readouterr()
    assert cli(["export", str(result), "--to", str(to), "--format", fmt,
                "--min-frames", str(MIN)]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def same_frames(read, source, a: int, b: int) -> None:
    np.testing.assert_array_equal(read.actions, source.actions[a:b])
    np.testing.assert_array_equal(read.qpos, source.qpos[a:b])
    np.testing.assert_array_equal(read.timestamps_ns, source.timestamps_ns[a:b])


def test_rosbag2_export_of_a_segment_result_is_time_ranged_copies(ds, segment, capsys) -> None:
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    to = ds["root"] / "bags_segment"
    summary = export(segment, to, "rosbag2", capsys)
    assert summary["stretches_cut"] == 2 and summary["episodes"] == 3
    assert len(summary["dropped"]) == 1 and "kept stretch 1 (frames 20..25)" in \
        summary["dropped"][0] and "fewer than the policy's chunk of 8" in summary["dropped"][0]
    infos = list_episodes(to, verify=True)  # every episode fully read: the bag check
    assert [(i.episode_id, i.ok) for i in infos] == [
        ("episode_000000_s0", True), ("episode_000000_s2", True), ("episode_000001", True)]
    read, bad = load_episodes(to, spec=SPEC)
    assert bad == []
    got = {e.episode_id: e for e in read}
    src = ds["source"]["episode_000000"]
    for eid, (a, b) in (("episode_000000_s0", (0, 12)), ("episode_000000_s2", (26, 40))):
        e = got[eid]
        same_frames(e, src, a, b)  # the same samples, paired with the same joint states
        for cam in CAMERAS:  # and the same camera frames (copied bytes)
            np.testing.assert_array_equal(e.images[cam], src.images[cam][a:b])
        assert e.length >= MIN and e.sync_gaps == {c: 0 for c in CAMERAS}
        assert e.custom_data["athena.source_episode_id"] == "episode_000000"
        assert e.custom_data["athena.length"] == str(b - a)
        rng = json.loads(e.custom_data["athena.source_range"])
        assert rng["frames"] == [a, b] and rng["time_ns"] == [int(src.timestamps_ns[a]),
                                                               int(src.timestamps_ns[b - 1])]
        report = inspect_path(to / eid)  # `athena-ros inspect`: fits our mapping, no gaps
        assert any(m["fits"] for m in report["mappings"]) and len(report["sync_gaps"]) == 4
        assert all(g["before_first"] == g["after_last"] == g["late"] == 0
                   and g["max_age_ms"] == 7.0 for g in report["sync_gaps"])
        with Reader(to / eid) as bag:  # rosbags and the mcap library read it too
            assert bag.message_count > 0
        with open(next((to / eid).glob("*.mcap")), "rb") as fh:
            assert sum(1 for _ in make_reader(fh).iter_messages(topics=[ACTION])) == b - a
    whole = ds["bags"] / "episode_000001"
    for f in whole.iterdir():  # the demo kept whole is the source's bag, hard-linked
        assert (to / "episode_000001" / f.name).stat().st_ino == f.stat().st_ino
    # training on the export gives the samples of training on the kept stretches in place
    sel = trim.selection(json.loads(segment.read_text()), MIN)
    sources, _ = load_episodes(ds["bags"], sel.demos)
    in_place = TrainingSet.from_episodes(sources, MIN, SPEC.__class__(object_pose=False),
                                         trim.kept_frames(sel, sources))
    exported = TrainingSet.from_episodes(load_episodes(to)[0], MIN,
                                         SPEC.__class__(object_pose=False))
    assert len(in_place) == 12 + 14 + LENGTH
    assert (in_place.obs == exported.obs).all() and (in_place.actions == exported.actions).all()
    assert tree_digest(ds["bags"]) == ds["digest"]


def test_lerobot_export_of_a_segment_result_reindexes_the_stretches(ds, segment,
                                                                    capsys) -> None:
    to = ds["root"] / "lerobot_segment"
    summary = export(segment, to, "lerobot", capsys)
    assert summary["episodes"] == 3 and len(summary["dropped"]) == 1
    assert lerobot_rules.violations(to) == []
    rows = pq.read_table(to / "data/chunk-000/file-000.parquet").to_pydict()
    episodes = pq.read_table(to / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["length"] == [12, 14, LENGTH]
    assert "sample_weight" not in rows  # a segment result has no weights
    for i, n in enumerate(episodes["length"]):  # frames re-indexed from 0 in each
        lo = episodes["dataset_from_index"][i]
        assert rows["frame_index"][lo:lo + n] == list(range(n))
        assert rows["timestamp"][lo] == 0.0
    read, bad = load_episodes(to, mapping=load_mapping("lerobot_aloha"))
    assert bad == [] and [e.episode_id for e in read] == [
        "episode_000000_s0", "episode_000000_s2", "episode_000001"]
    src = ds["source"]
    for e, (sid, a, b) in zip(read, [("episode_000000", 0, 12), ("episode_000000", 26, 40),
                                     ("episode_000001", 0, LENGTH)], strict=True):
        np.testing.assert_array_equal(e.actions, src[sid].actions[a:b])
        np.testing.assert_array_equal(e.qpos, src[sid].qpos[a:b])
    sidecar = json.loads((to.parent / f"{to.name}.athena.json").read_text())
    assert sidecar["episode_000001"]["athena.source_episode_id"] == "episode_000000"
    assert json.loads(sidecar["episode_000001"]["athena.source_range"])["frames"] == [26, 40]


def test_list_export_gives_the_ranges(ds, segment, capsys) -> None:
    to = ds["root"] / "list_segment"
    summary = export(segment, to, "list", capsys)
    assert summary["ranges"] == 3
    data = json.loads((to / "episodes.json").read_text())
    assert data["episode_ids"] == ["episode_000000", "episode_000001"]
    ts = ds["source"]["episode_000000"].timestamps_ns
    assert data["ranges"][1] == {"episode_id": "episode_000000_s2",
                                 "source_episode_id": "episode_000000", "frames": [26, 40],
                                 "time_ns": [int(ts[26]), int(ts[39])]}
    assert data["ranges"][2]["frames"] is None  # kept whole
    lines = (to / "ranges.csv").read_text().splitlines()
    assert lines[0] == "episode_id,source_episode_id,start,stop,start_ns,end_ns"
    assert lines[1] == f"episode_000000_s0,episode_000000,0,12,{ts[0]},{ts[11]}"


def test_a_weights_result_exports_a_weight_column_and_a_plain_file(ds, capsys) -> None:
    s = ds["source"]
    w0 = np.round(np.linspace(0.0, 1.0, LENGTH), 6)
    w2 = np.round(np.linspace(1.0, 0.5, LENGTH), 6)
    frames = [DemoFrames("episode_000000", LENGTH, cuts(s["episode_000000"], (0, 40, True)),
                         list(w0)),
              DemoFrames("episode_000002", LENGTH, cuts(s["episode_000002"], (0, 10, False),
                                                        (10, 40, True)), list(w2))]
    result = write_result(ds, "weights", "weights", frames, {
        "episode_000000": True, "episode_000001": True, "episode_000002": True,
        "episode_000003": False})
    to = ds["root"] / "lerobot_weights"
    summary = export(result, to, "lerobot", capsys)
    assert summary["weights"] == ["sample_weights.csv", "sample_weights.parquet"]
    assert lerobot_rules.violations(to) == []  # sample_weight is a feature with its stats
    info = json.loads((to / "meta/info.json").read_text())
    assert info["features"]["sample_weight"]["dtype"] == "float32"
    rows = pq.read_table(to / "data/chunk-000/file-000.parquet").to_pydict()
    expected = np.r_[w0, np.ones(LENGTH), w2[10:]]  # ep 0, ep 1 (whole, 1), ep 2's stretch
    np.testing.assert_allclose(rows["sample_weight"], expected, rtol=1e-6)
    plain = pq.read_table(to / "sample_weights.parquet").to_pydict()
    assert plain["episode"] == rows["episode_index"] and plain["frame"] == rows["frame_index"]
    np.testing.assert_allclose(plain["weight"], expected)
    csv = (to / "sample_weights.csv").read_text().splitlines()
    assert csv[0].replace('"', "") == "episode,frame,weight" and len(csv) == len(expected) + 1
    read, bad = load_episodes(to, mapping=load_mapping("lerobot_aloha"))
    assert bad == [] and [e.length for e in read] == [LENGTH, LENGTH, 30]
    # rosbag2: weighted demos kept whole stay the source's bags; the weights file beside them
    bags = ds["root"] / "bags_weights"
    summary = export(result, bags, "rosbag2", capsys)
    assert [i.episode_id for i in list_episodes(bags) if i.ok] == [
        "episode_000000", "episode_000001", "episode_000002_s0"]
    table = pq.read_table(bags / "sample_weights.parquet").to_pydict()
    assert table["episode"][:LENGTH] == ["episode_000000"] * LENGTH
    np.testing.assert_allclose(table["weight"], expected)
    assert tree_digest(ds["bags"]) == ds["digest"]
