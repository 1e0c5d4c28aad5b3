"""The Kronfluence leg of ``bench speed`` sees our data, loss and draws (issue 34 item 6).

With the identity strategy Kronfluence's pairwise scores are plain gradient dot products, so
they must equal those of brute-force autograd gradients of our training loss (the adapter's,
with the featurizer's draws): each training sample's against each rollout's summed gradient.
"""

from __future__ import annotations

import copy
import importlib.util
import sys

import numpy as np
import pytest
import torch

from athena_ros.bench import peers_kronfluence as pk
from athena_ros.influence.adapter import draw_noise
from athena_ros.policy.adapter import FlowMatchingAdapter
from athena_ros.policy.model import FlowMatchingPolicy
from tests.policy_helpers import synthetic_episode, tiny_config

HAVE_KRONFLUENCE = importlib.util.find_spec("kronfluence") is not None
needs_kronfluence = pytest.mark.skipif(
    not HAVE_KRONFLUENCE,
    reason="kronfluence (the optional 'peers' extra, `make peers`) is not installed")
DRAWS, SEED = 3, 7


def _setup():
    torch.manual_seed(0)
    adapter = FlowMatchingAdapter(FlowMatchingPolicy(tiny_config()).eval())
    demos = [adapter.episode_samples(synthetic_episode(t, i, length=9))
             for i, t in enumerate(["lift_left", "lift_right", "lift_left"])]
    rollouts = [adapter.episode_samples(synthetic_episode(t, 10 + i, length=n,
                                                          episode_id=f"rollout-{t}-{i}"))
                for i, (t, n) in enumerate([("lift_right", 8), ("lift_left", 5)])]
    return adapter, demos, rollouts


def _grad(adapter, samples) -> torch.Tensor:
    """Autograd gradient of the summed training loss of ``samples`` over every parameter."""
    model = adapter.model
    tau, eps = draw_noise([s.sample_id for s in samples], DRAWS, adapter.noise_shape, SEED)
    loss = adapter.training_loss(adapter.collate(samples), tau, eps).sum()
    grads = torch.autograd.grad(loss, list(model.parameters()))
    return torch.cat([g.reshape(-1) for g in grads]).double()


def test_token_losses_equal_the_training_loss():
    adapter, demos, rollouts = _setup()
    samples = demos[0]
    items = pk.episode_tensors(adapter, samples, DRAWS, SEED)
    ours = pk.sample_losses(adapter.model, items)
    ref = adapter.training_loss(adapter.collate(samples), items["tau"], items["eps"])
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)
    padded = pk.rollout_items(adapter, rollouts, DRAWS, SEED).tensors
    per = pk.sample_losses(adapter.model, padded)  # (R, T): the rollouts' samples
    first = pk.episode_tensors(adapter, rollouts[1], DRAWS, SEED)
    torch.testing.assert_close(per[1, : len(rollouts[1])],
                               adapter.training_loss(adapter.collate(rollouts[1]),
                                                     first["tau"], first["eps"]))
    assert padded["mask"][1].sum() == len(rollouts[1])


@needs_kronfluence
def test_identity_scores_equal_brute_force_gradient_dot_products(tmp_path):
    adapter, demos, rollouts = _setup()
    train, owner = pk.train_items(adapter, demos, DRAWS, SEED)
    queries = pk.rollout_items(adapter, rollouts, DRAWS, SEED)
    g_tr = torch.stack([_grad(adapter, [s]) for d in demos for s in d])
    g_te = torch.stack([_grad(adapter, r) for r in rollouts])
    want = (g_te @ g_tr.T).numpy()
    out = pk.kronfluence_scores(copy.deepcopy(adapter.model), train, owner, queries, "identity",
                                tmp_path, batch_size=4)
    assert out["per_sample"].shape == (len(rollouts), sum(map(len, demos)))
    np.testing.assert_allclose(out["per_sample"], want, rtol=1e-4,
                               atol=1e-5 * np.abs(want).max())
    per_demo = want @ np.eye(len(demos))[owner]
    np.testing.assert_allclose(out["s"], per_demo, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    # EK-FAC preconditions the same gradients: other scores, same shape, finite
    ekfac = pk.kronfluence_scores(copy.deepcopy(adapter.model), train, owner, queries, "ekfac",
                                  tmp_path, batch_size=4)
    assert ekfac["s"].shape == out["s"].shape and np.isfinite(ekfac["s"]).all()
    assert not np.allclose(ekfac["s"], out["s"], rtol=1e-2)


def test_missing_extra_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "kronfluence", None)  # import kronfluence -> ImportError
    with pytest.raises(RuntimeError, match=r"optional 'peers' extra.*no-deps kronfluence"):
        pk.require_kronfluence()


def test_summary_ratios_are_medians_and_spearman_compares_the_same_scores():
    from athena_ros.bench import peers

    rng = np.random.default_rng(0)
    s = rng.standard_normal((4, 6))
    meta = {"returns": [1, -1, -1, 1], "lengths": [5, 6, 7, 5, 6, 7],
            "demo_tasks": ["a", "b"] * 3, "rollout_tasks": ["a", "b", "a", "b"],
            "mii": {"method": "mii", "epsilon": 1e-3, "returns": "paper"}, "N": 36}
    athena = {"featurize_s": [1.0, 9.0, 2.0], "fit_s": [0.5, 0.5, 0.5],
              "score_s": [0.0, 0.0, 0.0], "s": s.tolist(), "s_identity": (-s).tolist(),
              "meta": meta, "loadavg_1min": 1.0, "peak_rss_mb": 1.0}
    legs = {"athena": athena,
            "ekfac": {"fit_s": [10.0, 30.0, 20.0], "score_s": [5.0, 5.0, 5.0], "s": s.tolist(),
                      "loadavg_1min": 1.0, "peak_rss_mb": 1.0}}
    out = peers.summarize(legs, ["ekfac"])
    assert out["athena"]["total_s"] == 2.5  # median of 1.5, 9.5, 2.5
    row = out["kronfluence"][0]
    assert row["total_s"] == 25.0 and row["ratio_to_athena"] == 10.0
    assert all(v == pytest.approx(1.0) for v in row["spearman_vs_athena_rta"].values())
    assert row["spearman_vs_athena_identity"]["global"] == pytest.approx(-1.0)
    assert out["rollouts"] == 4 and out["successes"] == 2
