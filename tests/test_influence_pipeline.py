"""compute_influence end to end equals the stages composed by hand."""

from __future__ import annotations

import numpy as np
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
from athena_ros.influence.mii import demo_scores
from athena_ros.influence.pipeline import compute_influence


def test_pipeline_matches_manual_composition(tmp_path):
    adapter, demos = make_setup("mlp")
    rollouts = {f"ro{j}": make_episode(f"ro{j}", 2 + j, 3, 4, 2, 100 + j) for j in range(3)}
    cfg = InfluenceConfig(
        projection=ProjectionConfig(k_in=3, k_out=3),
        featurize=FeaturizeConfig(num_draws=2, batch_size=3, dtype="float64"),
        store=StoreConfig(root=str(tmp_path), block_rows=4),
        hessian=HessianConfig(method="dense", dtype="float64"),
        mii=MIIConfig(method="mii", epsilon=1e-3),
    )
    demo_tasks = {"ep0": "A", "ep1": "A", "ep2": "B"}
    rollout_tasks = {"ro0": "A", "ro1": "B", "ro2": "B"}
    returns = {"ro0": 1, "ro1": -1, "ro2": 1}
    res = compute_influence(adapter, demos, rollouts, demo_tasks, rollout_tasks, returns, cfg)
    assert res.demo_ids == ["ep0", "ep1", "ep2"] and res.rollout_ids == ["ro0", "ro1", "ro2"]
    np.testing.assert_array_equal(res.lengths, [3, 4, 5])

    feat = KroneckerFeaturizer(adapter.model, cfg.projection)

    def rows(episodes, objective):
        return {e: feat.features(adapter, adapter.episode_samples(ep), objective, 2, 0).numpy()
                for e, ep in episodes.items()}

    g = rows(demos, "training_loss")
    t = rows(rollouts, "test_quantity")
    big = np.concatenate(list(g.values()))
    lam = 0.1 * np.sum(big**2) / big.shape[1]
    inv = np.linalg.inv(big.T @ big + lam * np.eye(big.shape[1]))
    phi_tr = np.stack([g[e].sum(0) for e in res.demo_ids])
    phi_te = np.stack([t[e].sum(0) for e in res.rollout_ids])
    s = -(phi_te @ inv @ phi_tr.T)  # Eq. app_action_inf_sf: Psi = -grad f_sf^T H^-1 grad L
    np.testing.assert_allclose(res.s, s, rtol=1e-6)
    expect = demo_scores(s, np.array([1, -1, 1]), np.array([3, 4, 5]), ["A", "A", "B"],
                         ["A", "B", "B"], cfg.mii)
    np.testing.assert_allclose(res.scores.score, expect.score)
