"""The noise-removing options of the influence engine, each against its exact counterpart or
a hand-computed value: score ensembles standardized within task, the last K checkpoints that
training keeps, a checkpoint ensemble through the real curation job, and M draws in one pass
(the mean of the features of any split of the draws)."""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import synthetic_episode, tiny_config

from athena_ros.curation.job import curate
from athena_ros.curation.usable import CurationError
from athena_ros.episodes import write_episode
from athena_ros.episodes.reader import load_episodes
from athena_ros.influence.adapter import draw_noise
from athena_ros.influence.config import (
    EnsembleConfig,
    FeaturizeConfig,
    HessianConfig,
    InfluenceConfig,
    ProjectionConfig,
    StoreConfig,
)
from athena_ros.influence.ensemble import ensemble_scores, standardize_within_task
from athena_ros.influence.featurize import KroneckerFeaturizer
from athena_ros.influence.store import FeatureStore
from athena_ros.policy.adapter import FlowMatchingAdapter
from athena_ros.policy.checkpoint import load_weights
from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
from athena_ros.policy.history import history, keep_history
from athena_ros.policy.model import FlowMatchingPolicy
from athena_ros.policy.train import train_policy

TASKS = ("lift_left", "lift_right")


def test_ensemble_is_the_mean_of_the_members_scores_standardized_within_task() -> None:
    tasks = ["a", "a", "a", "b", "b"]
    m1, m2 = [1.0, 2.0, 3.0, 10.0, 30.0], [3.0, 2.0, 1.0, 5.0, 5.0]
    r = math.sqrt(1.5)  # task a of m1: mean 2, population std sqrt(2/3); (3 - 2) / std
    assert standardize_within_task(m1, tasks) == pytest.approx([-r, 0, r, -1, 1])
    assert standardize_within_task(m2, tasks) == pytest.approx([r, 0, -r, 0, 0])  # b constant
    assert ensemble_scores([m1, m2], tasks) == pytest.approx([0, 0, 0, -0.5, 0.5])
    # one member: its standardized scores; a member's scale or shift does not matter
    assert ensemble_scores([m1], tasks) == pytest.approx(standardize_within_task(m1, tasks))
    shifted = [7 * x + 100 for x in m1]
    assert ensemble_scores([shifted, m2], tasks) == pytest.approx(ensemble_scores([m1, m2],
                                                                                  tasks))
    with pytest.raises(ValueError):
        ensemble_scores([], tasks)


def test_training_keeps_its_last_k_checkpoints(tmp_path: Path) -> None:
    episodes = [synthetic_episode(t, i) for t in TASKS for i in range(2)]
    out = tmp_path / "ckpt"
    train_policy(episodes, out, tiny_config(), TrainConfig(
        steps=20, batch_size=8, threads=1, checkpoint_every=5, keep_checkpoints=3),
        progress=False)
    kept = history(out)
    assert [p.name for p in kept] == ["step_000010", "step_000015", "step_000020"]
    assert [p.name for p in history(out, 2)] == ["step_000015", "step_000020"]
    final, last = FlowMatchingPolicy(tiny_config()), FlowMatchingPolicy(tiny_config())
    load_weights(final, out / "weights.pt")
    load_weights(last, kept[-1] / "weights.pt")
    for a, b in zip(final.state_dict().values(), last.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    older = FlowMatchingPolicy(tiny_config())
    load_weights(older, kept[0] / "weights.pt")
    assert not all(torch.equal(a, b) for a, b in zip(final.state_dict().values(),
                                                      older.state_dict().values(), strict=True))
    keep_history(out, 20, 1)  # pruning keeps the newest only
    assert [p.name for p in history(out)] == ["step_000020"]


def test_m_draws_in_one_pass_equal_the_mean_over_any_split_of_the_draws() -> None:
    torch.manual_seed(0)
    model = FlowMatchingPolicy(tiny_config())
    adapter = FlowMatchingAdapter(model)
    samples = adapter.episode_samples(synthetic_episode("lift_left", 3, length=12))[:6]
    featurizer = KroneckerFeaturizer(model, ProjectionConfig(k_in=4, k_out=4))
    ids = [s.sample_id for s in samples]
    tau, eps = draw_noise(ids, 4, adapter.noise_shape, seed=5)
    drawn = featurizer.features(adapter, samples, "training_loss", 4, 5)
    explicit = featurizer.features(adapter, samples, "training_loss", 4, 5, noise=(tau, eps))
    assert torch.equal(drawn, explicit)
    singles = torch.stack([featurizer.features(adapter, samples, "training_loss", 1, 5,
                                               noise=(tau[:, k:k + 1], eps[:, k:k + 1]))
                           for k in range(4)])
    halves = torch.stack([featurizer.features(adapter, samples, "training_loss", 2, 5,
                                              noise=(tau[:, k:k + 2], eps[:, k:k + 2]))
                          for k in (0, 2)])
    scale = drawn.abs().max().item()
    assert torch.allclose(singles.mean(0), drawn, rtol=1e-4, atol=1e-5 * scale)
    assert torch.allclose(halves.mean(0), drawn, rtol=1e-4, atol=1e-5 * scale)
    assert not torch.allclose(singles[0], drawn, rtol=1e-2)  # the draws do differ


def test_mean_store_is_the_per_sample_mean_of_its_stores(tmp_path: Path) -> None:
    from athena_ros.bench.decompose_scores import MeanStore

    rng = np.random.default_rng(0)
    rows = {s: {e: rng.normal(size=(n, 6)).astype(np.float32) for e, n in (("x", 3), ("y", 4))}
            for s in (0, 1)}
    stores = []
    for s in (0, 1):
        st = FeatureStore(tmp_path, "ckpt", "training_loss", ProjectionConfig(),
                          FeaturizeConfig(seed=s), 6)
        for e, r in rows[s].items():
            st.put(e, [f"{e}:{t}" for t in range(len(r))], r)
        stores.append(st)
    mean = MeanStore(stores)
    for e in ("x", "y"):
        assert mean.rows(e) == pytest.approx((rows[0][e] + rows[1][e]) / 2)
    assert mean.summed(["x", "y"]) == pytest.approx(np.stack(
        [(rows[0][e] + rows[1][e]).sum(0) / 2 for e in ("x", "y")]), rel=1e-6)
    blocks = np.concatenate(list(mean.iter_blocks(["x", "y"], 5)))
    assert blocks == pytest.approx(np.concatenate([(rows[0][e] + rows[1][e]) / 2
                                                   for e in ("x", "y")]), rel=1e-6)


def _write(root: Path, eid: str, kind: str, task: str, seed: int,
           success: bool | None = None) -> None:
    ep = synthetic_episode(task, seed, length=16)
    write_episode(root, "ens", eid, kind=kind, task=task, qpos=ep.qpos, qvel=ep.qvel,
                  actions=ep.actions + 0.02 * seed, object_pose=ep.object_pose, success=success)


@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory) -> tuple[Path, Path, InfluenceConfig]:
    root = tmp_path_factory.mktemp("ensemble")
    for t in TASKS:
        for i in range(3):
            _write(root, f"demo-{t}-{i}", "demo", t, i)
        for i, ok in enumerate((True, False)):
            _write(root, f"rollout-{t}-{i:04d}", "rollout", t, 10 + i, success=ok)
    demos = [e for e in load_episodes(root / "ens")[0] if e.kind == "demo"]
    logging.getLogger("athena_ros").setLevel(logging.WARNING)
    ckpt = root / "policy"
    train_policy(demos, ckpt, PolicyConfig(tasks=TASKS, **PRESETS["tiny"]),
                 TrainConfig(steps=60, batch_size=16, threads=1, checkpoint_every=30,
                             keep_checkpoints=2), progress=False)
    cfg = InfluenceConfig(
        projection=ProjectionConfig(k_in=4, k_out=4),
        featurize=FeaturizeConfig(num_draws=2, dtype="float64", test_quantity="rollout_loss"),
        hessian=HessianConfig(method="dense", dtype="float64"),
        store=StoreConfig(root=str(root / "features")))
    return root / "ens", ckpt, cfg


def test_checkpoint_ensemble_equals_the_mean_of_its_members_standardized_scores(
        two_checkpoints) -> None:
    method = "athena"  # Global shares the code path (``curation.job._ensemble``)
    bags, ckpt, cfg = two_checkpoints
    older = history(ckpt)[0]
    assert older.name == "step_000030"

    def scores(checkpoint: Path, k: int) -> dict[str, tuple[str, float]]:
        c = dataclasses.replace(cfg, ensemble=EnsembleConfig(checkpoints=k))
        out = curate(bags, method, 0.5, checkpoint=checkpoint, config=c, min_rollouts=1)
        return {d.episode_id: (d.task, d.score) for d in out.demos}

    final, first, both = scores(ckpt, 1), scores(older, 1), scores(ckpt, 2)
    ids = sorted(final)
    tasks = [final[i][0] for i in ids]
    expected = ensemble_scores([[final[i][1] for i in ids], [first[i][1] for i in ids]], tasks)
    assert [both[i][1] for i in ids] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert [final[i][1] for i in ids] != pytest.approx([first[i][1] for i in ids])


def test_a_seed_ensemble_averages_the_standardized_scores_of_every_policy(
        two_checkpoints, tmp_path) -> None:
    bags, ckpt, cfg = two_checkpoints
    demos = [e for e in load_episodes(bags)[0] if e.kind == "demo"]
    other = tmp_path / "seed1"
    train_policy(demos, other, PolicyConfig(tasks=TASKS, **PRESETS["tiny"]),
                 TrainConfig(steps=60, batch_size=16, threads=1, seed=1), progress=False)

    def scores(checkpoint: Path, **ensemble) -> dict[str, tuple[str, float]]:
        c = dataclasses.replace(cfg, ensemble=EnsembleConfig(**ensemble))
        out = curate(bags, "athena", 0.5, checkpoint=checkpoint, config=c, min_rollouts=1)
        return {d.episode_id: (d.task, d.score) for d in out.demos}

    own, alone = scores(ckpt), scores(other)
    ids = sorted(own)
    tasks = [own[i][0] for i in ids]
    expected = ensemble_scores([[own[i][1] for i in ids], [alone[i][1] for i in ids]], tasks)
    both = scores(ckpt, policies=[str(other)])
    assert [both[i][1] for i in ids] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # with the kept checkpoint too: three members
    older = scores(history(ckpt)[0])
    three = scores(ckpt, checkpoints=2, policies=[str(other)])
    expected = ensemble_scores([[m[i][1] for i in ids] for m in (own, older, alone)], tasks)
    assert [three[i][1] for i in ids] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    with pytest.raises(CurationError, match="ensemble.policies: no checkpoint directory"):
        scores(ckpt, policies=[str(tmp_path / "none")])


def test_an_ensemble_without_the_kept_checkpoints_is_refused(two_checkpoints) -> None:
    bags, ckpt, cfg = two_checkpoints
    c = dataclasses.replace(cfg, ensemble=EnsembleConfig(checkpoints=3))
    with pytest.raises(CurationError, match="--keep-checkpoints 3"):
        curate(bags, "athena", 0.5, checkpoint=ckpt, config=c, min_rollouts=1)
    with pytest.raises(ValueError, match="ensemble.checkpoints"):
        EnsembleConfig(checkpoints=0)


def test_a_union_of_one_draw_set_reproduces_the_pipelines_scores(two_checkpoints,
                                                                    tmp_path: Path) -> None:
    """``bench decompose`` scores unions of draw sets from stored features; with one set it
    must give the influence pipeline's own S[j, i] exactly."""
    import yaml

    from athena_ros.bench.decompose_scores import featurized_s, union_s

    bags, ckpt, cfg = two_checkpoints
    seed_dir = tmp_path / "seed"
    seed_dir.mkdir()
    (seed_dir / "data").symlink_to(bags)
    influence = tmp_path / "influence.yaml"
    influence.write_text(yaml.safe_dump(dataclasses.asdict(cfg)))
    s = {"influence": str(influence), "draws": 2}
    part = featurized_s(seed_dir, s, ckpt, 3, tmp_path / "features", seed_dir / "S" / "d3.npz")
    union_s([part], s, seed_dir, seed_dir / "S" / "u3.npz")
    pipeline, union = (np.load(seed_dir / "S" / f"{n}.npz")["s"] for n in ("d3", "u3"))
    assert union == pytest.approx(pipeline, rel=1e-9, abs=1e-12)
