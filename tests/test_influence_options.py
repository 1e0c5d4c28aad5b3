"""The influence options against hand-computed values: class-balanced return
weighting (``mii.returns``) and the rollout-loss test quantity (``featurize.test_quantity``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_influence_adapters import make_episode, make_setup

from athena_ros.influence.config import (
    FeaturizeConfig,
    HessianConfig,
    InfluenceConfig,
    MIIConfig,
    ProjectionConfig,
    StoreConfig,
)
from athena_ros.influence.featurize import KroneckerFeaturizer
from athena_ros.influence.mii import demo_scores, split_influence
from athena_ros.influence.pipeline import compute_influence
from athena_ros.influence.score import performance_influence, return_weights

# 4 rollouts x 3 demos; rollouts 0, 1 of task A, 2, 3 of task B; one success per task group
S = np.array([[2.0, 0.0, 1.0],
              [4.0, 1.0, -1.0],
              [0.0, 3.0, 2.0],
              [-2.0, 1.0, 6.0]])
R = np.array([1.0, -1.0, -1.0, -1.0])
H = np.array([1.0, 2.0, 1.0])


def test_balanced_global_is_success_mean_minus_failure_mean():
    paper = performance_influence(S, R, H)
    balanced = performance_influence(S, R, H, "balanced")
    # paper: (S0 - S1 - S2 - S3) / (4 H); balanced: S0 - (S1 + S2 + S3) / 3, over H
    np.testing.assert_allclose(paper, [(2 - 4 - 0 + 2) / 4, (0 - 1 - 3 - 1) / 8,
                                       (1 + 1 - 2 - 6) / 4])
    np.testing.assert_allclose(balanced, [2 - 2 / 3, (0 - 5 / 3) / 2, 1 - 7 / 3])


def test_balanced_local_and_cross_by_hand():
    demo_tasks, rollout_tasks = ["A", "A", "B"], ["A", "A", "B", "B"]
    local, cross = split_influence(S, R, H, demo_tasks, rollout_tasks, "balanced")
    # demos 0, 1 (task A): local over rollouts 0 (success), 1 (failure); cross over 2, 3
    # (both failures: no success term, minus their mean)
    np.testing.assert_allclose(local[:2], [(2 - 4) / 1, (0 - 1) / 2])
    np.testing.assert_allclose(cross[:2], [-(0 - 2) / 2, -(3 + 1) / 2 / 2])
    # demo 2 (task B): local over 2, 3 (failures only), cross over 0 (success) and 1 (failure)
    np.testing.assert_allclose([local[2], cross[2]], [-(2 + 6) / 2, 1 - (-1)])
    paper_local, paper_cross = split_influence(S, R, H, demo_tasks, rollout_tasks)
    np.testing.assert_allclose(paper_local, [2 - 4, (0 - 1) / 2, -2 - 6])  # Alg. 1 sums
    np.testing.assert_allclose(paper_cross, [0 + 2, (-3 - 1) / 2, 1 + 1])


def test_success_returns_average_the_successes_only():
    """mii.returns = success: R = 1 / 0, the mean over the successes (failures weigh 0)."""
    np.testing.assert_allclose(performance_influence(S, R, H, "success"), [2, 0 / 2, 1])
    demo_tasks, rollout_tasks = ["A", "A", "B"], ["A", "A", "B", "B"]
    local, cross = split_influence(S, R, H, demo_tasks, rollout_tasks, "success")
    # task A's demos: local = rollout 0 (its only success), cross = rollouts 2, 3 (no success)
    np.testing.assert_allclose(local[:2], [2 / 1, 0 / 2])
    np.testing.assert_allclose(cross[:2], [0, 0])
    # demo 2 (task B): no success of its own task; cross = rollout 0
    np.testing.assert_allclose([local[2], cross[2]], [0, 1])
    r2 = np.array([1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(return_weights(r2, "success"), [1 / 3, 1 / 3, 0, 1 / 3])
    mask = np.array([True, False, True, True])
    np.testing.assert_allclose(return_weights(r2, "success", mask), [0.5, 0, 0, 0.5])
    np.testing.assert_allclose(return_weights(-np.ones(3), "success"), [0, 0, 0])


def test_success_returns_without_any_success_fall_back_to_the_papers(caplog):
    """No successful rollout: 'success' would weigh everything 0; the paper's R = +-1 is used."""
    demo_tasks, rollout_tasks = ["A", "A", "B"], ["A", "A", "B", "B"]
    fails = -np.ones(4)
    for method in ("mii", "global", "local"):
        got = demo_scores(S, fails, H, demo_tasks, rollout_tasks,
                          MIIConfig(method=method, returns="success"))
        want = demo_scores(S, fails, H, demo_tasks, rollout_tasks,
                           MIIConfig(method=method, returns="paper"))
        np.testing.assert_allclose(got.score, want.score)
    assert "no rollout succeeded" in caplog.text
    with_one = demo_scores(S, R, H, demo_tasks, rollout_tasks,
                           MIIConfig(method="global", returns="success"))
    np.testing.assert_allclose(with_one.score, [2, 0, 1])  # one success: no fallback


def test_return_weights_and_config_checks():
    np.testing.assert_allclose(return_weights(R, "paper"), R / 4)
    np.testing.assert_allclose(return_weights(R, "balanced"), [1, -1 / 3, -1 / 3, -1 / 3])
    mask = np.array([False, True, True, False])
    np.testing.assert_allclose(return_weights(R, "balanced", mask), [0, -0.5, -0.5, 0])
    np.testing.assert_allclose(return_weights(R, "paper", mask, mean=False), [0, -1, -1, 0])
    with pytest.raises(ValueError, match="return weighting"):
        return_weights(R, "weird")
    with pytest.raises(ValueError, match="mii.returns"):
        MIIConfig(returns="weird")
    with pytest.raises(ValueError, match="test_quantity"):
        FeaturizeConfig(test_quantity="weird")
    assert FeaturizeConfig().test_quantity == "square_flow"  # the paper's form by default
    cfg = InfluenceConfig.from_yaml("config/influence.yaml")  # chosen on a development seed
    assert cfg.mii.returns == "success" and cfg.featurize.test_quantity == "rollout_loss"
    assert MIIConfig().returns == "paper"  # the paper's form by default


def test_rollout_loss_scores_rollouts_by_their_own_chunks_loss(tmp_path):
    """test_quantity=rollout_loss: S = Phi_te^T M Phi_tr with Phi_te the rollouts' summed
    training-loss features on their own (executed) chunks, and balanced MII on top."""
    adapter, demos = make_setup("mlp")
    rollouts = {f"ro{j}": make_episode(f"ro{j}", 2 + j, 3, 4, 2, 100 + j) for j in range(3)}
    base = InfluenceConfig(
        projection=ProjectionConfig(k_in=3, k_out=3),
        featurize=FeaturizeConfig(num_draws=2, batch_size=3, dtype="float64",
                                  test_quantity="rollout_loss"),
        store=StoreConfig(root=str(tmp_path), block_rows=4),
        hessian=HessianConfig(method="dense", dtype="float64"),
        mii=MIIConfig(method="mii", returns="balanced"),
    )
    demo_tasks = {"ep0": "A", "ep1": "A", "ep2": "B"}
    rollout_tasks = {"ro0": "A", "ro1": "B", "ro2": "B"}
    returns = {"ro0": 1, "ro1": -1, "ro2": 1}
    res = compute_influence(adapter, demos, rollouts, demo_tasks, rollout_tasks, returns, base)
    feat = KroneckerFeaturizer(adapter.model, base.projection)

    def rows(episodes, objective):
        return {e: feat.features(adapter, adapter.episode_samples(ep), objective, 2, 0).numpy()
                for e, ep in episodes.items()}

    g = rows(demos, "training_loss")
    big = np.concatenate(list(g.values()))
    lam = 0.1 * np.sum(big**2) / big.shape[1]
    inv = np.linalg.inv(big.T @ big + lam * np.eye(big.shape[1]))
    phi_tr = np.stack([g[e].sum(0) for e in res.demo_ids])
    loss_rows = rows(rollouts, "training_loss")
    phi_te = np.stack([loss_rows[e].sum(0) for e in res.rollout_ids])
    np.testing.assert_allclose(res.s, phi_te @ inv @ phi_tr.T, rtol=1e-6)
    expect = demo_scores(res.s, np.array([1, -1, 1]), np.array([3, 4, 5]), ["A", "A", "B"],
                         ["A", "B", "B"], base.mii)
    np.testing.assert_allclose(res.scores.score, expect.score)
    # the square-flow surrogate gives other rollout features (a separate store key)
    sq = dataclasses.replace(base, featurize=dataclasses.replace(base.featurize,
                                                                 test_quantity="square_flow"))
    res_sq = compute_influence(adapter, demos, rollouts, demo_tasks, rollout_tasks, returns, sq)
    assert not np.allclose(res_sq.s, res.s)
    # the paper's Psi for f_sf carries the minus of Eq. app_action_inf_sf: S = -Phi_sf^T M Phi_tr
    sf_rows = rows(rollouts, "test_quantity")
    phi_sf = np.stack([sf_rows[e].sum(0) for e in res_sq.rollout_ids])
    np.testing.assert_allclose(res_sq.s, -(phi_sf @ inv @ phi_tr.T), rtol=1e-6)
