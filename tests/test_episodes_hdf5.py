"""ALOHA/ACT HDF5 episodes read through the episode interface; bad files
skipped with reasons; facts and labels in a sidecar written by `athena-ros tag`."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from athena_ros.cli import main as cli
from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.reader import list_episodes, load_episodes, read_episode
from athena_ros.episodes.readers.aloha_hdf5 import DT_NS, read_hdf5, sidecar_path
from athena_ros.episodes.tag import tag


def write_act_episode(path: Path, length: int = 30, seed: int = 0, cameras=("cam_high",),
                      hw=(12, 16), sim: bool = True, **override) -> dict[str, np.ndarray]:
    """One episode as ACT's record_episodes.py / record_sim_episodes.py lay it out."""
    rng = np.random.default_rng(seed)
    arrays = {
        "/observations/qpos": rng.normal(size=(length, 14)),
        "/observations/qvel": rng.normal(size=(length, 14)),
        "/action": rng.normal(size=(length, 14)),
        **{f"/observations/images/{c}": rng.integers(0, 256, (length, *hw, 3), dtype=np.uint8)
           for c in cameras},
    }
    arrays.update(override)
    with h5py.File(path, "w", rdcc_nbytes=1024**2 * 2) as root:
        root.attrs["sim"] = sim
        for name, value in arrays.items():
            if value is not None:
                root.create_dataset(name, data=value)
    return {k: v for k, v in arrays.items() if v is not None}


@pytest.fixture()
def act_dir(tmp_path: Path) -> Path:
    root = tmp_path / "sim_transfer_cube_scripted"
    root.mkdir()
    for i in range(4):
        write_act_episode(root / f"episode_{i}.hdf5", length=30 + 5 * i, seed=i)
    return root


def test_round_trip_through_the_episode_interface(act_dir: Path) -> None:
    expected = write_act_episode(act_dir / "episode_9.hdf5", length=25, seed=9,
                                 cameras=("cam_high", "cam_left_wrist"))
    ep = read_episode(act_dir / "episode_9.hdf5", task="transfer_cube")
    assert (ep.episode_id, ep.dataset, ep.kind, ep.task, ep.length) == (
        "episode_9", "sim_transfer_cube_scripted", "demo", "transfer_cube", 25)
    np.testing.assert_array_equal(ep.qpos, expected["/observations/qpos"])
    np.testing.assert_array_equal(ep.qvel, expected["/observations/qvel"])
    np.testing.assert_array_equal(ep.actions, expected["/action"])
    np.testing.assert_array_equal(ep.timestamps_ns, np.arange(25) * DT_NS)
    assert ep.object_pose is None and ep.label is None and ep.images == {}
    fields = read_hdf5(act_dir / "episode_9.hdf5", cameras=("cam_left_wrist", "cam_high"))
    assert list(fields["images"]) == ["cam_left_wrist", "cam_high"]
    np.testing.assert_array_equal(fields["images"]["cam_high"],
                                  expected["/observations/images/cam_high"])
    halved = read_hdf5(act_dir / "episode_9.hdf5", cameras=("cam_high",),
                       resize=lambda im: im[::2, ::2])
    assert halved["images"]["cam_high"].shape == (25, 6, 8, 3)


def test_catalog_and_load_an_act_directory(act_dir: Path) -> None:
    infos = list_episodes(act_dir)
    assert [(i.episode_id, i.kind, i.length) for i in infos] == [
        (f"episode_{i}", "demo", 30 + 5 * i) for i in range(4)]
    episodes, bad = load_episodes(act_dir, task="transfer_cube")
    assert not bad and [e.length for e in episodes] == [30, 35, 40, 45]
    qvel_free = act_dir / "episode_7.hdf5"  # some converters write no velocities
    write_act_episode(qvel_free, **{"/observations/qvel": None})
    assert np.all(read_episode(qvel_free).qvel == 0)


BAD = {
    "missing_action": ({"/action": None}, "missing dataset /action"),
    "missing_qpos": ({"/observations/qpos": None}, "missing dataset /observations/qpos"),
    "short_qpos": ({"/observations/qpos": np.zeros((29, 14))}, "has 29 rows, /action has 30"),
    "short_qvel": ({"/observations/qvel": np.zeros((31, 14))}, "has 31 rows"),
    "wide_action": ({"/action": np.zeros((30, 16))}, "shape (30, 16)"),
    "flat_qpos": ({"/observations/qpos": np.zeros(30)}, "shape (30,)"),
    "nan_qpos": ({"/observations/qpos": np.where(np.arange(420).reshape(30, 14) == 100,
                                                  np.nan, 0.0)}, "non-finite value at sample 7"),
    "inf_action": ({"/action": np.full((30, 14), np.inf)}, "non-finite value at sample 0"),
    "text_action": ({"/action": np.array([[b"x"] * 14] * 30)}, "expected (T, 14) numbers"),
    "empty": ({"/action": np.zeros((0, 14)), "/observations/qpos": np.zeros((0, 14)),
               "/observations/qvel": np.zeros((0, 14)),
               "/observations/images/cam_high": np.zeros((0, 12, 16, 3), np.uint8)},
              "length zero"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_files_are_skipped_with_the_reason(act_dir: Path, case: str) -> None:
    override, reason = BAD[case]
    write_act_episode(act_dir / f"episode_{case}.hdf5", **override)
    episodes, bad = load_episodes(act_dir, task="t")
    assert len(episodes) == 4
    assert [b.episode_id for b in bad] == [f"episode_{case}"]
    assert reason in bad[0].error and f"episode_{case}.hdf5" in bad[0].error


def test_bad_images_and_unreadable_files(act_dir: Path) -> None:
    path = act_dir / "episode_0.hdf5"
    with pytest.raises(EpisodeError, match=r"no camera cam_low \(/observations/images has "
                                            r"\['cam_high'\]\)"):
        read_hdf5(path, cameras=("cam_low",))
    for name, images, message in (
        ("gray", np.zeros((30, 12, 16), np.uint8), "expected \\(30, H, W, 3\\) uint8"),
        ("float", np.zeros((30, 12, 16, 3), np.float32), "dtype float32"),
        ("short", np.zeros((29, 12, 16, 3), np.uint8), "shape \\(29, 12, 16, 3\\)"),
    ):
        bad = act_dir / f"episode_{name}.hdf5"
        write_act_episode(bad, **{"/observations/images/cam_high": images})
        with pytest.raises(EpisodeError, match=message):
            read_hdf5(bad, cameras=("cam_high",))
    garbage = act_dir / "episode_garbage.hdf5"
    garbage.write_bytes(b"not an hdf5 file at all" * 10)
    truncated = act_dir / "episode_truncated.hdf5"
    truncated.write_bytes(path.read_bytes()[:2000])
    _, bad = load_episodes(act_dir)
    reasons = {b.episode_id: b.error for b in bad}
    assert "unreadable HDF5" in reasons["episode_garbage"]
    assert "unreadable HDF5" in reasons["episode_truncated"]


def test_tag_writes_a_sidecar_and_labels_rollouts(act_dir: Path, capsys) -> None:
    files = sorted(act_dir.glob("*.hdf5"))
    before = [f.read_bytes() for f in files]
    assert cli(["tag", *map(str, files[:2]), "--task", "transfer_cube"]) == 0
    assert cli(["tag", str(files[2]), "--task", "transfer_cube", "--kind", "rollout",
                "--label", "success"]) == 0
    assert cli(["tag", str(files[3]), "--task", "transfer_cube", "--kind", "rollout",
                "--label", "failure"]) == 0
    assert [f.read_bytes() for f in files] == before  # the HDF5 files are never rewritten
    side = json.loads(sidecar_path(files[3]).read_text())
    assert (side[F.KEY_KIND], side[F.KEY_LABEL], side[F.KEY_LABEL_SOURCE]) == (
        "rollout", "failure", "operator")
    episodes, bad = load_episodes(act_dir)
    assert not bad
    assert [(e.kind, e.task, e.success) for e in episodes] == [
        ("demo", "transfer_cube", None), ("demo", "transfer_cube", None),
        ("rollout", "transfer_cube", True), ("rollout", "transfer_cube", False)]
    assert [i.label for i in list_episodes(act_dir)] == [None, None, "success", "failure"]
    with pytest.raises(ValueError, match="only rollouts are labeled"):
        tag([files[0]], label="success")
    assert cli(["tag", str(act_dir / "episode_99.hdf5"), "--task", "t"]) == 1
    assert "nothing was written" in capsys.readouterr().out


def test_bad_sidecar_is_a_bad_episode(act_dir: Path) -> None:
    sidecar_path(act_dir / "episode_1.hdf5").write_text("{not json")
    sidecar_path(act_dir / "episode_2.hdf5").write_text(json.dumps({"athena.kind": 3}))
    sidecar_path(act_dir / "episode_3.hdf5").write_text(
        json.dumps({"athena.episode_id": "../../etc"}))
    episodes, bad = load_episodes(act_dir, task="t")
    assert [e.episode_id for e in episodes] == ["episode_0"]
    assert "unreadable episode facts" in bad[0].error
    assert "JSON object of strings" in bad[1].error
    assert "invalid episode id '../../etc'" in bad[2].error
    with pytest.raises(EpisodeError, match="unreadable episode facts"):
        tag([act_dir / "episode_1.hdf5"], task="t")


def test_curate_and_train_run_on_an_act_directory(act_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "tss.json"
    assert cli(["curate", "--bags", str(act_dir), "--task", "transfer_cube", "--method", "tss",
                "--ratio", "0.5", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["tasks"] == {"transfer_cube": {"total": 4, "kept": 2}}
    assert result["dataset"] == "sim_transfer_cube_scripted"


def test_cameras_through_the_observation_spec(act_dir: Path) -> None:
    """Images by camera name, resized to the spec; an episode without a camera the spec names
    is skipped and listed, the rest read."""
    from athena_ros.episodes.observation import ObservationSpec

    for i in (4, 5):
        write_act_episode(act_dir / f"episode_{i}.hdf5", seed=i,
                          cameras=("cam_high", "cam_low"))
    spec = ObservationSpec(object_pose=False, cameras=("cam_high",), image_size=(6, 8))
    episodes, bad = load_episodes(act_dir, task="t", spec=spec)
    assert not bad and len(episodes) == 6
    assert all(e.images["cam_high"].shape == (e.length, 6, 8, 3) for e in episodes)
    both = ObservationSpec(object_pose=False, cameras=("cam_high", "cam_low"), image_size=(6, 8))
    episodes, bad = load_episodes(act_dir, task="t", spec=both)
    assert [e.episode_id for e in episodes] == ["episode_4", "episode_5"]
    assert [b.episode_id for b in bad] == [f"episode_{i}" for i in range(4)]
    assert all("no camera cam_low" in b.error for b in bad)


def test_train_and_curate_athena_on_an_act_directory(act_dir: Path, tmp_path: Path) -> None:
    """ACT episodes -> tag -> train (proprioception) -> athena curation, all from HDF5."""
    for i in (4, 5):
        path = act_dir / f"episode_{i}.hdf5"
        write_act_episode(path, seed=10 + i)
        assert cli(["tag", str(path), "--kind", "rollout", "--task", "transfer_cube",
                    "--label", "success" if i == 4 else "failure"]) == 0
    ckpt = tmp_path / "ckpt"
    assert cli(["train", "--bags", str(act_dir), "--task", "transfer_cube", "--obs", "proprio",
                "--out", str(ckpt), "--preset", "tiny", "--steps", "20", "--no-progress"]) == 0
    config = tmp_path / "influence.yaml"
    config.write_text("projection: {k_in: 4, k_out: 4}\nfeaturize: {num_draws: 2}\n"
                      f"store: {{root: {tmp_path / 'features'}}}\n"
                      "hessian: {rank: 8, oversampling: 4}\n")
    out = tmp_path / "athena.json"
    assert cli(["curate", "--bags", str(act_dir), "--task", "transfer_cube", "--checkpoint",
                str(ckpt), "--method", "athena", "--ratio", "0.25", "--config", str(config),
                "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["rollouts_used"] == 2 and result["tasks"]["transfer_cube"]["total"] == 4
