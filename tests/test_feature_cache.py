"""The feature cache is keyed by each episode's content and lives with the report."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from athena_ros.cli import main as cli
from athena_ros.curation.job import curate
from tests import bad_datasets as B
from tests.test_bad_input import small_config, tiny_checkpoint  # noqa: F401 (fixture)

CHANGED = f"demo-{B.TASKS[1]}-0001"


@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    ds = tmp_path / "bags" / "ds"
    B.good_dataset(ds, demos_per_task=2, rollouts_per_task=2)
    return ds


def _rerecord(ds: Path, eid: str = CHANGED) -> None:
    """The same episode directory and id, recorded again with other data."""
    shutil.rmtree(ds / eid)
    B.demo(ds, eid, B.TASKS[1], seed=777)


def _scores(outcome) -> dict[str, float]:
    """Scores by id (``global``: Eq. 2's raw performance influence, not ranks)."""
    return {d.episode_id: d.score for d in outcome.demos}


def test_a_changed_demo_is_featurized_again_and_only_it(dataset: Path, tmp_path: Path,
                                                        tiny_checkpoint: Path) -> None:  # noqa: F811
    cache = tmp_path / "cache"
    cfg = small_config(tmp_path / "unused")
    first = curate(dataset, "global", 0.5, tiny_checkpoint, cfg, cache_dir=cache)
    assert first.featurized == 8  # 4 demos + 4 rollouts
    again = curate(dataset, "global", 0.5, tiny_checkpoint, cfg, cache_dir=cache)
    assert again.featurized == 0 and _scores(again) == _scores(first)
    _rerecord(dataset)
    changed = curate(dataset, "global", 0.5, tiny_checkpoint, cfg, cache_dir=cache)
    assert changed.featurized == 1
    fresh = curate(dataset, "global", 0.5, tiny_checkpoint, cfg, cache_dir=tmp_path / "fresh")
    assert fresh.featurized == 8
    assert _scores(changed) == pytest.approx(_scores(fresh), rel=1e-6)
    assert _scores(changed)[CHANGED] != pytest.approx(_scores(first)[CHANGED], rel=1e-3)
    assert not (tmp_path / "unused").exists()


def test_same_ids_other_data_never_get_stale_scores(dataset: Path, tmp_path: Path,
                                                    tiny_checkpoint: Path) -> None:  # noqa: F811
    """Dataset Y reuses X's ids with one demo re-recorded; one shared store (config root)."""
    other = tmp_path / "other" / "ds"
    shutil.copytree(dataset, other)
    _rerecord(other)
    shared = small_config(tmp_path / "shared")
    curate(dataset, "global", 0.5, tiny_checkpoint, shared)
    y_shared = curate(other, "global", 0.5, tiny_checkpoint, shared)
    y_fresh = curate(other, "global", 0.5, tiny_checkpoint, small_config(tmp_path / "fresh"))
    assert _scores(y_shared) == pytest.approx(_scores(y_fresh), rel=1e-6)
    assert y_shared.kept_ids == y_fresh.kept_ids


def test_default_cache_is_under_the_report_dir_not_the_cwd(dataset: Path, tmp_path: Path,
                                                           tiny_checkpoint: Path,  # noqa: F811
                                                           monkeypatch) -> None:
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    config = tmp_path / "influence.yaml"
    config.write_text("projection: {k_in: 4, k_out: 4}\nfeaturize: {num_draws: 1}\n"
                      "hessian: {rank: 8, oversampling: 4}\n")
    args = ["curate", "--bags", str(dataset), "--checkpoint", str(tiny_checkpoint),
            "--config", str(config), "--ratio", "0.5"]
    assert cli(args) == 0
    assert list(work.iterdir()) == []
    features = dataset.parent / "ds_report" / "features"
    assert len(list(features.glob("*/manifest.json"))) == 2  # training loss, test quantity
    out = tmp_path / "elsewhere"
    assert cli([*args, "--out", str(out)]) == 0
    assert len(list((out / "features").glob("*/manifest.json"))) == 2
    assert cli([*args, "--cache-dir", str(tmp_path / "cache")]) == 0
    assert len(list((tmp_path / "cache").glob("*/manifest.json"))) == 2
    assert list(work.iterdir()) == []


def test_a_curation_evicts_the_least_recently_used_keys_to_stay_under_max_gb(
        dataset: Path, tmp_path: Path, tiny_checkpoint: Path) -> None:  # noqa: F811
    """Three curations with other noise seeds (other keys) into one store capped at about two
    curations' features: the oldest keys go whole, the rest still answer from the store."""
    import dataclasses

    from athena_ros.influence.store_budget import keys, usage

    cache = tmp_path / "cache"
    base = small_config(tmp_path / "unused")

    def config(seed: int, max_gb: float | None):
        return dataclasses.replace(
            base, featurize=dataclasses.replace(base.featurize, seed=seed),
            store=dataclasses.replace(base.store, max_gb=max_gb, min_free_mb=0))

    first = curate(dataset, "global", 0.5, tiny_checkpoint, config(0, None), cache_dir=cache)
    one = usage(cache)
    cap = 2.5 * one / 1e9
    curate(dataset, "global", 0.5, tiny_checkpoint, config(1, cap), cache_dir=cache)
    seeds = sorted(k.key["noise"]["seed"] for k in keys(cache))
    assert seeds == [0, 0, 1, 1]  # training loss and rollout objective per seed: both fit
    curate(dataset, "global", 0.5, tiny_checkpoint, config(2, cap), cache_dir=cache)
    seeds = sorted(k.key["noise"]["seed"] for k in keys(cache))
    assert seeds[-4:] == [1, 1, 2, 2] and seeds.count(0) < 2  # seed 0's keys went first
    assert usage(cache) <= cap * 1e9
    again = curate(dataset, "global", 0.5, tiny_checkpoint, config(1, cap), cache_dir=cache)
    assert again.featurized == 0  # seed 1 was kept whole: nothing featurized again
    redo = curate(dataset, "global", 0.5, tiny_checkpoint, config(0, cap), cache_dir=cache)
    assert redo.featurized == 4 * (2 - seeds.count(0))  # 4 episodes per evicted key
    assert _scores(redo) == pytest.approx(_scores(first), rel=1e-6)
    seeds = sorted(k.key["noise"]["seed"] for k in keys(cache))
    assert seeds[:4] == [0, 0, 1, 1] and seeds.count(2) < 2  # seed 1 was used after seed 2
    assert usage(cache) <= cap * 1e9
