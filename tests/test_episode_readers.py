"""The episode readers' registry: a new format plugs in with one reader class and one entry in
READERS, and the catalog, read_episode and load_episodes then serve it beside rosbag2 bags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from athena_ros.episodes import facts as F
from athena_ros.episodes import readers, write_episode
from athena_ros.episodes.episode import Episode
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import TopicMapping
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.reader import list_episodes, load_episodes, read_episode
from athena_ros.episodes.readers.base import EpisodeReader, check_finite


class NpzReader(EpisodeReader):
    """A format made up here: ``<id>.npz`` with qpos/actions arrays and a JSON facts string."""

    name = "npz"

    def recognizes(self, path: Path) -> bool:
        return path.suffix == ".npz" and path.is_file()

    def episode_name(self, path: Path) -> str:
        return path.stem

    def facts(self, path: Path) -> dict[str, str]:
        with np.load(path) as z:
            return {**json.loads(str(z["facts"])), F.KEY_LENGTH: str(len(z["actions"]))}

    def read(self, path: Path, mapping: TopicMapping, task: str | None,
             spec: ObservationSpec | None) -> Episode:
        with np.load(path) as z:
            qpos, actions = z["qpos"], z["actions"]
        facts = self.facts(path)
        check_finite({"qpos": qpos, "actions": actions}, path.stem, path)
        return Episode(path=path, episode_id=path.stem, dataset=path.parent.name,
                       kind=facts.get(F.KEY_KIND, F.KIND_DEMO), task=task or "",
                       timestamps_ns=np.arange(len(actions), dtype=np.int64),
                       qpos=qpos, qvel=np.zeros_like(qpos), actions=actions, object_pose=None,
                       custom_data=facts)


def write_npz(path: Path, length: int, kind: str = F.KIND_DEMO, bad: bool = False) -> None:
    qpos = np.ones((length, 14))
    if bad:
        qpos[2, 3] = np.nan
    np.savez(path, qpos=qpos, actions=np.zeros((length, 14)),
             facts=json.dumps({F.KEY_KIND: kind}))


@pytest.fixture()
def with_npz(monkeypatch) -> None:
    monkeypatch.setattr(readers, "READERS", (NpzReader(), *readers.READERS))


def _bag(root: Path, episode_id: str) -> Path:
    return write_episode(root.parent, root.name, episode_id, kind=F.KIND_DEMO, task="t",
                         qpos=np.zeros((4, 14)), actions=np.zeros((3, 14)))


def test_a_registered_format_is_listed_and_read_beside_bags(tmp_path: Path, with_npz) -> None:
    root = tmp_path / "mixed"
    root.mkdir()
    _bag(root, "ep_bag")
    write_npz(root / "ep_npz.npz", 5, kind=F.KIND_ROLLOUT)
    write_npz(root / "ep_nan.npz", 5, bad=True)
    infos = {i.episode_id: i for i in list_episodes(root)}
    assert set(infos) == {"ep_bag", "ep_npz", "ep_nan"}
    assert (infos["ep_npz"].kind, infos["ep_npz"].length) == (F.KIND_ROLLOUT, 5)
    assert read_episode(root / "ep_npz.npz").length == 5
    assert read_episode(root / "ep_bag").length == 3
    with pytest.raises(EpisodeError, match="non-finite qpos"):
        read_episode(root / "ep_nan.npz")
    episodes, bad = load_episodes(root)
    assert sorted(e.episode_id for e in episodes) == ["ep_bag", "ep_npz"]
    assert [b.episode_id for b in bad] == ["ep_nan"]


def test_without_the_entry_the_format_is_unknown(tmp_path: Path) -> None:
    root = tmp_path / "mixed"
    root.mkdir()
    _bag(root, "ep_bag")
    write_npz(root / "ep_npz.npz", 5)
    assert [i.episode_id for i in list_episodes(root)] == ["ep_bag"]
    with pytest.raises(EpisodeError, match="metadata"):  # the rosbag2 fallback says why
        read_episode(root / "ep_npz.npz")


def test_a_reader_that_claims_the_dataset_lists_it_alone(tmp_path: Path, monkeypatch) -> None:
    class WholeDataset(NpzReader):
        def claims_dataset(self, root: Path) -> bool:
            return (root / "meta.json").is_file()

        def episodes(self, root: Path) -> list[Path]:
            return sorted((root / "data").glob("*.npz"))

    monkeypatch.setattr(readers, "READERS", (WholeDataset(), *readers.READERS))
    root = tmp_path / "lerobot_like"
    (root / "data").mkdir(parents=True)
    (root / "meta.json").write_text("{}")
    write_npz(root / "data" / "ep_0.npz", 4)
    assert [i.episode_id for i in list_episodes(root)] == ["ep_0"]  # "data/" is no bag


def test_every_registered_reader_lives_in_its_own_module() -> None:
    modules = [type(r).__module__ for r in readers.READERS]
    assert len(set(modules)) == len(modules)
    assert all(m.startswith("athena_ros.episodes.readers.") for m in modules)
    assert readers.reader_for(Path("/nonexistent")) is readers.ROSBAG2
