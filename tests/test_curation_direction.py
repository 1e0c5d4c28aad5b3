"""A rollout's label moves a demo's score the right way, through the real job (``curate``).

Planted influence: one task, a successful rollout, a demo that duplicates it, and a demo that
contradicts it (the same states, the opposite relative actions), among filler pairs. A trained
policy's influence must rank the duplicate above the contradicting demo, and the order must
flip when the rollout is relabeled a failure (R = +1 success, -1 failure, Eq. 2).

The rollout-side test quantity is the rollout's flow-matching loss, for which the direction is
principled: the duplicate's training gradient is the rollout's own, so ``S = g^T H^-1 g > 0``.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest

from athena_ros.curation.job import curate
from athena_ros.episodes import write_episode
from athena_ros.episodes.facts import SOURCE_OPERATOR
from athena_ros.episodes.labels import set_label
from athena_ros.episodes.reader import load_episodes
from athena_ros.influence.config import (
    FeaturizeConfig,
    HessianConfig,
    InfluenceConfig,
    ProjectionConfig,
    StoreConfig,
)
from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
from athena_ros.policy.train import train_policy

DATASET = "planted"
TASK = "lift_right"


def _trajectory(seed: int, length: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (T, 14) of a smooth random motion and a constant relative target."""
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(scale=0.02, size=(length, 14)), 0), rng.normal(scale=0.1,
                                                                              size=14)


def _write(root: Path, episode_id: str, kind: str, qpos: np.ndarray, actions: np.ndarray,
           success: bool | None = None) -> None:
    write_episode(root, DATASET, episode_id, kind=kind, task=TASK, qpos=qpos, actions=actions,
                  qvel=np.zeros_like(qpos), success=success,
                  object_pose=np.tile([0.1, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0], (len(qpos), 1)))


@pytest.fixture(scope="module")
def planted(tmp_path_factory) -> tuple[Path, Path, InfluenceConfig]:
    root = tmp_path_factory.mktemp("planted")
    qpos, delta = _trajectory(1)
    _write(root, "demo-duplicate", "demo", qpos, qpos + delta)
    _write(root, "demo-contradict", "demo", qpos, qpos - delta)
    for k in range(2):  # fillers in +/- pairs, so the action statistics stay centred
        q, d = _trajectory(10 + k)
        _write(root, f"demo-filler{k}a", "demo", q, q + d)
        _write(root, f"demo-filler{k}b", "demo", q, q - d)
    _write(root, "rollout-0", "rollout", qpos, qpos + delta, success=True)
    demos = [e for e in load_episodes(root / DATASET)[0] if e.kind == "demo"]
    ckpt = root / "policy"
    logging.getLogger("athena_ros").setLevel(logging.WARNING)
    train_policy(demos, ckpt, PolicyConfig(tasks=(TASK,), **PRESETS["tiny"]),
                 TrainConfig(steps=300, batch_size=32, threads=1), progress=False)
    cfg = InfluenceConfig(
        projection=ProjectionConfig(k_in=8, k_out=8),
        featurize=FeaturizeConfig(num_draws=16, dtype="float64", test_quantity="rollout_loss"),
        hessian=HessianConfig(method="dense", dtype="float64"),
        store=StoreConfig(root=str(root / "features")),
    )
    return root / DATASET, ckpt, cfg


def _scores(bags: Path, ckpt: Path, cfg: InfluenceConfig, method: str) -> dict[str, float]:
    outcome = curate(bags, method, 0.5, checkpoint=ckpt, config=cfg, min_rollouts=1)
    assert outcome.rollouts_used == 1
    return {d.episode_id: d.score for d in outcome.demos}


@pytest.mark.parametrize("method", ["athena", "global"])
def test_duplicate_of_a_success_outranks_its_contradiction_and_flips_with_the_label(
    planted, method: str
) -> None:
    bags, ckpt, cfg = planted
    cfg = dataclasses.replace(cfg, store=dataclasses.replace(
        cfg.store, root=f"{cfg.store.root}_{method}"))
    rollout = bags / "rollout-0"
    set_label(rollout, True, SOURCE_OPERATOR)
    success = _scores(bags, ckpt, cfg, method)
    assert success["demo-duplicate"] > success["demo-contradict"], success
    set_label(rollout, False, SOURCE_OPERATOR, note="relabeled by the test")
    try:
        failure = _scores(bags, ckpt, cfg, method)
    finally:
        set_label(rollout, True, SOURCE_OPERATOR)
    assert failure["demo-duplicate"] < failure["demo-contradict"], failure
    if method == "global":  # Eq. 2 is linear in the returns: relabeling negates every score
        for episode_id, score in success.items():
            assert failure[episode_id] == pytest.approx(-score, rel=1e-9, abs=1e-12)
