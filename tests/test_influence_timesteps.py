"""Per-timestep contributions (influence.timesteps) against brute force on a tiny policy: every
pair of a rollout sample and a demo sample scored with an explicit inverse, weighted by
Alg. 1's hand-written return weights, summed over the rollout samples only."""

from __future__ import annotations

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
from athena_ros.influence.pipeline import compute_influence
from athena_ros.influence.score import performance_influence
from athena_ros.influence.timesteps import apply_inverse, frame_rows

DEMO_TASKS = {"ep0": "A", "ep1": "A", "ep2": "B"}
ROLLOUT_TASKS = {"ro0": "A", "ro1": "B", "ro2": "B", "ro3": "A"}
RETURNS = {"ro0": 1, "ro1": -1, "ro2": 1, "ro3": 1}
# Alg. 1 lines 4-5 with R = +-1 summed (mean=False), rollouts ro0..ro3, by hand:
PAPER = {"A": ([1, 0, 0, 1], [0, -1, 1, 0]),  # task A: local = own (ro0, ro3), cross = B's
         "B": ([0, -1, 1, 0], [1, 0, 0, 1])}
# balanced: within each set, mean over successes minus mean over failures
BALANCED = {"A": ([0.5, 0, 0, 0.5], [0, -1, 1, 0]), "B": ([0, -1, 1, 0], [0.5, 0, 0, 0.5])}


def _setup(tmp_path, hessian: HessianConfig, returns: str = "paper",
           test_quantity: str = "square_flow", method: str = "mii"):
    adapter, demos = make_setup("mlp")
    rollouts = {f"ro{j}": make_episode(f"ro{j}", 2 + j, 3, 4, 2, 100 + j) for j in range(4)}
    cfg = InfluenceConfig(
        projection=ProjectionConfig(k_in=3, k_out=3),
        featurize=FeaturizeConfig(num_draws=2, batch_size=3, dtype="float64",
                                  test_quantity=test_quantity),
        store=StoreConfig(root=str(tmp_path), block_rows=4),
        hessian=hessian,
        mii=MIIConfig(method=method, epsilon=1e-3, returns=returns),
    )
    return adapter, demos, rollouts, cfg


def _brute_force(adapter, demos, rollouts, cfg, weights, inverse):
    """demo id -> (H_i, 2) local and cross contribution of each frame, pair by pair."""
    feat = KroneckerFeaturizer(adapter.model, cfg.projection)
    rollout_loss = cfg.featurize.test_quantity == "rollout_loss"
    te_objective = "training_loss" if rollout_loss else "test_quantity"
    sign = 1.0 if rollout_loss else -1.0
    g = {e: feat.features(adapter, adapter.episode_samples(ep), "training_loss", 2, 0).numpy()
         for e, ep in demos.items()}
    t = {e: feat.features(adapter, adapter.episode_samples(ep), te_objective, 2, 0).numpy()
         for e, ep in rollouts.items()}
    m = inverse(np.concatenate(list(g.values())))
    out = {}
    for eid, rows in g.items():
        w_local, w_cross = weights[DEMO_TASKS[eid]]
        per = np.zeros((rows.shape[0], 2))
        for z in range(rows.shape[0]):  # every (rollout sample, demo sample) pair
            for k, w in enumerate((w_local, w_cross)):
                per[z, k] = sum(w[j] * sign * (t[f"ro{j}"][zh] @ m @ rows[z])
                                for j in range(4) for zh in range(t[f"ro{j}"].shape[0]))
        out[eid] = per / rows.shape[0]
    return out


def _dense_inverse(big: np.ndarray) -> np.ndarray:
    lam = 0.1 * np.sum(big**2) / big.shape[1]
    return np.linalg.inv(big.T @ big + lam * np.eye(big.shape[1]))


CASES = {
    "dense, square flow, paper": (HessianConfig(method="dense", dtype="float64"), "paper",
                                  "square_flow", PAPER),
    "dense, rollout loss, balanced": (HessianConfig(method="dense", dtype="float64"),
                                      "balanced", "rollout_loss", BALANCED),
}


@pytest.mark.parametrize("case", list(CASES))
def test_every_frame_matches_brute_force_and_sums_to_the_demo(tmp_path, case) -> None:
    hessian, returns, quantity, weights = CASES[case]
    adapter, demos, rollouts, cfg = _setup(tmp_path, hessian, returns, quantity)
    res = compute_influence(adapter, demos, rollouts, DEMO_TASKS, ROLLOUT_TASKS, RETURNS, cfg)
    ts = res.timesteps
    assert ts is not None and ts.ids == res.demo_ids
    np.testing.assert_array_equal(np.diff(ts.offsets), [3, 4, 5])
    brute = _brute_force(adapter, demos, rollouts, cfg, weights, _dense_inverse)
    for k, eid in enumerate(res.demo_ids):
        local, cross = ts.of(eid)
        np.testing.assert_allclose(local, brute[eid][:, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(cross, brute[eid][:, 1], rtol=1e-9, atol=1e-12)
        # the demo's Alg. 1 terms are the sums of its frames'
        assert local.sum() == pytest.approx(res.scores.local[k], rel=1e-12, abs=1e-15)
        assert cross.sum() == pytest.approx(res.scores.cross[k], rel=1e-12, abs=1e-15)
    # and through Eq. 2 the sum over every rollout: (local + cross) / m with R = +-1
    if returns == "paper":
        h = np.diff(ts.offsets).astype(float)
        eq2 = performance_influence(res.s, np.array([RETURNS[r] for r in res.rollout_ids]), h)
        both = np.array([sum(a.sum() for a in ts.of(e)) for e in res.demo_ids])
        np.testing.assert_allclose(both / 4, eq2, rtol=1e-12)


def test_rta_with_its_complement_and_success_falling_back_to_paper(tmp_path) -> None:
    """RTA (Eq. 6, rank below P, complement on) gives the same M as its score; ``success`` with
    no successful rollout falls back to R = +-1 as demo_scores does."""
    hessian = HessianConfig(method="rta", rank=4, oversampling=4, complement=True,
                            dtype="float64")
    adapter, demos, rollouts, cfg = _setup(tmp_path, hessian, "success")
    failures = dict.fromkeys(RETURNS, -1)
    res = compute_influence(adapter, demos, rollouts, DEMO_TASKS, ROLLOUT_TASKS, failures, cfg)
    p = res.hessian.v.shape[0]
    m = apply_inverse(res.hessian, np.eye(p))
    np.testing.assert_allclose(m, res.hessian.score(np.eye(p), np.eye(p)), rtol=1e-10,
                               atol=1e-12)
    weights = {"A": ([-1, 0, 0, -1], [0, -1, -1, 0]), "B": ([0, -1, -1, 0], [-1, 0, 0, -1])}
    brute = _brute_force(adapter, demos, rollouts, cfg, weights, lambda big: m)
    for k, eid in enumerate(res.demo_ids):
        local, cross = res.timesteps.of(eid)
        np.testing.assert_allclose(np.stack([local, cross], 1), brute[eid], rtol=1e-9,
                                   atol=1e-12)
        assert local.sum() == pytest.approx(res.scores.local[k], rel=1e-12)
    assert (np.abs(res.timesteps.local) > 0).all()


def test_one_task_has_no_cross_term(tmp_path) -> None:
    adapter, demos, rollouts, cfg = _setup(tmp_path, HessianConfig(method="dense",
                                                                   dtype="float64"))
    one = dict.fromkeys(DEMO_TASKS, "A")
    res = compute_influence(adapter, demos, rollouts, one, dict.fromkeys(ROLLOUT_TASKS, "A"),
                            RETURNS, cfg)
    assert not res.timesteps.cross.any()
    for k, eid in enumerate(res.demo_ids):
        assert res.timesteps.of(eid)[0].sum() == pytest.approx(res.scores.local[k], rel=1e-12)


def test_frames_follow_the_sample_ids_not_the_row_order() -> None:
    order = frame_rows(["d:2", "d:0", "d:1"], "d")
    assert order.tolist() == [1, 2, 0]  # frame 0 is row 1, frame 1 row 2, frame 2 row 0
    assert frame_rows(["x", "y"], "d").tolist() == [0, 1]  # a plug-in's ids: rows in order
    assert frame_rows(["d:0", "d:2"], "d").tolist() == [0, 1]  # not frames 0..H-1
