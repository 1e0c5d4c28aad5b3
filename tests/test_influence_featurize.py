"""Eq. 5 Kronecker features equal dense projected per-sample gradients (the exact counterpart)."""

from __future__ import annotations

import logging

import pytest
import torch
from test_influence_adapters import make_setup

from athena_ros.influence.config import ProjectionConfig
from athena_ros.influence.dense import dense_features
from athena_ros.influence.featurize import KroneckerFeaturizer


def _samples(adapter, episodes):
    return [s for ep in episodes.values() for s in adapter.episode_samples(ep)]


@pytest.mark.parametrize("kind", ["mlp", "seq"])
@pytest.mark.parametrize("objective", ["training_loss", "test_quantity"])
def test_kronecker_equals_dense_projection(kind, objective):
    adapter, episodes = make_setup(kind)
    feat = KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=3, k_out=4, seed=1))
    samples = _samples(adapter, episodes)
    dense = dense_features(adapter, feat.layers, samples, objective, num_draws=3, seed=5,
                           max_block_bytes=4096)
    assert dense.shape == (len(samples), feat.feature_dim)
    for batch_size in (1, 4, len(samples)):
        kron = torch.cat([
            feat.features(adapter, samples[i : i + batch_size], objective, 3, 5)
            for i in range(0, len(samples), batch_size)
        ])
        rel = (kron - dense).norm(dim=1) / dense.norm(dim=1)
        assert rel.max() < 1e-5, (batch_size, rel.max())


def test_full_projection_recovers_the_true_gradient():
    """With k_in = d_in + 1 and k_out = d_out the projection is invertible: recover grad."""
    adapter, episodes = make_setup("mlp")
    model = adapter.model
    cfg = ProjectionConfig(k_in=model.fc2.in_features + 1, k_out=model.fc2.out_features,
                           layers=["fc2"])
    feat = KroneckerFeaturizer(model, cfg)
    sample = _samples(adapter, episodes)[:1]
    phi = feat.features(adapter, sample, "training_loss", 2, 0)[0]
    layer = feat.layers[0]
    m = phi.reshape(cfg.k_in, cfg.k_out).T  # = P_out^T [dW | db] P_in
    grad_mat = torch.linalg.solve(layer.p_out.T, torch.linalg.solve(layer.p_in.T, m.T).T)
    from athena_ros.influence.adapter import draw_noise

    tau, eps = draw_noise([sample[0].sample_id], 2, adapter.noise_shape, 0, dtype=torch.float64)
    model.zero_grad()
    adapter.training_loss(adapter.collate(sample), tau, eps).sum().backward()
    expect = torch.cat([model.fc2.weight.grad, model.fc2.bias.grad[:, None]], dim=1)
    torch.testing.assert_close(grad_mat, expect, rtol=1e-8, atol=1e-10)


def test_coverage_is_logged_and_unprojected_layers_named(caplog):
    adapter, _ = make_setup("mlp")
    with caplog.at_level(logging.INFO, logger="athena_ros.influence.featurize"):
        KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=2, k_out=2, layers=["fc*"]))
    msg = caplog.text
    assert "projecting 2 layers" in msg and "not projected: head" in msg
    covered = sum(p.numel() for m in (adapter.model.fc1, adapter.model.fc2) for p in m.parameters())
    total = sum(p.numel() for p in adapter.model.parameters())
    assert f"{covered} of {total} parameters" in msg


def test_no_projectable_layer_is_a_clear_error():
    model = torch.nn.Sequential(torch.nn.Conv1d(2, 2, 1, groups=2), torch.nn.ReLU())
    with pytest.raises(ValueError, match="no projectable layer.*none"):
        KroneckerFeaturizer(model, ProjectionConfig())
    adapter, _ = make_setup("mlp")
    with pytest.raises(ValueError, match=r"match no nn.Linear.*fc1"):
        KroneckerFeaturizer(adapter.model, ProjectionConfig(layers=["decoder.*"]))


def test_layer_used_functionally_is_rejected():
    adapter, episodes = make_setup("mlp")
    model = adapter.model
    unused = torch.nn.Linear(2, 2).double()
    model.extra = unused  # registered but never called as a module
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2))
    with pytest.raises(ValueError, match="extra"):
        feat.features(adapter, _samples(adapter, episodes)[:2], "training_loss", 1, 0)


def test_nan_features_name_the_samples():
    adapter, episodes = make_setup("mlp")
    with torch.no_grad():
        adapter.model.head.weight[0, 0] = float("nan")
    feat = KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=2, k_out=2))
    with pytest.raises(FloatingPointError, match="ep0:0"):
        feat.features(adapter, _samples(adapter, episodes)[:2], "test_quantity", 1, 0)
